"""Camera paths of the synthetic worlds: closed street routes and a handheld indoor sweep.

Map frame: x east, y north, z up (metres). Camera frame: x right, y down, z forward.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def camera_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """R_mc of a camera heading `yaw` (rad, from +x towards +y), pitched up by `pitch`, rolled by `roll`."""
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = np.array([c, s, 0.0])
    right = np.array([s, -c, 0.0])
    down = np.cross(fwd, right)  # = (0, 0, -1)
    level = np.stack([right, down, fwd], axis=1)
    cp, sp = np.cos(pitch), np.sin(pitch)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])  # tilts the optical axis up (-y)
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return level @ Rx @ Rz


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _periodic_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (sigma in samples) of a closed sequence along axis 0, by FFT."""
    n = x.shape[0]
    f = np.fft.rfftfreq(n)
    g = np.exp(-2.0 * (np.pi * f * sigma) ** 2)
    return np.fft.irfft(np.fft.rfft(x, axis=0) * g[:, None], n=n, axis=0)


def _resample_closed(pts: np.ndarray, spacing: float) -> tuple[np.ndarray, float]:
    closed = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s[-1])
    m = max(int(round(length / spacing)), 8)
    q = np.arange(m) * (length / m)
    out = np.stack([np.interp(q, s, closed[:, k]) for k in range(2)], axis=1)
    return out, length


