"""Typed configuration: sections, YAML presets, dotted overrides, validation that names the key.

A preset is a YAML file in `configs/` (or any path). It may name a parent with `base: NAME`; its keys
override the parent's. Command-line overrides (`frontend.patches_per_frame=96`) come last.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class Section(BaseModel):
    # Unknown keys are errors; assignments are validated too.
    # Numbers given to string keys (`--set data.camera=0`, `output.dir=2024`) are taken as text.
    model_config = ConfigDict(extra="forbid", validate_assignment=True, coerce_numbers_to_str=True)


class DataConfig(Section):
    reader: Literal["auto", "kitti", "tum", "euroc", "tartanair", "folder", "video", "rosbag"] = "auto"
    stride: int = Field(1, ge=1)
    start: int = Field(0, ge=0)
    end: int | None = Field(None, ge=0, description="exclusive end index; null = to the end")
    resize: float = Field(1.0, gt=0.0, le=4.0, description="scale factor applied before cropping")
    multiple: int = Field(8, ge=1, le=64, description="crop width/height down to a multiple of this")
    camera: str = Field("auto", description="KITTI: image_0 | image_2 | auto")
    calib: str | None = Field(None, description="calibration file for folders, videos and bags")
    gt: str | None = Field(None, description="ground-truth file given explicitly (TUM format or EuRoC csv)")
    tum_camera: Literal["auto", "fr1", "fr2", "fr3"] = "auto"
    topic: str | None = Field(None, description="bag image topic; null = the only image topic")
    fps: float = Field(30.0, gt=0.0, description="timestamps for sources without them (video, camera)")


class ClassicalFrontendConfig(Section):
    """Keys of the weight-free frontend (`frontend.kind=classical`); its patch graph is at image resolution."""
    keyframe_thresh: float = Field(15.0, ge=0.0, description="a keyframe whose neighbours' mean Lucas-Kanade "
                                   "flow is below this (image pixels) is dropped")
    init_min_flow: float = Field(2.0, ge=0.0, description="before initialisation a frame is kept only if the "
                                 "median Lucas-Kanade flow to the previous one is at least this (image pixels)")
    # 11 px: a 21 px window averages the motion that varies inside it on near, expanding and shearing surfaces
    # (the road), so their flow came out short and the scale drifted (benchmarks/lk_accuracy.py, RESULTS.md)
    lk_window: int = Field(11, ge=5, le=63, description="Lucas-Kanade window (pixels)")
    lk_levels: int = Field(3, ge=0, le=6)
    lk_fb_sigma: float = Field(3.0, gt=0.0, description="forward-backward error (px) at which weight halves")
    lk_photo_sigma: float = Field(100.0, gt=0.0, description="mean patch error (grey levels) at which weight halves")


class LearnedFrontendConfig(Section):
    """Keys of the learned frontends (`frontend.kind=dinovo` or `dpvo`); their patch graph is at 1/4 resolution."""
    weights: str | None = Field("shipped", description="a checkpoint file (ours, Depth Anything v2 ViT-S after "
                                "training, DPVO's dpvo.pth); `shipped` (the default) = the small network trained "
                                "on this project's synthetic drives that the repository ships "
                                "(weights/train_cpu_synthetic.pt, frontend.kind=dinovo only); `random` for an "
                                "untrained network (tests and benchmarks only); none = an error naming the options")
    net: Literal["vits14", "tiny"] = Field("vits14", description="architecture of a `random` dinovo network "
                                            "(tiny: the reduced ViT for tests); checkpoints carry their own")
    keyframe_thresh: float = Field(15.0, ge=0.0, description="a keyframe whose neighbours' mean flow is below "
                                   "this (1/4-resolution pixels, DPVO's measure) is dropped")
    init_min_flow: float = Field(2.0, ge=0.0, description="DPVO's motion probe: before initialisation a frame is "
                                 "kept only if one update with no motion moves its patches by at least this "
                                 "median (1/4-resolution pixels)")
    motion_model: Literal["damped_linear", "static"] = "damped_linear"
    depth_prior: bool = Field(True, description="new patches start at the predicted inverse depth, rescaled as "
                              "in the paper; false: DPVO's median of the last keyframes (Ours(w/o depth))")
    dtype: Literal["float32", "float64", "bfloat16", "auto"] = Field(
        "float32", description="the networks' precision (bundle adjustment stays float64); auto = bfloat16 "
                               "autocast on CUDA and on a CPU with native bfloat16 (AVX512-BF16 / AMX), float32 "
                               "elsewhere (an AVX2 CPU emulates bfloat16, several times slower)")


LEARNED_KINDS = ("dinovo", "dpvo")


def _kind_section(kind: Any) -> str:
    """The per-kind section of `frontend` that `kind` reads."""
    return "learned" if kind in LEARNED_KINDS else "classical"


# keys that were in `frontend` itself before the per-kind sections (the error names where each went)
_MOVED_FRONTEND_KEYS = {**{k: ("classical",) for k in ("lk_window", "lk_levels", "lk_fb_sigma", "lk_photo_sigma")},
                        **{k: ("learned",) for k in ("weights", "net", "motion_model", "depth_prior", "dtype")},
                        "keyframe_thresh": ("classical", "learned"), "init_min_flow": ("classical", "learned")}


class FrontendConfig(Section):
    """The patch graph and window both frontends build, plus one section per kind for what only it means."""
    kind: Literal["classical", "dinovo", "dpvo"] = "classical"
    patches_per_frame: int = Field(100, ge=4, le=2048)
    selector: Literal["adaptive", "random", "grid"] = "adaptive"
    selector_cell: int = Field(8, ge=1, le=64, description="n for the n x n cell maxima (pixels at 1/4 res)")
    optimization_window: int = Field(10, ge=2, le=64)
    patch_lifetime: int = Field(13, ge=2, le=64)
    removal_window: int = Field(22, ge=4, le=128)
    keyframe_index: int = Field(4, ge=2, le=32)
    motion_damping: float = Field(0.5, ge=0.0, le=1.0)
    init_frames: int = Field(8, ge=3, le=64)
    init_iters: int = Field(12, ge=1, le=100)
    update_iters: int = Field(1, ge=1, le=20, description="update iterations per frame after init")
    ba_iters: int = Field(2, ge=1, le=20)
    ba_damping: float = Field(1e-4, gt=0.0)
    max_residual: float = Field(128.0, gt=0.0)
    classical: ClassicalFrontendConfig = Field(default_factory=ClassicalFrontendConfig)
    learned: LearnedFrontendConfig = Field(default_factory=LearnedFrontendConfig)

    @model_validator(mode="before")
    @classmethod
    def _moved_keys(cls, data: Any) -> Any:
        # a preset or override written for the flat section: say where the key lives now
        if isinstance(data, dict):
            for key in data:
                if key == "patch_size":
                    raise ValueError("frontend.patch_size is gone: a learned network's patch size is its "
                                     "checkpoint's (the key never changed a run)")
                if key in _MOVED_FRONTEND_KEYS:
                    where = " or ".join(f"frontend.{s}.{key}" for s in _MOVED_FRONTEND_KEYS[key])
                    raise ValueError(f"frontend.{key} is now {where} (per-kind sections: the two frontends "
                                     "measure it differently or only one has it)")
        return data

    @model_validator(mode="after")
    def _only_its_own_section(self) -> "FrontendConfig":
        # a key that means nothing for the chosen kind is an error, not silently ignored; a value equal to the
        # default is not a setting (an effective config's dump holds both sections and must load again)
        other = "classical" if _kind_section(self.kind) == "learned" else "learned"
        section = getattr(self, other)
        defaults = type(section)()
        given = [k for k in section.model_fields_set if getattr(section, k) != getattr(defaults, k)]
        if given:
            keys = ", ".join(f"frontend.{other}.{k}" for k in sorted(given))
            raise ValueError(f"{keys}: not used by frontend.kind={self.kind} (only by "
                             f"{'classical' if other == 'classical' else ' / '.join(LEARNED_KINDS)}: set "
                             "frontend.kind)")
        return self

    @property
    def keyframe_thresh(self) -> float:
        """The chosen kind's keyframe threshold (in the pixels of its patch graph)."""
        return getattr(self, _kind_section(self.kind)).keyframe_thresh


