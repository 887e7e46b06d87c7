"""A PDM-score-like evaluator of ego trajectories, in numpy (NAVSIM's definitions and constants, our code).

Entry point: :func:`score_trajectories`. Agent futures: :func:`causal_forecast` / :func:`oracle_forecast`
(:class:`ScorerMode`). Modules: ``constants`` (every NAVSIM number, with its file), ``simulate`` (8 poses ->
41 states), ``forecast``, ``metrics`` (the subscores), ``map_areas``, ``paths``, ``savgol``, ``pdm``.
"""

from __future__ import annotations

from d3moe_logs.scoring.forecast import (
    AgentForecast,
    ForecastColumn,
    ScorerMode,
    causal_forecast,
    oracle_forecast,
)
from d3moe_logs.scoring.pdm import SCORE_KEYS, ScoreResult, score_trajectories
from d3moe_logs.scoring.simulate import SimulatedStates, simulate

__all__ = [
    "SCORE_KEYS",
    "AgentForecast",
    "ForecastColumn",
    "ScoreResult",
    "ScorerMode",
    "SimulatedStates",
    "causal_forecast",
    "oracle_forecast",
    "score_trajectories",
    "simulate",
]
