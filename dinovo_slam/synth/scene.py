"""Planar-faced worlds and their renderer (open3d tensor `RaycastingScene`, one ray per pixel).

A world is a set of triangles, each belonging to a *face*: a plane with a texture frame (origin, in-plane
axes u and v in metres) and a material (main tile with a metric size, a grey detail tile at a smaller
metric size that modulates it, a tint). A pixel's colour is the trilinear texture lookup at the hit point's
(u, v), at the level of detail of the pixel's footprint, times a mild Lambertian shading by the face normal.
Rays that hit nothing see a sky gradient with clouds (depth 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..types import Intrinsics
from .textures import TILE, TextureBank

MAX_DEPTH_M = 255.0  # the KITTI 16-bit depth PNG holds up to 65535 / 256 m
_LOD_BIAS = 0.0  # mip level bias (negative = sharper, with some shimmer between frames)
_AMBIENT = 0.62  # shading = ambient + (1 - ambient) * max(0, n . light): mild


@dataclass(frozen=True)
class Material:
    """Main tile `tex` covering `size_m` metres per tile, modulated by grey tile `detail`."""

    tex: str
    size_m: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    detail: str = "detail0"
    detail_size_m: float = 0.6
    detail_weight: float = 0.3


# face record columns
_O, _U, _V, _N = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
_TEX0, _K0, _TEX1, _K1, _W = 12, 13, 14, 15, 16
_TINT = slice(17, 20)
_FACE_COLS = 20


class _NoTextures:
    """A stand-in texture bank for building geometry only: every material gets tile 0, nothing is drawn."""

    def index(self, name: str) -> int:
        return 0


GEOMETRY_ONLY = _NoTextures()  # pass to a world's builder for its faces without generating textures


class SceneBuilder:
    """Collects textured planar faces (quads, boxes, triangle strips) in a map frame."""

    def __init__(self, bank: "TextureBank | _NoTextures") -> None:
        self.bank = bank
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._tri_face: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._nv = 0
        self.boxes: list[dict] = []  # centre, size, yaw, z0 of every box (for tests and world.json)
        self._dynamic_from: int | None = None  # triangles from here on move (cast per frame, not in the BVH)
        # (centre, unit normal, half of the shorter side) of every quad: known points of the world for tests
        self.landmarks: list[tuple[np.ndarray, np.ndarray, float]] = []

    # ---- faces
    def face(self, origin, u_axis, v_axis, material: Material) -> int:
        """A texture frame: (u, v) of a point p = ((p - origin) . u_axis, (p - origin) . v_axis) metres."""
        u = np.asarray(u_axis, np.float64)
        v = np.asarray(v_axis, np.float64)
        u = u / np.linalg.norm(u)
        v = v - u * float(u @ v)
        v = v / np.linalg.norm(v)
        n = np.cross(u, v)
        row = np.zeros(_FACE_COLS)
        row[_O] = origin
        row[_U] = u
        row[_V] = v
        row[_N] = n
        row[_TEX0] = self.bank.index(material.tex)
        row[_K0] = TILE / material.size_m
        row[_TEX1] = self.bank.index(material.detail)
        row[_K1] = TILE / material.detail_size_m
        row[_W] = material.detail_weight
        row[_TINT] = material.tint
        self._faces.append(row)
        return len(self._faces) - 1

    def triangles(self, verts: np.ndarray, tris: np.ndarray, face_id: int) -> None:
        verts = np.asarray(verts, np.float64).reshape(-1, 3)
        tris = np.asarray(tris, np.int64).reshape(-1, 3)
        self._verts.append(verts)
        self._tris.append(tris + self._nv)
        self._tri_face.append(np.full(len(tris), face_id, np.int64))
        self._nv += len(verts)

    def triangle_count(self) -> int:
        return sum(len(t) for t in self._tris)

    def begin_dynamic(self) -> None:
        """Everything added from now on moves: the scene shades it but leaves it out of its static BVH."""
        self._dynamic_from = self.triangle_count()

    def quad(self, p0, edge_u, edge_v, material: Material, landmark: bool = True) -> int:
        """Rectangle p0, p0+U, p0+U+V, p0+V, textured from p0 along U (u) and V (v)."""
        p0 = np.asarray(p0, np.float64)
        U = np.asarray(edge_u, np.float64)
        V = np.asarray(edge_v, np.float64)
        fid = self.face(p0, U, V, material)
        self.triangles(np.stack([p0, p0 + U, p0 + U + V, p0 + V]), [[0, 1, 2], [0, 2, 3]], fid)
        if landmark:
            n = np.cross(U, V)
            self.landmarks.append((p0 + 0.5 * (U + V), n / np.linalg.norm(n),
                                   0.5 * min(float(np.linalg.norm(U)), float(np.linalg.norm(V)))))
        return fid

    def box(self, center_xy, size, yaw: float, side: Material, top: Material | None = None,
            z0: float = 0.0, record: bool = True, landmark: bool = True) -> None:
        """An upright box: footprint centre (x, y), size (length along yaw, width, height), from z0 up.

        Side faces are textured left to right as seen from outside, v pointing down from the top edge
        (pictures upright); the top is textured in its own frame. No bottom face.
        """
        cx, cy = float(center_xy[0]), float(center_xy[1])
        lx, ly, h = (float(s) for s in size)
        c, s = np.cos(yaw), np.sin(yaw)
        ax = np.array([c, s, 0.0])
        ay = np.array([-s, c, 0.0])
        ctr = np.array([cx, cy, z0])
        # footprint corners counter-clockwise seen from above
        corners = [ctr + sx * 0.5 * lx * ax + sy * 0.5 * ly * ay for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        up = np.array([0.0, 0.0, h])
        for i in range(4):
            a, b = corners[i], corners[(i + 1) % 4]
            # outside is to the right of a->b (CCW footprint): seen from outside, a is on the left
            self.quad(a + up, b - a, -up, side, landmark)
        if top is not None:
            self.quad(corners[0] + up, corners[1] - corners[0], corners[3] - corners[0], top, landmark)
        if record:
            self.boxes.append({"center": [cx, cy], "z0": z0, "size": [lx, ly, h], "yaw": float(yaw)})

    def geometry(self, T_wm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (world frame) and the static triangles only (what stays in place), without a Scene."""
        R, t = T_wm[:3, :3], T_wm[:3, 3]
        verts = np.concatenate(self._verts) @ R.T + t
        tris = np.concatenate(self._tris)
        return verts, tris[:self._dynamic_from] if self._dynamic_from is not None else tris

    def build(self, T_wm: np.ndarray, sky: "SkyModel") -> "Scene":
        """Freeze into a renderable scene, moving everything from the map frame into the world frame."""
        R, t = T_wm[:3, :3], T_wm[:3, 3]
        verts = np.concatenate(self._verts) @ R.T + t
        faces = np.stack(self._faces)
        faces[:, _O] = faces[:, _O] @ R.T + t
        for sl in (_U, _V, _N):
            faces[:, sl] = faces[:, sl] @ R.T
        lm_p = np.array([p for p, _, _ in self.landmarks]).reshape(-1, 3) @ R.T + t
        lm_n = np.array([n for _, n, _ in self.landmarks]).reshape(-1, 3) @ R.T
        lm_r = np.array([r for _, _, r in self.landmarks], np.float64)
        return Scene(verts, np.concatenate(self._tris), np.concatenate(self._tri_face), faces, self.bank,
                     sky.transformed(R), lm_p, lm_n, lm_r, static_triangles=self._dynamic_from)