class BackendConfig(Section):
    enabled: bool = True
    relinearize_threshold: float = Field(0.1, gt=0.0)
    relinearize_skip: int = Field(10, ge=1)
    pixel_sigma: float = Field(1.0, gt=0.0, description="sigma (px) of a weight-1 observation")
    host_sigma_ratio: float = Field(
        1.0, gt=0.0, le=10.0,
        description="host-pixel observation sigma / pixel_sigma: 1 treats the selected pixel as a measurement "
                    "(measured more accurate on KITTI); ~0.1 pins the landmark to its host ray, i.e. the "
                    "frontend's own parametrisation")
    min_weight: float = Field(0.05, ge=0.0, le=1.0, description="edges below this weight are not inserted")
    final_refine: int = Field(0, ge=0, le=10, description="Gauss-Newton iterations over the whole graph at the "
                                                          "end of a run, before the outputs (each one batch "
                                                          "elimination: the last batches, inserted at guesses "
                                                          "from before a pending loop correction, converge)")
    active_keyframes: int = Field(
        0, ge=0, description="bounded map cost on long drives: keyframes older than the newest N leave iSAM2 "
                             "(pose kept, landmarks frozen with their host; loop corrections still move them "
                             "through the Sim(3) pose graph, which re-solves them from the relative poses they "
                             "retired with, but bundle adjustment no longer refines them). "
                             "0 = every keyframe stays in the optimisation")
    update_every: int = Field(
        1, ge=1, le=20, description="batches (one per keyframe) gathered into one iSAM2 update: an update's cost "
                                    "is mostly re-eliminating the newest part of the Bayes tree, the same for one "
                                    "keyframe or several (simulated 400-keyframe drive: 3 per update took 0.44x "
                                    "the iSAM2 time of 1). The loop module sees a keyframe once it is in the "
                                    "graph, up to N - 1 batches later")
    freeze_every: int = Field(50, ge=1, description="with active_keyframes: keyframes between two retirements "
                              "(fewer, larger retirements cost less in all: the 4,500-frame tour spent 295 s "
                              "retiring every 10, 215 s every 50)")
    retire_by_rebuild: bool = Field(
        True, description="with active_keyframes: a retirement builds iSAM2 afresh from the factors that stay, "
                          "at the current estimate, instead of removing the retiring factors in an update "
                          "(gtsam's removal re-scans the Bayes tree's orphans once per removed clique; "
                          "4,500-frame tour: 245 -> 170 s in all, longest 9.8 -> 2.8 s)")
    retire_with_correction: int | None = Field(
        1, ge=1, description="with active_keyframes: when a loop correction finds at least this many keyframes "
                             "beyond the newest active_keyframes in iSAM2, its re-seed retires them in its own "
                             "rebuild (one batch elimination of the 200 that stay, instead of the re-seed's of "
                             "the larger region and, soon after, a retirement's). 4,500-frame tour: correction "
                             "max 2.10 -> 1.56 s, retirements 59 -> 46 s in all, waits 3.5 -> 0.5 % of the "
                             "wall time; ATE 2.39 -> 3.10 m (25: 2.69 s, 2.95 m; benchmarks/RESULTS.md, 21st "
                             "round). null: corrections never retire")
    rigid_correction_steps: float = Field(
        0.0, ge=0.0, description="a loop correction that moves the active region (the frames in iSAM2) as one "
                                 "Sim(3) to within this many keyframe steps, rigid_correction_deg and "
                                 "rigid_correction_scale changes the world frame instead of re-seeding "
                                 "iSAM2: the region keeps its values, the rest of the map moves by the inverse "
                                 "similarity, and the loop's constraint pulls the remaining deformation in "
                                 "with an ordinary update (IsamBackend.reseed). 0: every correction re-seeds. "
                                 "Not in a preset: on the 4,500-frame city tour 3 regauged 5 of 48 "
                                 "corrections and scored 4.57 m against 4.07 m re-seeding all "
                                 "(benchmarks/RESULTS.md, seventeenth round)")
    rigid_correction_deg: float = Field(1.5, ge=0.0, description="see rigid_correction_steps")
    rigid_correction_scale: float = Field(
        1.1, ge=1.0, description="see rigid_correction_steps: the largest ratio of one region frame's structure "
                                 "scale (from the pose graph) to the region's mean that the change of world "
                                 "frame may drop")
    reseed_steps: int = Field(
        2, ge=1, le=5, description="Gauss-Newton steps (batch eliminations of the active region) of a loop "
                                   "correction's re-seed: one leaves the landmarks far from their optimum, and "
                                   "iSAM2 relinearises most of them in one later update instead")
    max_landmarks_per_frame: int | None = Field(
        None, ge=1, description="landmarks a keyframe may host in iSAM2: the best-observed of its patches (most "
                                "target frames, then the most information); the others stay out of the map. "
                                "Every iSAM2 update, re-seed and retirement costs about in proportion to the "
                                "landmarks in the active region. null: every patch")
    landmark_prior_px: float | None = Field(
        None, gt=0.0, description="strength of each landmark's weak prior, as pixels of one observation "
                                  "(null: 2000, backend/factors.py); 200 keeps iSAM2 solvable after loop "
                                  "corrections on the long city tour, where 2000 loses batches")
    robust: Literal["huber", "cauchy", "none"] = "huber"
    robust_k: float = Field(2.0, gt=0.0)
    process: bool = Field(
        True, description="run the backend and the loop module in a worker process: the frontend never waits "
                          "for an iSAM2 update or a loop correction (see process_lag_frames)")
    process_lag_frames: int = Field(
        30, ge=0, description="with process: what the map worker computed from the batch of frame t (a loop "
                              "correction) reaches the frontend at frame t + N, which keeps runs "
                              "deterministic; the frontend waits only if the worker is more than N frames "
                              "behind (measured: map_worker.wait_s_total in metrics.json). 0: never wait, "
                              "apply corrections when they arrive (live cameras; not deterministic)")


