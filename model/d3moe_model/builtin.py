"""The built-in checkpoint shipped inside the package, and how checkpoint arguments are resolved.

The weights in ``builtin/`` were trained by ``examples/train_builtin.py`` on our own synthetic world
(seeds 0..31); nothing is downloaded. Its results table is in ``model/README.md``.
"""

from __future__ import annotations

from pathlib import Path

from d3moe_logs.errors import CheckpointError
from d3moe_model.checkpoint import HEADER_FILE

BUILTIN_DIR = Path(__file__).resolve().parent / "builtin"


def resolve_checkpoint(spec: str | Path) -> Path:
    """``"builtin"`` -> the shipped checkpoint; anything else must be a checkpoint folder."""
    if str(spec) == "builtin":
        if not (BUILTIN_DIR / HEADER_FILE).is_file():
            raise CheckpointError(
                f"the built-in checkpoint is missing from {BUILTIN_DIR}; reinstall d3moe-logs or pass --checkpoint DIR"
            )
        return BUILTIN_DIR
    p = Path(spec)
    if not p.is_dir():
        raise CheckpointError(
            f"{p}: no such checkpoint folder (expected the best/ or last/ folder written by train)"
        )
    return p