@dataclass(frozen=True)
class SkyModel:
    """Sky colour by direction: horizon-to-zenith gradient with clouds; `up`, `north` and `sun` in world."""

    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    north: tuple[float, float, float] = (0.0, 1.0, 0.0)
    sun: tuple[float, float, float] = (0.3, -0.4, 0.87)  # direction towards the light
    horizon: tuple[float, float, float] = (0.80, 0.85, 0.92)
    zenith: tuple[float, float, float] = (0.32, 0.52, 0.84)
    cloud_weight: float = 0.35

    def transformed(self, R: np.ndarray) -> "SkyModel":
        def rot(x):
            return tuple(float(v) for v in R @ np.asarray(x))

        sun = R @ np.asarray(self.sun)
        return SkyModel(rot(self.up), rot(self.north), tuple(float(v) for v in sun / np.linalg.norm(sun)),
                        self.horizon, self.zenith, self.cloud_weight)


# per-triangle shading table columns (float32)
_TU, _TV = slice(0, 3), slice(3, 6)  # (u, v) metres at vertex A, and B - A, C - A
_TN = slice(6, 9)
_TK0, _TK1, _TT0, _TT1, _TW = 9, 10, 11, 12, 13
_TTINT = slice(14, 17)
_TSHADE = slice(17, 19)  # shading seen from the side the normal points to, and from the other side
_TRI_COLS = 19


