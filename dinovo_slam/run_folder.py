"""Run folders: `OUT/<YYYYmmdd-HHMMSS>/` plus an `OUT/latest` link; a run never overwrites another."""
from __future__ import annotations

import csv
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np


def create_run_folder(out: str | Path) -> Path:
    """Make a fresh timestamped folder under `out` (suffix -1, -2 ... when the second is taken)."""
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        run = root / (stamp if n == 0 else f"{stamp}-{n}")
        try:
            run.mkdir()  # atomic: two runs started in the same second get different folders
        except FileExistsError:
            continue
        _point_latest(root, run)
        return run
    raise RuntimeError(f"could not create a run folder under {root}")


def _point_latest(root: Path, run: Path) -> None:
    link = root / "latest"
    tmp = root / f".latest-{os.getpid()}"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(run.name)
        os.replace(tmp, link)  # atomic swap of the link
    except OSError:
        pass  # file systems without symlinks: the timestamped folder is still there


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temp file + rename), so an interrupt never leaves half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows of equal keys as CSV (header from the first row), atomically; nothing is written for no rows."""
    if not rows:
        return
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def attach_log_file(run: Path, name: str = "dinovo_slam") -> logging.Handler:
    """Send the package's log records to `run/log.txt` as well as the console."""
    handler = logging.FileHandler(run / "log.txt")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logger = logging.getLogger(name)
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    return handler
