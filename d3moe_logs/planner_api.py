"""The torch-free boundary between logs and any planner: inputs, outputs and the ``Planner`` protocol.

``d3moe_logs`` builds :class:`PlannerBatch` from keyframes (``d3moe_logs.features``); the torch planner in
``d3moe_model`` implements :class:`Planner`; ``d3moe_logs.replay`` drives anything that does.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol, runtime_checkable

import numpy as np


class EgoHistoryColumn(IntEnum):
    """Columns of the (4, 7) ego history: oldest keyframe first, the current one last.

    Poses are in the current keyframe's ego frame (so the last row's pose is 0); velocity and acceleration
    are each keyframe's own ego-frame values, as NAVSIM's ``EgoStatus``.
    """

    X = 0
    Y = 1
    HEADING = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6


EGO_HISTORY_DIM = len(EgoHistoryColumn)


@dataclass(frozen=True, eq=False)
class PlannerBatch:
    """B keyframes of planner inputs: only what the car saw up to and including the keyframe."""

    images: dict[str, np.ndarray]  # camera name -> (B, H, W, 3) uint8 RGB, H, W = planner.image_hw
    ego_history: np.ndarray  # (B, 4, 7) float32, columns per EgoHistoryColumn
    command: np.ndarray  # (B, 4) float32 one-hot [left, straight, right, unknown]

    def __len__(self) -> int:
        return int(self.ego_history.shape[0])


@dataclass(frozen=True, eq=False)
class PlannerOutput:
    """The planner's three style candidates per keyframe, indexed [batch, style] with contract.Style order."""

    poses: np.ndarray  # (B, 3, 8, 3) float64, (x, y, heading) in the keyframe's ego frame
    lateral_probs: np.ndarray  # (B, 3, 5) router softmax
    longitudinal_probs: np.ndarray  # (B, 3, 3) router softmax
    lateral_expert: np.ndarray  # (B, 3) int64, the expert that ran
    longitudinal_expert: np.ndarray  # (B, 3) int64


@runtime_checkable
class Planner(Protocol):
    """Anything that turns a PlannerBatch into three style candidates per keyframe."""

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras it needs, e.g. ("CAM_F0",) or ("CAM_L0", "CAM_F0", "CAM_R0")."""
        ...

    @property
    def image_hw(self) -> tuple[int, int]:
        """(height, width) each camera image is resized to."""
        ...

    def plan(
        self,
        batch: PlannerBatch,
        *,
        steps: int = 2,
        seed: int | None = 0,
        force_experts: tuple[int, int] | None = None,
    ) -> PlannerOutput: ...
