"""Reader registry and `open_sequence`, the one entry point the pipeline uses."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from ..config import DataConfig
from ..errors import DatasetError
from .base import Sequence

READERS: dict[str, type[Sequence]] = {}  # name -> reader class, in auto-detection order
S = TypeVar("S", bound=type[Sequence])


def register_reader(name: str) -> Callable[[S], S]:
    """Class decorator: make a `Sequence` subclass available as `data.reader=<name>`."""
    def deco(cls: S) -> S:
        if name in READERS and READERS[name] is not cls:
            raise ValueError(f"reader {name!r} registered twice")
        cls.reader_name = name
        READERS[name] = cls
        return cls
    return deco


def detect_reader(path: str | Path) -> str:
    """Name of the first registered reader whose layout `path` matches; DatasetError listing them all."""
    p = Path(path)
    for name, cls in READERS.items():
        if cls.detect(p):
            return name
    looked = "\n".join(f"  - {name}: {cls.looks_for}" for name, cls in READERS.items())
    state = "does not exist" if not p.exists() else "matches no known dataset layout"
    raise DatasetError(f"cannot read {p}: it {state}. Looked for:\n{looked}\n"
                       f"(or set data.reader explicitly)")


def open_sequence(path: str | Path, cfg: DataConfig | None = None) -> Sequence:
    """Open a dataset sequence with the reader `cfg.reader` names, or the auto-detected one."""
    cfg = cfg or DataConfig()
    name = detect_reader(path) if cfg.reader == "auto" else cfg.reader
    if name not in READERS:
        raise DatasetError(f"unknown reader {name!r} (known: {', '.join(READERS)})")
    return READERS[name](path, cfg)