class LoopConfig(Section):
    proximity: bool = False
    classical: bool = False
    proximity_every: int = Field(15, ge=1)
    proximity_flow_thresh: float = Field(32.0, gt=0.0)
    min_separation: int = Field(30, ge=1)
    retrieval_score: float = Field(0.04, ge=0.0, le=1.0)
    retrieval_separation: int = Field(50, ge=1)
    retrieval_every: int = Field(
        1, ge=1, le=10, description="every Nth keyframe is described (ORB + words), queried and added to the "
                                    "retrieval database: ORB, retrieval (whose cost grows with the database) "
                                    "and verification cost ~1/N; a revisit of a few frames' length may be "
                                    "missed, and temporal_consistency then spans N x as many keyframes")
    temporal_consistency: int = Field(3, ge=1)
    min_inliers: int = Field(30, ge=3)
    ransac_iters: int = Field(400, ge=1)
    ransac_thresh: float = Field(0.1, gt=0.0)
    pnp_refine: bool = Field(
        True, description="a classical loop's rotation and translation from PnP (the old frame's map points at "
                          "their pixels in the new frame, from the Sim(3) RANSAC's inliers), its scale the median "
                          "ratio of the points' distances from the new camera in the two maps; false: all three "
                          "from the 3-D-3-D Sim(3) fit, which moves the translation with both maps' depth errors "
                          "(4,500-frame tour: median 1.8 m off for cameras a median 0.7 m apart)")
    vocabulary: str | None = Field(None, description="ORB vocabulary (.npz from `dinovo vocab`); null = shipped")
    loop_cooldown: int = Field(5, ge=0, description="keyframes after a classical loop before the next")
    max_drift_fraction: float = Field(
        0.1, gt=0.0, description="a loop may move its frames by at most this fraction of the path between them")
    max_drift_deg: float = Field(10.0, gt=0.0, description="a loop may turn its frames by at most this")
    max_scale_drift: float = Field(1.5, gt=1.0, description="a loop's Sim(3) scale must lie in [1/x, x]")
    correct_min_steps: float = Field(
        3.0, ge=0.0, description="a loop (classical, or proximity to a retired frame) with which the map already "
                                 "agrees to within this many keyframe steps (median distance between consecutive "
                                 "keyframes), correct_min_deg and correct_min_scale goes in as a constraint only, "
                                 "without a pose graph and re-seed of the whole map; 0: every loop corrects it")
    correct_min_deg: float = Field(2.0, ge=0.0, description="see correct_min_steps")
    correct_min_scale: float = Field(
        1.15, ge=1.0, description="see correct_min_steps: a classical loop's Sim(3) scale within [1/x, x]. "
                                  "Consecutive loops of one revisit, 5 keyframes apart, measure scales from "
                                  "0.86 to 1.17 (4,500-frame tour): correcting each chases that noise")
    proximity_max_edges: int = Field(3000, ge=1, description="proximity edges inserted per update (bounds "
                                                            "its iSAM2 cost)")
    proximity_max_pairs: int = Field(8, ge=1, description="frame pairs linked per proximity round")
    proximity_lookback: int = Field(1000, ge=1, description="frames back the proximity search reaches")
    proximity_constraint: Literal["reprojection", "pose"] = Field(
        "reprojection", description="reprojection: DPV-SLAM's observations of the old landmarks (iSAM2's most "
                                    "expensive update: a 600 + 100 frame revisit took 13.4 GB); pose: each "
                                    "linked pair becomes one pose-to-pose factor (PnP of the old frame's points "
                                    "at the measured pixels, with its covariance): 3.9 GB there, but demo loop "
                                    "ATE 0.662 m against 0.436 m (benchmarks/RESULTS.md)")


