"""Small text-table helpers shared by the readers: every error names the file and the line."""
from __future__ import annotations

import re
from pathlib import Path

from ..errors import DatasetError


def read_rows(path: Path, *, sep: str | None = None, min_cols: int = 1, what: str = "file") -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment (`#`) lines of `path` split into fields, with their 1-based line numbers.

    `sep=None` splits on whitespace; `sep=","` on commas (fields stripped). Lines with fewer than
    `min_cols` fields are an error that names the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{what} not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read {what} {path}: {exc}") from exc
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#") or line.startswith("%"):
            continue
        fields = [f.strip() for f in line.split(sep)] if sep else line.split()
        if len(fields) < min_cols:
            raise DatasetError(f"{path}:{lineno}: expected at least {min_cols} fields, got {len(fields)}: {line!r}")
        rows.append((lineno, fields))
    return rows


def parse_float(text: str, path: Path, lineno: int, what: str = "value") -> float:
    """float(text), or a DatasetError naming the file, the line and what the value was."""
    try:
        return float(text)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: cannot parse {what} {text!r}") from None


def parse_ns(text: str, path: Path, lineno: int) -> int:
    """A nanosecond timestamp (`1403715273262142976` or `1403715274312143104.0000`) as an exact int."""
    head = text.split(".", 1)[0]
    if not head.lstrip("-").isdigit():
        raise DatasetError(f"{path}:{lineno}: cannot parse timestamp [ns] {text!r}")
    return int(head)


def read_times(path: Path) -> list[float]:
    """One timestamp (seconds) per line, e.g. KITTI times.txt."""
    return [parse_float(f[0], path, n, "timestamp") for n, f in read_rows(path, what="timestamps file")]


_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> list[object]:
    """Sort key comparing digit runs numerically: img2 < img10 (same order as plain sort for zero-padded names)."""
    return [int(p) if p.isdigit() else p.lower() for p in _DIGITS.split(name)]
