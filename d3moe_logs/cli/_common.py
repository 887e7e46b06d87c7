"""Helpers shared by the CLI modules (the only code that prints)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import click

from d3moe_logs.errors import D3moeError


def progress(total: int | None, desc: str, unit: str = "frame") -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False, disable=None)


def expand_logs(paths: Iterable[str | Path], *, suffix: str = ".mcap") -> list[Path]:
    """Files as given, and every ``*.mcap`` inside given folders (sorted); an error if none is found."""
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(q for q in p.glob(f"*{suffix}") if not q.name.startswith("."))
            if not found:
                raise D3moeError(f"{p}: no {suffix} files in this folder")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise D3moeError(f"{p}: no such file or folder")
    if not out:
        raise D3moeError("no input files given")
    return out


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if abs(n) < 1024 or unit == "GB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GB"


def echo_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    click.echo("  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip())
    for r in rows:
        click.echo("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip())


def chunks(items: list[Any], n: int) -> Iterator[list[Any]]:
    for i in range(0, len(items), n):
        yield items[i : i + n]