class OutputConfig(Section):
    dir: str | None = Field(None, description="default: runs/<sequence name>")
    save_map: bool = True
    save_plot: bool = True
    map_accuracy: bool = Field(True, description="runs on a synthetic world (world.json in or above the data "
                                                 "folder): the map against the world's geometry, in metrics.json "
                                                 "(map_accuracy) and map_error.png; dinovo eval-map computes it")
    viewer: bool = Field(False, description="live view with rerun (the optional extra dinovo-slam[viewer])")
    viewer_save: str | None = Field(None, description="with viewer on: write the view to this .rrd file "
                                                      "instead of spawning the rerun viewer (headless use)")


class RuntimeConfig(Section):
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = Field(0, ge=0)
    threads: int = Field(0, ge=0, description="torch/OpenCV threads of the frontend; 0 = all cores, less one "
                                              "for the map worker when backend.process is on")


class TrainConfig(Section):
    data: list[str] = Field(default_factory=list)
    steps: int = Field(240_000, ge=1)
    lr: float = Field(8e-5, gt=0.0)
    weight_decay: float = Field(1e-6, ge=0.0)
    grad_clip: float = Field(10.0, gt=0.0)
    clip_length: int = Field(15, ge=3)
    update_steps: int = Field(18, ge=1)
    pose_weight: float = Field(10.0, ge=0.0)
    flow_weight: float = Field(0.1, ge=0.0)
    depth_weight: float = Field(0.0, ge=0.0, description="scale-invariant L1 of the inverse depth head against "
                                "the ground truth; 0 = the paper (its depth head is Depth Anything v2's); a "
                                "network trained from scratch needs it for the depth prior")
    match_weight: float = Field(0.0, ge=0.0, description="cross-entropy of the matching features' correlation "
                                "around the true correspondences; 0 = the paper (its features are DINOv2's); a "
                                "network trained from scratch needs it for informative correlation")
    join_pose: Literal["previous", "motion"] = Field("previous", description="where a frame joining the "
                                                     "unrolled window starts: the previous frame's estimate "
                                                     "(DPVO's training) or the damped constant-velocity "
                                                     "prediction the frontend uses at run time")
    prior_weight_weight: float = Field(10.0, ge=0.0)
    freeze_prior_head_steps: int = Field(5000, ge=0)
    structure_only_steps: int = Field(1000, ge=0)
    checkpoint_every: int = Field(1000, ge=1)
    out: str = "checkpoints"
    # what is trained: a reduced network for this CPU (tiny) or the paper's (vits14, started from init_weights)
    backbone: Literal["tiny", "vits14"] = "tiny"
    freeze_backbone: bool = Field(True, description="the paper freezes the ViT; a randomly initialised tiny ViT "
                                                    "may be trained (train_cpu.yaml)")
    match_dim: int | None = Field(None, ge=8, le=512, description="matching feature channels of a network trained "
                                  "from scratch (null: the architecture's, 128; the correlation's cost is "
                                  "proportional to it)")
    context_dim: int | None = Field(None, ge=16, le=1024, description="context features = the update operator's "
                                    "hidden size of a network trained from scratch (null: 384)")
    vit_patch: int | None = Field(None, ge=2, le=32, description="ViT patch size of a network trained from "
                                  "scratch (null: the architecture's, 14); the matching features are "
                                  "upsampled from this token grid, so a smaller patch localises finer")
    image_skip: int | None = Field(None, ge=0, le=256, description="channels of the convolutional image stem "
                                   "added to the matching and context maps (frontend/nets/extractor.py "
                                   "ImageStem); null: the architecture's (none); not in the paper")
    init_weights: str | None = Field(None, description="depth_anything_v2_vits.pth (backbone + depth head) or a "
                                                       "dinovo-slam checkpoint to start from")
    synthetic: list[str] = Field(default_factory=list,
                                 description="synthetic training sequences WORLD:FRAMES:SEED (rendered once, cached)")
    synthetic_size: tuple[int, int] = Field((320, 96), description="width, height of the synthetic renders")
    crop: tuple[int, int] | None = Field(None, description="random crop height, width (None: full image)")
    augment: bool = True
    patches_per_frame: int = Field(96, ge=4, le=1024)
    edge_radius: int = Field(6, ge=1, le=32, description="edges to frames within this many of the patch's host")
    init_frames: int = Field(8, ge=2, le=64)
    init_iterations: int = Field(8, ge=1, le=64, description="update iterations on the first init_frames before "
                                 "the next frame joins (DPVO: 8); then one frame joins per iteration")
    log_every: int = Field(10, ge=1)
    tensorboard: bool = True
    dtype: Literal["auto", "float32", "bfloat16"] = Field(
        "auto", description="bfloat16 autocast of the networks and the correlation (bundle adjustment and "
                            "geometry stay float64); auto = bfloat16 on CUDA and on a CPU with native bfloat16 "
                            "(AVX512-BF16 / AMX: the reduced network trains ~1.4x faster), float32 on any "
                            "other CPU (an AVX2 CPU emulates bfloat16: 20 s a step against 2.4 s in float32)")

    @model_validator(mode="after")
    def _every_frame_joins(self) -> "TrainConfig":
        # frames join one per iteration after init_iterations: with too few update steps the last frames of
        # every clip would never be optimised and training would silently ignore them
        joins = max(self.clip_length - self.init_frames, 0)
        if self.init_iterations + joins > self.update_steps:
            raise ValueError(f"train.update_steps ({self.update_steps}) must be at least train.init_iterations "
                             f"({self.init_iterations}) + the frames that join a clip (clip_length - init_frames "
                             f"= {joins})")
        return self