@dataclass
class Route:
    """A closed road centreline, densely and uniformly sampled (counter-clockwise)."""

    points: np.ndarray  # (M, 2)
    tangent: np.ndarray  # (M, 2) unit
    left: np.ndarray  # (M, 2) unit, tangent turned +90 degrees (towards the inside of the loop)
    curvature: np.ndarray  # (M,) 1/m, positive turning left
    length: float

    @property
    def spacing(self) -> float:
        return self.length / len(self.points)

    def at(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Periodic linear interpolation of per-sample `values` at arc lengths `s`."""
        m = len(self.points)
        x = np.mod(np.asarray(s, np.float64), self.length) / self.spacing
        i0 = np.floor(x).astype(np.int64) % m
        i1 = (i0 + 1) % m
        w = (x - np.floor(x)).reshape(-1, *([1] * (values.ndim - 1)))
        return values[i0] * (1 - w) + values[i1] * w


def rounded_rect_route(width: float, height: float, radius: float, spacing: float = 0.25,
                       smooth_m: float = 4.0) -> Route:
    """A rounded rectangle centred at the origin, starting mid-bottom heading +x, smoothed so that the
    curvature has no jumps (the heading rate ramps in and out of the turns)."""
    hw, hh, r = width / 2.0, height / 2.0, radius
    pieces = []

    def line(a, b):
        n = max(int(np.ceil(np.linalg.norm(np.subtract(b, a)) / 0.05)), 1)
        return np.linspace(a, b, n, endpoint=False)

    def arc(cx, cy, a0):
        n = max(int(np.ceil(r * np.pi / 2 / 0.05)), 4)
        a = a0 + np.linspace(0.0, np.pi / 2, n, endpoint=False)
        return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)

    pieces.append(line((0.0, -hh), (hw - r, -hh)))
    pieces.append(arc(hw - r, -hh + r, -np.pi / 2))
    pieces.append(line((hw, -hh + r), (hw, hh - r)))
    pieces.append(arc(hw - r, hh - r, 0.0))
    pieces.append(line((hw - r, hh), (-hw + r, hh)))
    pieces.append(arc(-hw + r, hh - r, np.pi / 2))
    pieces.append(line((-hw, hh - r), (-hw, -hh + r)))
    pieces.append(arc(-hw + r, -hh + r, np.pi))
    pieces.append(line((-hw + r, -hh), (0.0, -hh)))
    pts, _ = _resample_closed(np.vstack(pieces), spacing)
    pts = _periodic_smooth(pts, smooth_m / spacing)
    pts, length = _resample_closed(pts, spacing)
    nxt, prv = np.roll(pts, -1, 0), np.roll(pts, 1, 0)
    tan = nxt - prv
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    left = np.stack([-tan[:, 1], tan[:, 0]], 1)
    heading = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    dh = np.gradient(np.concatenate([heading[-1:] - 2 * np.pi, heading, heading[:1] + 2 * np.pi]))[1:-1]
    curv = dh / (length / len(pts))
    return Route(pts, tan, left, curv, length)


def _periodic_wiggle(rng: np.random.Generator, amplitude: float, cycles: tuple[int, ...]):
    """f(phase in [0, 1)) = sum of sinusoids with integer cycles per loop (so it closes), random phases."""
    phases = rng.uniform(0, 2 * np.pi, len(cycles))
    amps = amplitude * rng.uniform(0.5, 1.0, len(cycles)) / np.sqrt(len(cycles))

    def f(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, np.float64)
        return sum(a * np.sin(2 * np.pi * c * u + p) for a, c, p in zip(amps, cycles, phases))

    return f


@dataclass(frozen=True)
class DrivePlan:
    lane_offset_m: float = 2.0  # to the right of the centreline (right-hand traffic)
    height_m: float = 1.65
    slow_in_turns: float = 9.0  # speed ~ 1 / (1 + slow_in_turns * |curvature|)


def drive_poses(route: Route, frames: int, rng: np.random.Generator, plan: DrivePlan = DrivePlan()) -> np.ndarray:
    """(frames, 4, 4) T_mc driving once around `route`; the last pose equals the first exactly."""
    m = len(route.points)
    s_dense = np.arange(m) * route.spacing
    u_dense = s_dense / route.length
    weave = _periodic_wiggle(rng, 0.35, (2, 5, 9))
    bob = _periodic_wiggle(rng, 0.025, (7, 23, 41))
    yaw_j = _periodic_wiggle(rng, np.deg2rad(0.8), (3, 11, 29))
    pitch_j = _periodic_wiggle(rng, np.deg2rad(0.5), (5, 17, 37))
    roll_j = _periodic_wiggle(rng, np.deg2rad(0.4), (4, 13, 31))
    lateral = plan.lane_offset_m + weave(u_dense)
    cam_xy = route.points - lateral[:, None] * route.left
    # heading of the camera's own path (so that it looks along its motion), unwrapped around the loop
    tan = np.roll(cam_xy, -1, 0) - np.roll(cam_xy, 1, 0)
    yaw_dense = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    # time parametrisation: slower in turns
    speed = 1.0 / (1.0 + plan.slow_in_turns * np.abs(_smooth_closed_1d(route.curvature, 8.0 / route.spacing)))
    tau = np.concatenate([[0.0], np.cumsum(route.spacing / speed)])
    s_knots = np.arange(m + 1) * route.spacing
    n = max(int(frames), 1)
    tau_k = np.linspace(0.0, tau[-1], n) if n > 1 else np.zeros(1)
    s_k = np.interp(tau_k, tau, s_knots)
    s_k[-1] = route.length if n > 1 else 0.0
    xy = route.at(s_k, cam_xy)
    yaw_closed = np.concatenate([yaw_dense, yaw_dense[:1] + 2 * np.pi])
    yaw = np.interp(s_k, s_knots, yaw_closed)
    u_k = s_k / route.length
    poses = np.empty((n, 4, 4))
    for i in range(n):
        R = camera_rotation(yaw[i] + yaw_j(u_k[i]), pitch_j(u_k[i]), roll_j(u_k[i]))
        poses[i] = pose(R, [xy[i, 0], xy[i, 1], plan.height_m + bob(u_k[i])])
    if n > 1:
        poses[-1] = poses[0]
    return poses


def _smooth_closed_1d(x: np.ndarray, sigma: float) -> np.ndarray:
    return _periodic_smooth(x[:, None], sigma)[:, 0]


def sweep_poses(frames: int, rng: np.random.Generator, centre=(0.0, -0.4, 1.4), facing: float = np.pi / 2,
                period_frames: float = 420.0) -> np.ndarray:
    """(frames, 4, 4) T_mc of a handheld camera sweeping side to side while panning, bobbing and tilting.

    About 1-2 cm and under a degree per frame; the pattern repeats every `period_frames`.
    """
    w = 2 * np.pi / period_frames
    ph = rng.uniform(0, 2 * np.pi, 8)
    k = np.arange(max(int(frames), 1), dtype=np.float64)
    x = centre[0] + 1.1 * np.sin(w * k + ph[0])
    y = centre[1] + 0.35 * np.sin(2 * w * k + ph[1])
    z = centre[2] + 0.12 * np.sin(3 * w * k + ph[2])
    yaw = facing - np.deg2rad(45.0) * np.sin(w * k + ph[0] + 0.6) + np.deg2rad(6.0) * np.sin(2.7 * w * k + ph[3])
    pitch = np.deg2rad(-12.0) + np.deg2rad(7.0) * np.sin(1.7 * w * k + ph[4])
    roll = np.deg2rad(3.0) * np.sin(2.3 * w * k + ph[5])
    poses = np.empty((len(k), 4, 4))
    for i in range(len(k)):
        poses[i] = pose(camera_rotation(yaw[i], pitch[i], roll[i]), [x[i], y[i], z[i]])
    return poses


def path_length(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()) if len(poses) > 1 else 0.0
