"""The `dinovo` command line (thin: every command calls one function of the package)."""
from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from .errors import DinovoError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="dinovo-slam: monocular deep visual SLAM (DINO-VO frontend, GTSAM iSAM2 backend).")
console = Console(stderr=True)

ConfigOpt = Annotated[Optional[str], typer.Option("--config", "-c", help="preset name (configs/) or YAML file")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", "-s", help="override, e.g. frontend.patches_per_frame=96")]


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("dinovo_slam").setLevel(logging.INFO)
    logging.getLogger("evo").setLevel(logging.WARNING)  # evo logs every metric table at INFO


def _print_run_summary(result) -> None:
    m = result.metrics
    line = f"run folder: {result.run_dir}\nframes: {m.get('frames')}  fps: {m.get('fps', 0):.2f}"
    if m.get("ate_rmse_m") is None and m.get("ate_se3_rmse_m") is not None:
        line += f"\nno Sim(3) ATE ({m.get('ate_error')}); ATE after SE(3) alignment: {m['ate_se3_rmse_m']:.6f} m"
    if m.get("ate_rmse_m") is not None:
        line += f"\nATE RMSE: {m['ate_rmse_m']:.6f} m  (Sim(3); path {m['path_length_m']:.2f} m, " \
                f"{m['ate_percent_of_path']:.3f}%)"
    if not m.get("initialized", True):
        line += "\nthe frontend could not initialise (too little motion or texture)"
    typer.echo(line)


@app.command()
def run(
    data: Annotated[Path, typer.Argument(help="dataset folder, image folder with calib.txt, video or bag")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="output root (default runs/<sequence>)")] = None,
    weights: Annotated[Optional[str], typer.Option("--weights", help="frontend weights (frontend.learned.weights)")] = None,
    viewer: Annotated[bool, typer.Option("--viewer", help="live view with rerun (output.viewer=true)")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """SLAM on a sequence; writes a run folder with trajectories, metrics, map and plot."""
    from .config import load_config
    from .pipeline import Pipeline

    _setup_logging(verbose)
    overrides = list(set_ or [])
    if weights is not None:
        overrides.append(f"frontend.learned.weights={weights}")
    if viewer:
        overrides.append("output.viewer=true")
    cfg = load_config(config, overrides)
    result = Pipeline(cfg, data, out).run()
    _print_run_summary(result)
    if result.status == "interrupted":
        raise typer.Exit(130)


@app.command("eval")
def eval_(
    estimate: Annotated[Path, typer.Argument(help="estimated trajectory (TUM or KITTI)")],
    ground_truth: Annotated[Path, typer.Argument(help="ground truth (TUM or KITTI)")],
    gt_times: Annotated[Optional[Path], typer.Option("--gt-times", help="times file for a KITTI ground truth")] = None,
    est_times: Annotated[Optional[Path], typer.Option("--est-times", help="times file for a KITTI estimate")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the metrics as JSON")] = False,
    out_dir: Annotated[Optional[Path], typer.Option("--out", help="where the JSON and PNG go")] = None,
) -> None:
    """ATE (Sim(3) aligned, as the paper) and RPE of an estimate against ground truth."""
    from .evaluation import eval_command

    code = eval_command(estimate, ground_truth, gt_times=gt_times, est_times=est_times, json_out=json_out,
                        out_dir=out_dir)
    raise typer.Exit(code)


@app.command("eval-suite")
def eval_suite(
    dataset: Annotated[str, typer.Argument(help="kitti | tum | euroc | tartanair")],
    root: Annotated[Path, typer.Argument(help="folder holding the dataset's sequences (or one clip of one)")],
    trials: Annotated[int, typer.Option("--trials", "-n", min=1, help="runs per sequence (seeds 0..N-1)")] = 1,
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="parallel processes")] = 1,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="output root (default runs/eval-<dataset>)")] = None,
) -> None:
    """Paper-style ATE table (Sim(3); mean over trials, Avg last) over the dataset's standard sequences."""
    from .eval_suite import run_suite

    _setup_logging(False)
    result = run_suite(dataset, root, trials=trials, jobs=jobs, config=config, overrides=list(set_ or []),
                       out=out)
    typer.echo(result.markdown)
    typer.echo(f"results in {result.out_dir}")


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="a run folder (or its OUT/latest link) holding map.npz")],
    format_: Annotated[str, typer.Option("--format", "-f", help="ply | colmap")] = "ply",
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="output folder (default RUN_DIR/export)")] = None,
    voxel: Annotated[float, typer.Option("--voxel", min=0.0, help="voxel edge as a fraction of the map's median "
                                                            "landmark range (its own scale); 0 = none")] = 0.0,
    voxel_m: Annotated[Optional[float], typer.Option("--voxel-m", min=0.0, help="voxel edge in metres (runs with "
                                                                            "ground truth: sim3_scale)")] = None,
    max_range: Annotated[Optional[float], typer.Option("--max-range", min=0.0, help="keep landmarks within this "
                                                     "x the median range of a camera; 0 = no limit; default 0.85")
                         ] = None,
    no_landmark_filter: Annotated[bool, typer.Option("--no-landmark-filter", help="keep every landmark (the raw "
                                                                                  "map; voxel still applies)")] = False,
    outlier_removal: Annotated[bool, typer.Option("--outlier-removal/--no-outlier-removal",
                                                  help="open3d statistical outlier removal, last")] = False,
    renderer: Annotated[str, typer.Option("--renderer", help="auto | open3d | matplotlib (map.png)")] = "auto",
) -> None:
    """The run's final map: coloured PLY + camera path/frusta + PNG, or a COLMAP text model.

    The PLY keeps the landmarks the map vouches for (dinovo_slam/landmark_quality.py: enough keyframes, in
    front of them, residuals within 5 pixel sigmas, position uncertainty within 3 % of the range, range within
    --max-range x the median); RUN_DIR/export/export_ply.json says what was removed and why."""
    from .export import ExportOptions, export_run

    if format_ not in ("ply", "colmap"):
        raise DinovoError(f"--format must be ply or colmap, not {format_!r}")
    if renderer not in ("auto", "open3d", "matplotlib"):
        raise DinovoError(f"--renderer must be auto, open3d or matplotlib, not {renderer!r}")
    _setup_logging(False)
    opts = ExportOptions(landmark_filter=not no_landmark_filter, voxel=voxel, voxel_m=voxel_m,
                         remove_outliers=outlier_removal, renderer=renderer)  # type: ignore[arg-type]
    if max_range is not None:
        opts.far_range_fraction = max_range
    res = export_run(run_dir, format_, out, opts)
    typer.echo(json.dumps(res.summary(), indent=2))


