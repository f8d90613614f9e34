"""`dinovo eval-suite`: the paper's evaluation as users run it.

For one dataset, every standard sequence found under ROOT is run N times (seeds 0..N-1); the Sim(3) ATE
RMSE of each run, the mean over trials and the average over sequences go into a table in the paper's
layout (sequences as columns, "Avg" last), as Markdown and CSV, with a bar plot. A run that raises, does
not initialise or has no Sim(3) ATE is recorded as `x`, as the paper does, and the suite goes on.

Standard sequence lists (REFERENCE.md):
- kitti: 00-10 (folders `sequences/XX`);
- tum: fr1 360 desk desk2 floor plant room rpy teddy xyz (folders `rgbd_dataset_freiburg1_<name>`, or any
  folder whose name contains `freiburg1_<name>` / `fr1_<name>`, or is the bare name);
- euroc: MH_01..MH_05, V1_01..V1_03, V2_01..V2_03 (folders holding `mav0`; the name only has to contain the
  sequence id, e.g. `MH_01_easy` or a clip `euroc_V1_01_easy_head`);
- tartanair: the TartanAir test split DPVO and the paper report (ECCV 2020 SLAM challenge, monocular):
  ME000-ME007 and MH000-MH007, each a folder in the layout the TartanAir reader reads (`image_left/`,
  `pose_left.txt`) whose name contains the id.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import multiprocessing
import re
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DinovoError

log = logging.getLogger("dinovo_slam.eval_suite")

SEQUENCES: dict[str, tuple[str, ...]] = {
    "kitti": tuple(f"{i:02d}" for i in range(11)),
    "tum": ("360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz"),
    "euroc": ("MH_01", "MH_02", "MH_03", "MH_04", "MH_05", "V1_01", "V1_02", "V1_03", "V2_01", "V2_02", "V2_03"),
    "tartanair": tuple(f"ME{i:03d}" for i in range(8)) + tuple(f"MH{i:03d}" for i in range(8)),
}
SEARCH_DEPTH = 4  # folders below ROOT looked at
FAILED = "x"
PLOT_SIZE_IN = (8.0, 4.5)


class SuiteError(DinovoError):
    """The suite cannot start: unknown dataset, or no standard sequence under ROOT."""


# --- finding the sequences ---------------------------------------------------------------------------------
def sequence_name(dataset: str, folder: Path) -> str | None:
    """The standard sequence a folder is, by its name and the dataset's layout; None if it is none."""
    name = folder.name
    if dataset == "kitti":
        ok = name in SEQUENCES["kitti"] and (folder / "calib.txt").is_file()
        return name if ok else None
    if dataset == "tum":
        if not (folder / "rgb.txt").is_file():
            return None
        if name in SEQUENCES["tum"]:
            return name
        # longest first: "desk2" before "desk"
        alts = "|".join(sorted(SEQUENCES["tum"], key=len, reverse=True))
        m = re.search(rf"(?:freiburg1|fr1)_({alts})(?![A-Za-z0-9])", name)
        return m.group(1) if m else None
    if dataset == "euroc":
        if not (folder / "mav0").is_dir():
            return None
        m = re.search(r"(?<![A-Za-z0-9])(MH_0[1-5]|V[12]_0[1-3])(?![0-9])", name)
        return m.group(1) if m else None
    if dataset == "tartanair":
        if not ((folder / "image_left").is_dir() and (folder / "pose_left.txt").is_file()):
            return None
        m = re.search(r"(?<![A-Za-z0-9])(M[EH]00[0-7])(?![0-9])", name)
        return m.group(1) if m else None
    raise SuiteError(f"unknown dataset {dataset!r} (known: {', '.join(SEQUENCES)})")


def find_sequences(dataset: str, root: Path, depth: int = SEARCH_DEPTH) -> dict[str, Path]:
    """Standard sequences under `root` (root itself included), in the standard order; the shallowest
    folder wins when a sequence appears twice."""
    if dataset not in SEQUENCES:
        raise SuiteError(f"unknown dataset {dataset!r} (known: {', '.join(SEQUENCES)})")
    root = Path(root)
    if not root.is_dir():
        raise SuiteError(f"dataset root not found: {root}")
    found: dict[str, Path] = {}
    level = [root]
    for _ in range(depth + 1):
        nxt: list[Path] = []
        for d in level:
            name = sequence_name(dataset, d)
            if name is not None and name not in found:
                found[name] = d
                continue  # a sequence folder holds no further sequences
            try:
                nxt += sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
            except OSError:
                continue
        level = nxt
    return {s: found[s] for s in SEQUENCES[dataset] if s in found}


# --- running -----------------------------------------------------------------------------------------------
@dataclass
class TrialResult:
    sequence: str
    trial: int
    status: str  # ok | failed | not_initialized | no_ate | interrupted
    ate_rmse_m: float | None = None
    run_dir: str | None = None
    frames: int | None = None
    wall_s: float | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok" and self.ate_rmse_m is not None and math.isfinite(self.ate_rmse_m)


