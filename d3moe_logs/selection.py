"""Choosing one of the three style candidates: score-centric or user-centric (a style, or words).

``--select score`` (default) takes the best candidate by the replay's scorer; ``style:NAME`` a fixed style;
``instruction:"TEXT"`` maps a passenger's words to a style with the phrase table below, says what it
understood, and falls back to ``normal`` (saying so) when it understands nothing.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from d3moe_logs.contract import Style
from d3moe_logs.errors import ConfigError


class SelectMode(StrEnum):
    SCORE = "score"
    STYLE = "style"
    INSTRUCTION = "instruction"


# Phrase table: (regular expression, style, what we say we understood). Checked in order; negated urgency
# ("no rush", "don't hurry") is listed before plain urgency so it wins.
_PHRASES: tuple[tuple[str, Style, str], ...] = (
    (r"\b(no|not in a|don'?t|do not|never) (rush|hurry|need to hurry|need to rush)\b", Style.CONSERVATIVE, "no hurry"),
    (r"\bno need to (rush|hurry|speed)\b", Style.CONSERVATIVE, "no hurry"),
    (r"\b(sick|nause\w*|carsick|queasy|throw up|vomit|dizzy)\b", Style.CONSERVATIVE, "a passenger feels unwell"),
    (r"\b(take it easy|easy does it|slow(ly)? down|slower|gentl[ey]|smooth(ly)?|careful(ly)?|cautious(ly)?)\b", Style.CONSERVATIVE, "drive gently"),
    (r"\b(baby|infant|child|kids?|pregnant|elderly|grandm\w+|fragile|coffee|sleep\w*|relax\w*|calm\w*|safe(ly)?|comfort\w*)\b", Style.CONSERVATIVE, "comfort and safety first"),
    (r"\b(late|hurry|rush\w*|quick(ly)?|fast(er)?|asap|step on it|speed (it )?up|floor it|urgent\w*|emergency|in a rush|running behind)\b", Style.AGGRESSIVE, "the passenger is in a hurry"),
    (r"\b(normal(ly)?|usual(ly)?|regular|default|as always|standard)\b", Style.NORMAL, "drive as usual"),
)


@dataclass(frozen=True)
class Understood:
    style: Style
    understood: str  # what the mapping took the words to mean
    matched: str | None  # the words that decided it, None when nothing matched


def interpret_instruction(text: str) -> Understood:
    """Map a free-text instruction to a style. Unknown instructions give ``normal`` with ``matched=None``."""
    lowered = " ".join(text.lower().split())
    for pattern, style, meaning in _PHRASES:
        m = re.search(pattern, lowered)
        if m:
            return Understood(style, meaning, m.group(0))
    return Understood(Style.NORMAL, "not understood; driving normally", None)


@dataclass(frozen=True)
class SelectionRule:
    mode: SelectMode
    argument: str = ""
    style: Style | None = None  # fixed style for STYLE and INSTRUCTION
    understood: Understood | None = None

    @classmethod
    def parse(cls, text: str) -> SelectionRule:
        """``score`` | ``style:NAME`` | ``instruction:TEXT``."""
        head, _, arg = text.partition(":")
        head = head.strip().lower()
        if head == "score" and not arg:
            return cls(SelectMode.SCORE)
        if head == "style":
            try:
                return cls(SelectMode.STYLE, arg.strip(), Style.parse(arg))
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if head == "instruction":
            if not arg.strip():
                raise ConfigError("instruction: needs text, e.g. --select 'instruction:I am late, hurry'")
            u = interpret_instruction(arg)
            return cls(SelectMode.INSTRUCTION, arg.strip(), u.style, u)
        raise ConfigError(f"--select {text!r}: use score, style:NAME or instruction:TEXT")

    def choose(self, pdms: np.ndarray) -> tuple[Style, str]:
        """The chosen style for one keyframe given the three candidates' PDMS (NaN where unscored)."""
        if self.mode is SelectMode.SCORE:
            scores = np.where(np.isnan(pdms), -np.inf, pdms)
            best = float(scores.max())
            if not np.isfinite(best):
                return Style.NORMAL, "no candidate could be scored; normal by default"
            tied = [s for s in Style if scores[int(s)] == best]
            choice = Style.NORMAL if Style.NORMAL in tied else tied[0]
            tie = f" (tied with {', '.join(s.label for s in tied if s != choice)})" if len(tied) > 1 else ""
            return choice, f"highest PDMS {best:.3f}{tie}"
        assert self.style is not None
        if self.mode is SelectMode.STYLE:
            return self.style, f"style {self.style.label} requested"
        assert self.understood is not None
        u = self.understood
        if u.matched is None:
            return self.style, f"instruction {self.argument!r} not understood; normal by default"
        return self.style, f"instruction {self.argument!r}: {u.understood} ({u.matched!r}) -> {self.style.label}"