@app.command("eval-map")
def eval_map(
    run_dir: Annotated[Path, typer.Argument(help="a run folder (or its OUT/latest link) of a run on a synthetic world")],
    world_dir: Annotated[Path, typer.Argument(help="the world's folder (`dinovo synth WORLD OUT_DIR`: OUT_DIR, holding "
                                                   "world.json)")],
    map_file: Annotated[Optional[Path], typer.Option("--map", help="evaluate this PLY (e.g. RUN_DIR/export/map.ply) "
                                                                   "instead of the run's map")] = None,
    map_frame: Annotated[str, typer.Option("--map-frame", help="estimate (the run's frame: aligned by the "
                                                               "trajectory's Sim(3)) | world")] = "estimate",
    max_range: Annotated[float, typer.Option("--max-range", min=1.0, help="completeness: visible surface up to "
                                                                          "this far from a camera (m)")] = 40.0,
    json_out: Annotated[bool, typer.Option("--json", help="print the figures as JSON")] = False,
    no_write: Annotated[bool, typer.Option("--no-write", help="leave metrics.json and the PNG alone")] = False,
) -> None:
    """A run's map against its synthetic world's exact geometry (accuracy, completeness, consistency).

    The map is aligned by the trajectory's Sim(3) (the ATE's); printed: the distance of its points to the
    surface (median, p90, mean, within 0.1/0.2/0.5 m), the share of the visible surface within 0.5 m of a
    point, and on revisits the gap between the two passes' points. Merged into RUN_DIR/metrics.json
    (map_accuracy; --map files under map_accuracy_files), with a PNG coloured by error (map_error.png).
    Definitions: dinovo_slam/map_accuracy.py."""
    from .map_accuracy import run_and_record, summary_table

    if map_frame not in ("estimate", "world"):
        raise DinovoError(f"--map-frame must be estimate or world, not {map_frame!r}")
    _setup_logging(False)
    acc = run_and_record(run_dir, world_dir, map_file, map_frame, max_range,  # type: ignore[arg-type]
                         write=not no_write, plot=not no_write)
    typer.echo(json.dumps(acc.figures, indent=2) if json_out else summary_table(acc.figures))