@dataclass
class Job:
    sequence: str
    path: str
    trial: int
    config: str | None
    overrides: list[str]
    out: str


def run_job(job: Job) -> TrialResult:
    """One (sequence, trial) run; never raises (what went wrong is in the result). Top level: it is what
    the spawned worker processes import and call."""
    from .config import load_config
    from .pipeline import Pipeline

    t0 = time.perf_counter()
    res = TrialResult(job.sequence, job.trial, "failed")
    try:
        cfg = load_config(job.config, [*job.overrides, f"runtime.seed={job.trial}", "runtime.threads=1"])
        run = Pipeline(cfg, job.path, job.out, show_progress=False).run()
        m = run.metrics
        res.run_dir, res.frames = str(run.run_dir), m.get("frames")
        ate = m.get("ate_rmse_m")
        if run.status != "ok":
            res.status, res.error = run.status, run.error
        elif not m.get("initialized", True):
            res.status, res.error = "not_initialized", "the frontend could not initialise"
        elif ate is None:
            res.status, res.error = "no_ate", m.get("ate_error", "no ground truth or no Sim(3) alignment")
        else:
            res.status, res.ate_rmse_m = "ok", float(ate)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - a failing sequence is an `x` in the table, not the end
        res.error = f"{type(exc).__name__}: {exc}"
    res.wall_s = time.perf_counter() - t0
    return res


@dataclass
class SuiteResult:
    dataset: str
    out_dir: Path
    sequences: dict[str, str]
    trials: list[TrialResult]
    missing: list[str]
    markdown: str = ""
    files: dict[str, str] = field(default_factory=dict)

    def per_sequence(self) -> dict[str, dict[str, Any]]:
        out = {}
        for s in self.sequences:
            runs = sorted((t for t in self.trials if t.sequence == s), key=lambda t: t.trial)
            good = [t.ate_rmse_m for t in runs if t.ok]
            out[s] = {"mean": float(np.mean(good)) if good else None, "ok": len(good), "trials": len(runs),
                      "ate": [t.ate_rmse_m if t.ok else None for t in runs]}
        return out

    def average(self) -> float | None:
        means = [v["mean"] for v in self.per_sequence().values() if v["mean"] is not None]
        return float(np.mean(means)) if means else None


def _fmt(v: float | None) -> str:
    return FAILED if v is None else f"{v:.3f}"