class Config(Section):
    data: DataConfig = Field(default_factory=DataConfig)
    frontend: FrontendConfig = Field(default_factory=FrontendConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def preset_path(name_or_path: str | Path) -> Path:
    """A preset name (`kitti`) or a path to a YAML file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        return p
    candidate = CONFIG_DIR / f"{name_or_path}.yaml"
    if not candidate.is_file():
        known = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))
        raise ConfigError(f"unknown config preset '{name_or_path}' (known: {known})")
    return candidate


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    if path in seen:
        raise ConfigError(f"config 'base' cycle through {path}")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections")
    base = raw.pop("base", None)
    if base is None:
        return raw
    parent = _read_yaml(preset_path(base), seen + (path,))
    return _deep_merge(parent, raw)


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """`frontend.patches_per_frame=96` -> (['frontend', 'patches_per_frame'], 96)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like section.key=value")
    key, _, value = text.partition("=")
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"override key '{key}' must name a section and a key (e.g. frontend.kind)")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        parsed = value
    return parts, parsed


def _apply_override(tree: dict[str, Any], parts: list[str], value: Any) -> None:
    node = tree
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"config key '{'.'.join(parts)}': '{p}' is not a section")
        node = child
    node[parts[-1]] = value


def _leaf_keys(prefix: str, value: Any) -> list[str]:
    """Full dotted keys under an unknown key (an unknown section names the keys given in it)."""
    if isinstance(value, dict) and value:
        return [k for sub, v in value.items() for k in _leaf_keys(f"{prefix}.{sub}", v)]
    return [prefix]