@app.command()
def synth(
    world: Annotated[str, typer.Argument(help="driving_loop | indoor_sweep | aliasing | city")],
    out_dir: Annotated[Path, typer.Argument(help="where the sequence is written (KITTI layout)")],
    frames: Annotated[Optional[int], typer.Option("--frames", "-n", min=2)] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    size: Annotated[Optional[str], typer.Option("--size", help="image size WxH, e.g. 640x192 (default: the "
                                                               "world's own; city: KITTI's 1241x376)")] = None,
    route: Annotated[str, typer.Option("--route", help="city only: auto (a tour from 3000 frames, else a "
                                                       "drive) | drive | tour")] = "auto",
    clip: Annotated[Optional[str], typer.Option("--clip", help="FIRST:COUNT: only these frames of the route "
                                                               "(e.g. one turn of a long drive)")] = None,
) -> None:
    """Render a synthetic world with ground-truth poses and depth."""
    from .progress import ProgressCallback
    from .synth import parse_clip, parse_size, render_world

    try:
        width, height = parse_size(size) if size is not None else (None, None)
        frame_clip = parse_clip(clip) if clip is not None else None
    except ValueError as exc:
        raise DinovoError(f"--size/--clip: {exc}") from None
    bar = ProgressCallback(f"rendering {world}")
    try:
        seq = render_world(world, out_dir, frames=frames, seed=seed, width=width, height=height, progress=bar,
                           route=route, clip=frame_clip)
    except ValueError as exc:
        raise DinovoError(str(exc)) from None
    finally:
        bar.close()
    typer.echo(f"wrote {seq}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="output root")] = Path("runs/demo"),
    frames: Annotated[int, typer.Option("--frames", "-n", min=50, help="frames of the driving loop")] = 600,
    seed: Annotated[int, typer.Option("--seed")] = 0,
) -> None:
    """The embedded default end to end: render the synthetic driving loop, run SLAM, evaluate."""
    from .demo import run_demo

    _setup_logging(False)
    run_demo(out, frames=frames, seed=seed, printer=typer.echo)  # prints the summary and its JSON file's path


@app.command()
def vocab(
    paths: Annotated[list[Path], typer.Argument(help="images or folders of images, then the output file")],
    words: Annotated[int, typer.Option("--words", "-k", min=2, help="vocabulary size (k-means clusters)")] = 1000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
) -> None:
    """Build an ORB bag-of-words vocabulary (k-means) for classical loop closure: IMAGES... OUT."""
    from .loop.vocabulary import build_vocabulary_from_files

    if len(paths) < 2:
        raise DinovoError("dinovo vocab needs at least one image (or folder) and the output file")
    typer.echo(f"wrote {build_vocabulary_from_files(paths[:-1], paths[-1], words=words, seed=seed)}")


@app.command()
def train(
    config: ConfigOpt = "train",
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="output folder (default train.out)")] = None,
    resume: Annotated[Optional[Path], typer.Option("--resume", help="training checkpoint (default OUT/last.pt "
                                                                    "when present)")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", min=1, help="stop after this many more steps")] = None,
) -> None:
    """Train the learned frontend (several GPUs: torchrun --nproc_per_node N -m dinovo_slam.cli train ...)."""
    from .config import load_config
    from .train.run import run_training

    _setup_logging(False)
    cfg = load_config(config, list(set_ or []))
    result = run_training(cfg, out, resume, max_steps=steps)
    if int(os.environ.get("RANK", 0)) == 0:  # under torchrun, one line for the run, not one per process
        typer.echo(f"trained to step {result.steps} in {result.wall_s:.0f} s; weights: {result.out_dir / 'weights.pt'}")


def _terminate_like_interrupt(signum, frame) -> None:
    # a batch scheduler's time limit (SIGTERM) gets what Ctrl-C gets: the run so far is written, exit 130
    raise KeyboardInterrupt


def main() -> None:
    """Console entry point: package errors print one clear line and exit 2."""
    import signal

    signal.signal(signal.SIGTERM, _terminate_like_interrupt)
    try:
        code = app(standalone_mode=False)
        sys.exit(code or 0)
    except DinovoError as exc:
        from rich.markup import escape

        # soft_wrap: one line however long (scripts grep it); escape: brackets in a message are not markup
        console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        console.print("interrupted")
        sys.exit(130)
    except Exception as exc:  # usage errors and the like
        # typer >= 0.2x raises its own vendored click's exceptions (typer._click), not click.ClickException:
        # recognise both by what they can do
        if callable(getattr(exc, "show", None)) and isinstance(getattr(exc, "exit_code", None), int):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
