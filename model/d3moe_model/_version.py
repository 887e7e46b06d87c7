"""The model package's version, recorded in every checkpoint header."""

from __future__ import annotations

__version__ = "0.1.0"
