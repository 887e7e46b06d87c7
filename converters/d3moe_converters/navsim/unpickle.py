"""A restricted unpickler for NAVSIM/OpenScene logs: builtin containers and numpy arrays, nothing else.

``pickle`` runs whatever callable a file names (``__reduce__``); a downloaded log must not be able to.
Only the globals below are admitted; any other global is refused *before* it is looked up, so nothing of
a hostile file runs. This is the only place in the project that unpickles.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import IO, Any

from d3moe_logs.errors import SourceError, UnsafePickleError

# (module, name) pairs a NAVSIM log needs: numpy array/dtype/scalar reconstruction (numpy 1.x and 2.x
# module paths) and plain builtin types. No function that executes or imports code is on the list.
_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    [
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("collections", "OrderedDict"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("builtins", "complex"),
        ("builtins", "bytearray"),
    ]
)


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"refused to unpickle global {module}.{name}: NAVSIM logs contain only builtins and numpy arrays"
        )


def restricted_load(file: IO[bytes]) -> Any:
    """Unpickle from a binary stream admitting only builtins and numpy arrays/dtypes."""
    try:
        return _RestrictedUnpickler(file).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as exc:
        raise SourceError(f"truncated or corrupt pickle ({type(exc).__name__}: {exc})") from exc


def restricted_loads(data: bytes) -> Any:
    return restricted_load(io.BytesIO(data))


def load_pickle_file(path: str | Path) -> Any:
    p = Path(path)
    try:
        with p.open("rb") as f:
            return restricted_load(f)
    except OSError as exc:
        raise SourceError(f"{p}: cannot read ({exc.strerror})") from exc
    except SourceError as exc:
        raise type(exc)(f"{p}: {exc}") from exc