class Scene:
    """A frozen world in the world frame; `render(T_wc, K, w, h)` gives RGB uint8 and z-depth (m)."""

    def __init__(self, verts, tris, tri_face, faces, bank: TextureBank, sky: SkyModel, landmark_points,
                 landmark_normals, landmark_radius, static_triangles: int | None = None) -> None:
        import open3d as o3d

        self.vertices = verts
        self.triangles = tris
        self.tri_face = tri_face
        self.faces = faces
        self.bank = bank
        self.sky = sky
        self.landmark_points = landmark_points
        self.landmark_normals = landmark_normals
        self.landmark_radius = landmark_radius  # the face extends at least this far around the point
        # triangles [static_triangles:] move: shaded from the same table, cast per frame by their owner
        self.static_triangles = len(tris) if static_triangles is None else int(static_triangles)
        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                               o3d.core.Tensor(tris[:self.static_triangles].astype(np.uint32)))
        self._table_t = np.ascontiguousarray(self._triangle_table().T)
        self._ray_cache: dict[tuple, tuple] = {}
        self._sky_tex = bank.index("sky")

    def _triangle_table(self) -> np.ndarray:
        """Per triangle: texture coordinates (metres) of its corners, normal, material and shading."""
        f = self.faces[self.tri_face]
        tab = np.zeros((len(self.triangles), _TRI_COLS), np.float64)
        A, B, C = (self.vertices[self.triangles[:, i]] for i in range(3))
        for sl, axis in ((_TU, _U), (_TV, _V)):
            ax = f[:, axis]
            ua = np.einsum("ij,ij->i", A - f[:, _O], ax)
            tab[:, sl] = np.stack([ua, np.einsum("ij,ij->i", B - A, ax), np.einsum("ij,ij->i", C - A, ax)], 1)
        tab[:, _TN] = f[:, _N]
        tab[:, _TK0] = f[:, _K0]
        tab[:, _TK1] = f[:, _K1]
        tab[:, _TT0] = f[:, _TEX0]
        tab[:, _TT1] = f[:, _TEX1]
        tab[:, _TW] = f[:, _W] * 2.0
        tab[:, _TTINT] = f[:, _TINT]
        lam = f[:, _N] @ np.asarray(self.sky.sun)
        tab[:, _TSHADE] = np.stack([_AMBIENT + (1 - _AMBIENT) * np.maximum(lam, 0),
                                    _AMBIENT + (1 - _AMBIENT) * np.maximum(-lam, 0)], 1)
        return tab.astype(np.float32)

    def _camera_rays(self, K: Intrinsics, width: int, height: int) -> tuple:
        """open3d's pinhole intrinsics (its pixel centres sit at +0.5) and 1 / |(x, y, 1)| per pixel."""
        key = (K.fx, K.fy, K.cx, K.cy, width, height)
        hit = self._ray_cache.get(key)
        if hit is None:
            K_o3d = np.array([[K.fx, 0.0, K.cx + 0.5], [0.0, K.fy, K.cy + 0.5], [0.0, 0.0, 1.0]])
            u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
            inv_len = 1.0 / np.sqrt(1.0 + ((u - K.cx) / K.fx) ** 2 + ((v - K.cy) / K.fy) ** 2)
            hit = (self._o3d.core.Tensor(K_o3d), inv_len.ravel().astype(np.float32))
            self._ray_cache = {key: hit}
        return hit

    def cast(self, T_wc: np.ndarray, K: Intrinsics, width: int, height: int) -> dict[str, np.ndarray]:
        """Per pixel (flattened): z-depth `t` (inf = no hit), triangle `prim`, barycentrics `uv`, world ray
        directions `dirs` (camera z = 1) and `inv_len` = 1 / |dirs|."""
        K_o3d, inv_len = self._camera_rays(K, width, height)
        T_cw = np.linalg.inv(np.asarray(T_wc, np.float64))
        rays = self._rc.create_rays_pinhole(K_o3d, self._o3d.core.Tensor(T_cw), width, height)
        ans = self._rc.cast_rays(rays)
        dirs = rays.numpy().reshape(-1, 6)[:, 3:6]  # R_wc (x, y, 1)
        return {"t": ans["t_hit"].numpy().reshape(-1),  # units of the direction length, camera z = 1: z-depth
                "prim": ans["primitive_ids"].numpy().reshape(-1), "uv": ans["primitive_uvs"].numpy().reshape(-1, 2),
                "dirs": dirs, "inv_len": inv_len}

    def render(self, T_wc: np.ndarray, K: Intrinsics, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 metres along the optical axis.

        Depth 0 marks sky and surfaces beyond MAX_DEPTH_M (which are still drawn).
        """
        return self.shade(self.cast(T_wc, K, width, height), K, width, height)

    def shade(self, r: dict[str, np.ndarray], K: Intrinsics, width: int, height: int,
              gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """`render` from the rays of `cast` (which a caller may have edited); `gain` scales the colour
        before it is quantised (an exposure change)."""
        t = r["t"]
        hit = np.isfinite(t)
        focal = np.float32(min(K.fx, K.fy))
        # shade every pixel as a surface (misses read triangle 0 at depth 1), then paint the sky over the
        # misses: cheaper than compacting the hits when nearly every pixel hits
        prim = np.where(hit, r["prim"], 0).astype(np.int64)
        tz = np.where(hit, t, np.float32(1.0))
        colour = self._shade_surface(tz, prim, r["uv"], r["dirs"], r["inv_len"], focal)  # (3, H*W)
        miss = np.flatnonzero(~hit)
        if miss.size:
            colour[:, miss] = self._shade_sky(r["dirs"][miss], focal)
        colour *= np.float32(255.0 * gain)
        colour += np.float32(0.5)
        np.clip(colour, 0.0, 255.0, out=colour)
        planes = colour.astype(np.uint8).reshape(3, height, width)
        rgb = cv2.merge([planes[0], planes[1], planes[2]])
        depth = np.where(hit & (t < MAX_DEPTH_M), t, np.float32(0.0)).astype(np.float32).reshape(height, width)
        return rgb, depth

    def _shade_surface(self, t, prim, bary, dirs, inv_len, focal) -> np.ndarray:
        f = self._table_t.take(prim, axis=1)  # (columns, M), each row contiguous
        bu, bv = bary[:, 0], bary[:, 1]
        um = f[0] + bu * f[1] + bv * f[2]
        vm = f[3] + bu * f[4] + bv * f[5]
        dn = dirs[:, 0] * f[6] + dirs[:, 1] * f[7] + dirs[:, 2] * f[8]
        cos = np.maximum(np.abs(dn) * inv_len, np.float32(0.02))
        # texel footprint: z / f metres a pixel across the ray, stretched by the slant (geometric mean)
        log_foot = np.log2(t / focal / np.sqrt(cos)) + np.float32(_LOD_BIAS)
        k0, k1 = f[_TK0], f[_TK1]
        main = self.bank.sample(f[_TT0].astype(np.int64), um * k0, vm * k0, log_foot + np.log2(k0))
        detail = self.bank.sample(f[_TT1].astype(np.int64), um * k1, vm * k1, log_foot + np.log2(k1), grey=True)
        # dn < 0: the camera is on the side the normal points to
        shade = np.where(dn < 0, f[_TSHADE.start], f[_TSHADE.start + 1])
        detail *= np.float32(2.0)
        detail -= np.float32(1.0)
        detail *= f[_TW]
        detail += np.float32(1.0)
        detail *= shade
        main *= f[_TTINT]
        main *= detail
        return main

    def _shade_sky(self, dirs, focal) -> np.ndarray:
        d = dirs / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
        up = np.asarray(self.sky.up, np.float32)
        north = np.asarray(self.sky.north, np.float32)
        east = np.cross(north, up)

        def dot(a: np.ndarray) -> np.ndarray:
            return d[:, 0] * a[0] + d[:, 1] * a[1] + d[:, 2] * a[2]

        elev = np.arcsin(np.clip(dot(up), -1.0, 1.0))
        az = np.arctan2(dot(east), dot(north))
        a = np.clip(elev / (np.pi / 2), 0.0, 1.0) ** 0.6
        hz, zn = np.asarray(self.sky.horizon, np.float32), np.asarray(self.sky.zenith, np.float32)
        base = hz + (zn - hz) * a[:, None]
        texels_per_rad = 4 * TILE / (2 * np.pi)
        u = az * texels_per_rad
        v = -elev * texels_per_rad * 2.0
        lod = np.full(u.shape, np.log2(max(texels_per_rad * 2.0 / focal, 1e-6)), np.float32)
        tex = np.full(u.shape, self._sky_tex, np.int64)
        cloud = self.bank.sample(tex, u, v, lod, grey=True)
        w = self.sky.cloud_weight * np.clip(elev / 0.05, 0.0, 1.0)  # clouds fade out at the horizon
        white = np.array([0.97, 0.97, 0.98], np.float32)
        return (base + (white - base) * (w * cloud)[:, None]).T