def _format_validation(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        key = ".".join(str(x) for x in err["loc"])
        if err["type"] == "extra_forbidden":
            lines += [f"unknown config key '{k}'" for k in _leaf_keys(key, err.get("input"))]
        elif err["type"] == "value_error" and isinstance(err.get("input"), dict):
            # a section's own check (its message names the keys): the section's whole input says nothing more
            lines.append(str(err["msg"]).removeprefix("Value error, "))
        else:
            lines.append(f"config key '{key}': {err['msg']} (got {err.get('input')!r})")
    return "; ".join(lines)


def _drop_other_kind_section(tree: dict[str, Any], overrides: list[tuple[list[str], Any]]) -> None:
    """`-c cpu_tiny --set frontend.kind=classical`: the preset's section for the kind it was written for goes
    (it would mean nothing for the new kind); a key of that section given on the command line is still an error."""
    kinds = [v for parts, v in overrides if parts == ["frontend", "kind"]]
    frontend = tree.get("frontend")
    if not kinds or not isinstance(frontend, dict):
        return
    old, new = _kind_section(frontend.get("kind", "classical")), _kind_section(kinds[-1])
    if old != new and isinstance(frontend.get(old), dict):
        dropped = frontend.pop(old)
        logging.getLogger("dinovo_slam.config").info(
            "frontend.kind=%s: the preset's frontend.%s keys (%s) do not apply and are dropped",
            kinds[-1], old, ", ".join(dropped))


def load_config(preset: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a preset (default: `default`), apply dotted overrides, validate."""
    tree = _read_yaml(preset_path(preset or "default"))
    parsed = [parse_override(text) for text in overrides or []]
    _drop_other_kind_section(tree, parsed)
    for parts, value in parsed:
        _apply_override(tree, parts, value)
    try:
        return Config.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc)) from None


def save_config(cfg: Config, path: Path) -> None:
    path.write_text(cfg.to_yaml())
