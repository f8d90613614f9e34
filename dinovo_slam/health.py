"""Is a run in trouble? Per-frame health samples from the frontend, and a monitor that names degenerate
stretches, without ground truth.

The frontend (`WindowOutputs.health_sample`, both frontends) measures at its newest keyframe:
- `tracked`: patches hosted by an older keyframe with an edge of backend strength (min weight >=
  `backend.min_weight`) into the newest keyframe;
- `inlier_fraction`: of the window's edges (self-edges into a patch's own host left out), the fraction of
  backend strength (outlier rejection sets weights to 0);
- `step`: the camera step between the last two keyframes, per frame, in the map's units; `normalised_step`:
  that step over the median depth of the patches seen in the newest keyframe (scale-invariant);
- `depth_rescale`: the median ratio of each patch's depth now to its depth at the previous sample (a
  whole-window depth rescale shows up here);
- `parallax_px`: the median translation-induced flow (full image pixels) of the newest keyframe's seen
  patches reprojected into the keyframe `HEALTH_PARALLAX_KEYFRAMES` back, with the full relative pose minus
  with its rotation alone: the part of the motion that constrains depth; `rotation_deg` the rotation between
  the two keyframes, `span_frames` their distance in frames.

`HealthMonitor` takes one sample per tracked frame and flags, each as a stretch of frames:
- `scale`: while the camera moves (normalised step >= `MIN_NORMALISED_STEP`), its step changes by more than
  `SCALE_CHANGE_FACTOR` within `SCALE_WINDOW` keyframes. True speed changes slowly (a car needs seconds to
  halve its speed), so such a change is the map's scale collapsing or exploding. The step in map units is
  judged, not the normalised step: the median depth of the tracked patches changes with what is in view (on
  the synthetic drive it went from 13 m to 32 m in 8 frames of a turn, every patch depth within 4% of the
  truth), which moved the normalised step x2.6 on a clean run; the step changed at most x1.3 on that drive. Braking hard
  or pulling away from a standstill can change the true speed x2 in 10 frames at 10 Hz, and is flagged too;
- `depth_rescale`: the patch depths are rescaled by more than `SCALE_CHANGE_FACTOR` within `SCALE_WINDOW`
  keyframes (the product of the per-sample ratios);
- `low_inliers`: the inlier fraction is below `MIN_INLIER_FRACTION`;
- `few_tracked`: fewer than `min_tracked` patches are seen in the newest keyframe;
- `rotation_without_parallax`: the camera turns by more than `ROTATION_MIN_DEG_PER_FRAME` per frame while
  the translation-induced parallax stays under `MAX_PARALLAX_PX`, for `ROTATION_MIN_FRAMES` keyframes or
  more (depth and scale are not observable then).
It logs one warning per stretch, when the stretch has ended (naming its frames and worst value), and gives a
JSON-able record per segment (the frames between two tracking re-initialisations).

Nothing here imports torch: the frontend imports `HealthSample` from this module.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger("dinovo_slam.health")

# --- thresholds (documented in the module docstring and README) -----------------------------------------
SCALE_WINDOW = 10  # keyframe samples within which a scale change counts as sudden
SCALE_CHANGE_FACTOR = 2.0  # the step or the patch depths changing by more than this within SCALE_WINDOW
SCALE_SMOOTHING = 3  # the step judged is the centred median of this many samples (a one-sample spike of the
#                      newest, least optimised pose is not a scale change); costs one sample of delay
MIN_NORMALISED_STEP = 0.002  # per-frame step / median depth below which the camera counts as standing still
#                              and the step is noise (KITTI: 3 cm per frame at 15 m depth); not judged
MIN_INLIER_FRACTION = 0.5  # fewer inlier edges than this fraction of the window's edges: degraded
MIN_TRACKED = 50  # fewer tracked patches than this in the newest keyframe (the default; the pipeline passes
#                   patches_per_frame / 2: half of one keyframe's patches; healthy runs see 8-10 keyframes' worth)
ROTATION_MIN_DEG_PER_FRAME = 2.0  # a turn this fast or faster ...
MAX_PARALLAX_PX = 1.0  # ... with less translation-induced parallax than this (image pixels) ...
ROTATION_MIN_FRAMES = 3  # ... for this many keyframe samples in a row: rotation without parallax
MIN_STRETCH_SAMPLES = 2  # low_inliers / few_tracked must hold this many samples in a row (one bad frame is not
#                          a stretch)
MERGE_GAP = 2  # flagged samples this many apart or closer belong to one stretch (one unflagged sample between
#               them does not split it: a value hovering at a threshold gives one warning, not many)

KINDS = ("scale", "depth_rescale", "low_inliers", "few_tracked", "rotation_without_parallax")
DESCRIPTIONS = {
    "scale": "camera step changed x{v:.2f} within {w} keyframes: scale collapsing or exploding (or the true "
             "speed changed that much)",
    "depth_rescale": "patch depths rescaled x{v:.2f} within {w} keyframes: scale collapsing or exploding",
    "low_inliers": "inlier fraction down to {v:.2f} (< {t}): too few inlier edges",
    "few_tracked": "only {v:.0f} patches tracked (< {t})",
    "rotation_without_parallax": "rotation without parallax (parallax down to {v:.2f} px < {t} px while "
                                 "turning > {r} deg/frame): depth and scale unobservable",
}


@dataclass(frozen=True)
class HealthSample:
    """What the frontend says about its newest keyframe (see the module docstring)."""

    keyframe: int  # newest keyframe's frame id
    tracked: int
    edges: int  # window edges counted by inlier_fraction
    inlier_fraction: float
    step: float  # camera step between the last two keyframes, per frame (the map's units)
    normalised_step: float  # step / median_depth; nan without a seen patch
    median_depth: float  # of the patches seen in the newest keyframe (the map's units)
    depth_rescale: float  # median depth now / at the previous sample; nan when no patch is shared
    parallax_px: float  # translation-induced flow (image pixels) to the keyframe span_frames back
    rotation_deg: float  # rotation between those two keyframes
    span_frames: int

    @property
    def rotation_deg_per_frame(self) -> float:
        return self.rotation_deg / self.span_frames if self.span_frames > 0 else 0.0


@dataclass
class _Stretch:
    kind: str
    first: int  # sample positions within the segment
    last: int
    worst: float

    def record(self, frames: list[int]) -> dict[str, Any]:
        return {"kind": self.kind, "first_frame": frames[self.first], "last_frame": frames[self.last],
                "worst_value": _round(self.worst)}


def _round(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 4)


class _StretchTracker:
    """Flagged samples of one kind -> stretches. A flag covers samples first..last; flags MERGE_GAP samples
    apart or closer join one stretch. `lookback`: how far before its own sample a later flag can start (a
    change detector flags an interval ending at the newest sample); a stretch closes once no later flag
    can join it."""

    def __init__(self, kind: str, worse: str, min_samples: int = 1, lookback: int = 0) -> None:
        self.kind, self.worse, self.min_samples, self.lookback = kind, worse, min_samples, lookback
        self.open: _Stretch | None = None
        self.closed: list[_Stretch] = []
        self.flags = 0  # flags in the open stretch

    def flag(self, first: int, last: int, value: float) -> None:
        s = self.open
        if s is not None and first <= s.last + MERGE_GAP:
            s.first, s.last = min(s.first, first), max(s.last, last)
            s.worst = max(s.worst, value) if self.worse == "max" else min(s.worst, value)
            self.flags += 1
            return
        self._close()
        self.open, self.flags = _Stretch(self.kind, first, last, value), 1

    def tick(self, position: int) -> list[_Stretch]:
        """After sample `position`: close the open stretch if no later flag can join it; returns what closed."""
        if self.open is not None and position + 1 - self.lookback > self.open.last + MERGE_GAP:
            return self._close()
        return []

    def _close(self) -> list[_Stretch]:
        s, self.open = self.open, None
        if s is None or self.flags < self.min_samples:
            return []
        self.closed.append(s)
        return [s]

    def finish(self) -> list[_Stretch]:
        return self._close()


class _ChangeDetector:
    """A series changing by more than `factor` within `window` samples. `add` returns, for each minimal such
    interval (no shorter interval inside it changes that much), its first and last sample and the change
    over the whole window then; `max_factor` is the largest change within any window so far."""

    def __init__(self, window: int, factor: float) -> None:
        self.log_factor = math.log(factor)
        self.values: deque[tuple[int, float]] = deque(maxlen=window)  # (position, log value)
        self.max_factor = 1.0

    def add(self, position: int, log_value: float) -> tuple[int, int, float] | None:
        self.values.append((position, log_value))
        logs = [v for _, v in self.values]
        factor = math.exp(max(logs) - min(logs))
        self.max_factor = max(self.max_factor, factor)
        lo = hi = log_value
        for k in range(len(logs) - 2, -1, -1):  # grow the interval backwards from the newest sample
            lo, hi = min(lo, logs[k]), max(hi, logs[k])
            if hi - lo > self.log_factor:
                inner = logs[k:-1]  # the same interval without the newest sample
                if max(inner) - min(inner) > self.log_factor:
                    return None  # not minimal: reported already
                return self.values[k][0], position, factor
        return None


class HealthMonitor:
    """Takes a health sample per tracked frame; flags degenerate stretches; one record per segment."""

    def __init__(self, min_tracked: int = MIN_TRACKED, min_inlier_fraction: float = MIN_INLIER_FRACTION,
                 scale_window: int = SCALE_WINDOW, scale_factor: float = SCALE_CHANGE_FACTOR) -> None:
        self.min_tracked, self.min_inlier_fraction = int(min_tracked), float(min_inlier_fraction)
        self.scale_window, self.scale_factor = int(scale_window), float(scale_factor)
        self.records: list[dict[str, Any]] = []
        self._reinitialisations: int | None = None
        self._segment = -1
        self._finished = False
        self._new_segment(first_frame=None)

    # --- input ----------------------------------------------------------------------------------------
    def add(self, frame: int, sample: HealthSample | None, reinitialisations: int = 0) -> None:
        """One tracked frame: its sample (None before initialisation) and the frontend's count of
        re-initialisations so far (a change starts a new segment)."""
        if self._reinitialisations is not None and reinitialisations != self._reinitialisations:
            self._end_segment()
            self._new_segment(first_frame=frame)
        self._reinitialisations = reinitialisations
        seg = self._seg
        if seg["first_frame"] is None:
            seg["first_frame"] = frame
        seg["last_frame"] = frame
        seg["frames"] += 1
        if sample is None or sample.keyframe == self._last_keyframe:
            return  # not initialised, or no new keyframe: nothing new to judge
        self._last_keyframe = sample.keyframe
        pos = len(self._frames)
        self._frames.append(frame)
        self._samples.append(sample)
        self._judge(pos, sample)

    def _judge(self, pos: int, s: HealthSample) -> None:
        t = self._trackers
        if s.inlier_fraction < self.min_inlier_fraction:
            t["low_inliers"].flag(pos, pos, s.inlier_fraction)
        if s.tracked < self.min_tracked:
            t["few_tracked"].flag(pos, pos, float(s.tracked))
        if s.rotation_deg_per_frame > ROTATION_MIN_DEG_PER_FRAME and s.parallax_px < MAX_PARALLAX_PX:
            t["rotation_without_parallax"].flag(pos, pos, s.parallax_px)
        # depth rescale: the product of the per-sample ratios (a missing ratio is no change)
        r = s.depth_rescale
        self._log_depth += math.log(r) if math.isfinite(r) and r > 0 else 0.0
        hit = self._depth_change.add(pos, self._log_depth)
        if hit is not None:
            t["depth_rescale"].flag(*hit)
        # the step: centred median of SCALE_SMOOTHING samples, so judged SCALE_SMOOTHING // 2 samples late
        half = SCALE_SMOOTHING // 2
        if pos >= half:
            self._judge_step(pos - half, self._samples[-SCALE_SMOOTHING:])
        for tracker in t.values():
            self._log_closed(tracker.tick(pos))

    def _judge_step(self, pos: int, neighbourhood: list[HealthSample]) -> None:
        moving = [s for s in neighbourhood if math.isfinite(s.normalised_step) and s.step > 0]
        if not moving or float(np.median([s.normalised_step for s in moving])) < MIN_NORMALISED_STEP:
            return  # standing still: the step is noise
        step = float(np.median([s.step for s in moving]))
        self._normalised_change.add(pos, math.log(float(np.median([s.normalised_step for s in moving]))))
        hit = self._step_change.add(pos, math.log(step))
        if hit is not None:
            self._trackers["scale"].flag(*hit)

    # --- segments ---------------------------------------------------------------------------------------
    def _new_segment(self, first_frame: int | None) -> None:
        self._segment += 1
        self._seg: dict[str, Any] = {"segment": self._segment, "first_frame": first_frame, "last_frame": None,
                                     "frames": 0}
        self._frames: list[int] = []  # frame of each judged sample (one per new keyframe)
        self._samples: list[HealthSample] = []
        self._last_keyframe: int | None = None
        self._log_depth = 0.0
        self._step_change = _ChangeDetector(self.scale_window, self.scale_factor)
        self._normalised_change = _ChangeDetector(self.scale_window, self.scale_factor)  # reported only
        self._depth_change = _ChangeDetector(self.scale_window, self.scale_factor)
        # a change interval starts up to a window before its newest sample (the step's: judged late as well)
        self._trackers = {
            "scale": _StretchTracker("scale", "max", lookback=self.scale_window + SCALE_SMOOTHING // 2),
            "depth_rescale": _StretchTracker("depth_rescale", "max", lookback=self.scale_window),
            "low_inliers": _StretchTracker("low_inliers", "min", MIN_STRETCH_SAMPLES),
            "few_tracked": _StretchTracker("few_tracked", "min", MIN_STRETCH_SAMPLES),
            "rotation_without_parallax": _StretchTracker("rotation_without_parallax", "min", ROTATION_MIN_FRAMES),
        }

    def _end_segment(self) -> None:
        if self._seg["frames"] == 0:
            return
        half = SCALE_SMOOTHING // 2  # the last steps were waiting for their right-hand neighbours
        n = len(self._samples)
        for k in range(max(0, n - half), n):
            self._judge_step(k, self._samples[max(0, k - half):])
        for tracker in self._trackers.values():
            self._log_closed(tracker.finish())
        self.records.append(self._record())

    def _log_closed(self, stretches: list[_Stretch]) -> None:
        for s in stretches:
            rec = s.record(self._frames)
            log.warning("health: frames %d-%d (segment %d): %s", rec["first_frame"], rec["last_frame"],
                        self._segment, self._describe(s.kind, s.worst))

    def _describe(self, kind: str, value: float) -> str:
        thresholds = {"low_inliers": self.min_inlier_fraction, "few_tracked": self.min_tracked,
                      "rotation_without_parallax": MAX_PARALLAX_PX}
        return DESCRIPTIONS[kind].format(v=value, w=self.scale_window, t=thresholds.get(kind),
                                         r=ROTATION_MIN_DEG_PER_FRAME)

    def _record(self) -> dict[str, Any]:
        warnings = sorted((s for t in self._trackers.values() for s in t.closed), key=lambda s: (s.first, s.kind))
        tracked = [s.tracked for s in self._samples]
        inliers = [s.inlier_fraction for s in self._samples]
        return {**self._seg, "keyframes_judged": len(self._samples),
                "status": "degraded" if warnings else "ok",
                "warnings": [s.record(self._frames) for s in warnings],
                "tracked_min": int(min(tracked)) if tracked else None,
                "tracked_median": _round(float(np.median(tracked))) if tracked else None,
                "inlier_fraction_min": _round(min(inliers)) if inliers else None,
                "inlier_fraction_median": _round(float(np.median(inliers))) if inliers else None,
                "max_step_change_factor": _round(self._step_change.max_factor),
                "max_normalised_step_change_factor": _round(self._normalised_change.max_factor),
                "max_depth_rescale_factor": _round(self._depth_change.max_factor),
                "frames_without_parallax": sum(1 for s in self._samples if s.parallax_px < MAX_PARALLAX_PX)}

    # --- output ---------------------------------------------------------------------------------------
    def finish(self) -> list[dict[str, Any]]:
        """Close the current segment; the records of every segment. Later calls return the same records."""
        if not self._finished:
            self._end_segment()
            self._finished = True
        return self.records

    def summary(self) -> str:
        """One line for the end of the run: "health: ok", or the degraded stretches (closes the monitor)."""
        bad = [(r["segment"], w) for r in self.finish() for w in r["warnings"]]
        if not bad:
            return "health: ok"
        parts = [f"{w['kind']} frames {w['first_frame']}-{w['last_frame']} (worst {w['worst_value']})"
                 for _, w in bad]
        return f"health: degraded, {len(bad)} stretch{'es' if len(bad) > 1 else ''}: " + "; ".join(parts)
