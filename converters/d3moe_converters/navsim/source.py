"""The NAVSIM/OpenScene source: the I/O half of the converter (pickles and sensor blobs on disk)."""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d3moe_converters.navsim.unpickle import load_pickle_file
from d3moe_logs.errors import SourceError


@dataclass(frozen=True)
class NavsimSource:
    """``ROOT/navsim_logs/<split>/<log>.pkl`` and ``ROOT/sensor_blobs/<split>/<data_path>``."""

    data_root: Path
    split: str

    @property
    def logs_dir(self) -> Path:
        return Path(self.data_root) / "navsim_logs" / self.split

    @property
    def blobs_dir(self) -> Path:
        return Path(self.data_root) / "sensor_blobs" / self.split

    @functools.cached_property
    def _blobs(self) -> str:
        return str(self.blobs_dir)

    @property
    def maps_dir(self) -> Path:
        return Path(self.data_root) / "maps"

    def check(self) -> None:
        if not self.logs_dir.is_dir():
            raise SourceError(f"{self.logs_dir}: no such folder (expected ROOT/navsim_logs/{self.split}/*.pkl)")

    def log_names(self) -> list[str]:
        self.check()
        return sorted(p.stem for p in self.logs_dir.glob("*.pkl"))

    def log_path(self, log_name: str) -> Path:
        return self.logs_dir / f"{log_name}.pkl"

    def load_frames(self, log_name: str) -> list[Mapping[str, Any]]:
        """The log's frame dicts (restricted unpickler); one clear SourceError if it is not a list of dicts."""
        path = self.log_path(log_name)
        if not path.is_file():
            raise SourceError(f"{path}: no such log")
        frames = load_pickle_file(path)
        if not isinstance(frames, list):
            raise SourceError(f"{path}: expected a list of frame dicts, got {type(frames).__name__}")
        for i, f in enumerate(frames):
            if not isinstance(f, dict):
                raise SourceError(f"{path}: frame {i} is a {type(f).__name__}, not a dict")
        return frames

    def read_blob(self, data_path: str) -> bytes | None:
        """The bytes of a sensor file, or None when it is missing or unreadable (the caller reports it)."""
        if not data_path:
            return None
        try:
            with open(os.path.join(self._blobs, data_path), "rb") as f:  # (pathlib costs more than the read)
                return f.read()
        except OSError:
            return None
