"""Synthetic worlds with exact ground truth, rendered by ray casting (open3d) into the KITTI layout.

- `driving_loop`: streets lined with textured buildings, trees, poles and parked cars; one closed loop at
  KITTI-like speed (about 0.7 m a frame at 10 Hz) and intrinsics (640 x 192, fx = fy = 369).
- `indoor_sweep`: a furnished, textured room seen by a handheld camera (640 x 480, f = 500, 30 Hz) that
  sweeps side to side (1-2 cm and under a degree a frame).
- `aliasing`: a street loop built from identical modules and identical corners, so that different places
  look alike (a trap for loop detectors); only the distant skyline differs between streets.
- `city`: a street grid driven like KITTI (1241 x 376, KITTI 00-02 intrinsics, 10 Hz, 8-12 m/s) with 90-degree
  turns, moving cars and exposure changes; short drives, or from 3000 frames a tour with loops and stretches
  driven again in the same and the opposite direction (city.py, city_route.py). Also writes grey image_0.

`render_world` writes `OUT/sequences/00/{image_2,depth}/%06d.png`, `calib.txt`, `times.txt`,
`OUT/poses/00.txt` (T_wc, world = first camera) and `OUT/world.json`. `build_world` gives the same world
in memory (poses, intrinsics, a renderer) for tests and training.
"""
from __future__ import annotations

from .worlds import DEFAULTS, WORLDS, SynthWorld, build_world, camera_path, parse_clip, parse_size
from .writer import load_world_frame_depth, render_world

__all__ = ["WORLDS", "DEFAULTS", "SynthWorld", "build_world", "camera_path", "render_world",
           "load_world_frame_depth", "parse_clip", "parse_size"]