def table_rows(result: SuiteResult, label: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows: the mean over trials first (a mean over fewer trials than run says k/N), then one
    row per seed."""
    per = result.per_sequence()
    header = ["Method", *result.sequences, "Avg"]
    mean_row = [label]
    for s in result.sequences:
        v = per[s]
        cell = _fmt(v["mean"])
        if v["mean"] is not None and v["ok"] < v["trials"]:
            cell += f" ({v['ok']}/{v['trials']})"
        mean_row.append(cell)
    mean_row.append(_fmt(result.average()))
    rows = [mean_row]
    n_trials = max((v["trials"] for v in per.values()), default=0)
    if n_trials > 1:
        for k in range(n_trials):
            row = [f"seed {k}"]
            vals = []
            for s in result.sequences:
                a = per[s]["ate"][k] if k < len(per[s]["ate"]) else None
                row.append(_fmt(a))
                vals.append(a)
            good = [a for a in vals if a is not None]
            row.append(_fmt(float(np.mean(good)) if good else None))
            rows.append(row)
    return header, rows


def write_tables(result: SuiteResult, label: str) -> None:
    header, rows = table_rows(result, label)
    per = result.per_sequence()
    md = [f"ATE RMSE [m] (Sim(3) aligned), {result.dataset}, mean of "
          f"{max((v['trials'] for v in per.values()), default=0)} trial(s); {FAILED} = failed / not initialised",
          "", "| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    failed_seqs = [s for s, v in per.items() if v["mean"] is None]
    if failed_seqs:
        md.append("")
        md.append(f"Avg over the {len(per) - len(failed_seqs)} of {len(per)} sequences with a result.")
    if result.missing:
        md.append("")
        md.append(f"Not found under the root (not run): {', '.join(result.missing)}.")
    result.markdown = "\n".join(md) + "\n"
    (result.out_dir / "table.md").write_text(result.markdown)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows([[c.split(" (")[0] for c in r] for r in rows])  # numbers only in the CSV
    (result.out_dir / "table.csv").write_text(buf.getvalue())
    result.files.update(markdown=str(result.out_dir / "table.md"), csv=str(result.out_dir / "table.csv"))


def plot_suite(result: SuiteResult, path: Path) -> Path:
    """Bars: mean ATE per sequence and the average; dots: the trials; a failed sequence is marked x."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    per = result.per_sequence()
    names = [*per, "Avg"]
    means = [per[s]["mean"] for s in per] + [result.average()]
    fig = Figure(figsize=PLOT_SIZE_IN, dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(names))
    heights = [m if m is not None else 0.0 for m in means]
    colours = ["tab:blue"] * len(per) + ["tab:orange"]
    ax.bar(x, heights, color=colours, alpha=0.8)
    for i, s in enumerate(per):
        pts = [a for a in per[s]["ate"] if a is not None]
        ax.plot([i] * len(pts), pts, "k.", ms=4)
        if per[s]["mean"] is None:
            ax.text(i, 0, FAILED, ha="center", va="bottom", color="red", fontsize="large")
    ax.set_xticks(x, names, rotation=45 if len(names) > 8 else 0)
    ax.set_ylabel("ATE RMSE [m] (Sim(3))")
    ax.set_title(f"{result.dataset}: mean over trials (dots: single trials)")
    ax.grid(True, axis="y", lw=0.5, alpha=0.5)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def _jobs(dataset: str, seqs: dict[str, Path], trials: int, config: str | None, overrides: list[str],
          out_dir: Path) -> list[Job]:
    preset = config or dataset  # the dataset's preset (configs/<dataset>.yaml) unless one is given
    return [Job(s, str(p), k, preset, list(overrides), str(out_dir / "runs" / f"{s}-seed{k}"))
            for s, p in seqs.items() for k in range(trials)]


def _execute(jobs: list[Job], workers: int, show_progress: bool | None) -> list[TrialResult]:
    from .progress import ProgressCallback

    bar = ProgressCallback(f"eval-suite ({len(jobs)} runs, {workers} process(es))", enabled=show_progress)
    results: list[TrialResult] = []

    def done(r: TrialResult) -> None:
        results.append(r)
        what = f"{r.ate_rmse_m:.4f} m" if r.ok else f"{FAILED} ({r.status}: {r.error})"
        log.info("[%d/%d] %s seed %d: %s", len(results), len(jobs), r.sequence, r.trial, what)
        bar(len(results), len(jobs))

    try:
        if workers <= 1:
            for job in jobs:
                done(run_job(job))
        else:
            # spawn: no forked copies of torch/OpenCV thread pools or gtsam state
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = {pool.submit(run_job, j): j for j in jobs}
                for fut in as_completed(futures):
                    j = futures[fut]
                    try:
                        done(fut.result())
                    except Exception as exc:  # noqa: BLE001 - e.g. a worker killed by the OS
                        done(TrialResult(j.sequence, j.trial, "failed", error=f"{type(exc).__name__}: {exc}"))
    finally:
        bar.close()
    return results


def run_suite(dataset: str, root: str | Path, trials: int = 1, jobs: int = 1, config: str | None = None,
              overrides: list[str] | None = None, out: str | Path | None = None,
              show_progress: bool | None = None, label: str | None = None) -> SuiteResult:
    """Run the suite; writes table.md, table.csv, ate.png and results.json into a fresh run folder."""
    from .config import load_config
    from .run_folder import create_run_folder, write_json

    dataset = dataset.lower()
    if trials < 1 or jobs < 1:
        raise SuiteError("--trials and --jobs must be at least 1")
    seqs = find_sequences(dataset, Path(root))
    if not seqs:
        raise SuiteError(f"no {dataset} sequence under {root} (looked for: {', '.join(SEQUENCES[dataset])}; "
                         f"see `dinovo eval-suite --help` and dinovo_slam/eval_suite.py for the layouts)")
    overrides = list(overrides or [])
    cfg = load_config(config or dataset, overrides)  # a bad key fails here, before any run
    out_dir = create_run_folder(Path(out) if out is not None else Path("runs") / f"eval-{dataset}")
    (out_dir / "config.yaml").write_text(cfg.to_yaml())
    missing = [s for s in SEQUENCES[dataset] if s not in seqs]
    log.info("eval-suite %s: %d sequence(s) (%s), %d trial(s) each, %d process(es); results in %s",
             dataset, len(seqs), ", ".join(seqs), trials, jobs, out_dir)
    results = _execute(_jobs(dataset, seqs, trials, config, overrides, out_dir), jobs, show_progress)
    result = SuiteResult(dataset, out_dir, {s: str(p) for s, p in seqs.items()},
                         sorted(results, key=lambda r: (list(seqs).index(r.sequence), r.trial)), missing)
    label = label or f"dinovo-slam ({cfg.frontend.kind}{', loop' if cfg.loop.proximity or cfg.loop.classical else ''})"
    write_tables(result, label)
    result.files["plot"] = str(plot_suite(result, out_dir / "ate.png"))
    write_json(out_dir / "results.json", {
        "dataset": dataset, "root": str(root), "trials": trials, "jobs": jobs, "config": config or dataset,
        "overrides": overrides, "sequences": result.sequences, "missing": missing,
        "per_sequence": result.per_sequence(), "average": result.average(),
        "runs": [asdict(r) for r in result.trials], "files": result.files})
    return result
