"""Rendering core: meshes in the NOCS frame, poses (s, R, t) and K -> depth, instance ids, lit RGB, exact
float object coordinates.

One :class:`Renderer` per process holds one GL context and one pyrender scene; meshes are added once
(cached by key) and posed per call with ``set_pose``/``is_visible``, never rebuilt. Float coordinates come
from single-sampled depth back-projected through the inverse pose, p = R^T (X - t) / s, so they are exact up
to depth-buffer precision (~1e-6 m).

Frames: object poses map NOCS points to the OpenCV camera (X = s R p + t, metres); K is a (3, 3) pinhole with
pixel centres at +0.5 (conventions.pixel_rays).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .. import conventions as cv
from .context import pyrender_module, set_msaa

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes


@dataclass
class Posed:
    """A cached mesh (by key) at a pose: X = s R p + t."""

    key: str
    s: float
    R: np.ndarray
    t: np.ndarray

    def matrix(self) -> np.ndarray:
        return cv.sRT_matrix(self.s, self.R, self.t)


@dataclass
class SceneRender:
    """Result of :meth:`Renderer.render_scene` for n posed objects, image (h, w).

    depth  (h, w) float32 metres, 0 = background (nearest surface of all objects)
    ids    (h, w) int16, index of the visible object, -1 = background
    coords (h, w, 3) float32 NOCS coordinates of the visible object's surface, 0 on background
    amodal (n, h, w) float32 per-object depth as if alone (only with ``amodal=True``)
    """

    depth: np.ndarray
    ids: np.ndarray
    coords: np.ndarray
    amodal: np.ndarray | None = None


class Renderer:
    """Offscreen renderer with a mesh cache. ``platform``: 'egl', 'osmesa' or None (auto, see gl.py)."""

    def __init__(self, width: int, height: int, platform: str | None = None):
        self.pr = pyrender_module(platform)
        self.width, self.height = int(width), int(height)
        # One GL context per process: pyrender binds mesh buffers to the context that first draws them.
        self._r = self.pr.OffscreenRenderer(self.width, self.height)
        set_msaa(self._r, 0)
        self.scene = self.pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0.0, 0.0, 0.0])
        self._cam = self.pr.IntrinsicsCamera(1, 1, 0, 0, znear=0.01, zfar=10.0)
        self._cam_node = self.scene.add(self._cam, pose=_CV_TO_GL)
        self._nodes: dict[str, object] = {}
        self._lights: list = []

    # ------------------------------------------------------------------ cache
    def add_mesh(self, key: str, mesh: trimesh.Trimesh | object, smooth: bool = False) -> None:
        """Cache a mesh under ``key`` (a trimesh in the NOCS frame, or a ready pyrender.Mesh)."""
        if key in self._nodes:
            return
        if not isinstance(mesh, self.pr.Mesh):
            mesh = self.pr.Mesh.from_trimesh(mesh, smooth=smooth)
        node = self.scene.add(mesh, pose=np.eye(4))
        node.mesh.is_visible = False
        self._nodes[key] = node

    def has(self, key: str) -> bool:
        return key in self._nodes

    def resize(self, width: int, height: int) -> None:
        if (int(width), int(height)) == (self.width, self.height):
            return
        self.width, self.height = int(width), int(height)
        self._r.viewport_width, self._r.viewport_height = self.width, self.height

    # ------------------------------------------------------------------ rendering
    def _setup(self, objects: list[Posed], K: np.ndarray, znear: float, zfar: float) -> None:
        for node in self._nodes.values():
            node.mesh.is_visible = False
        for o in objects:
            node = self._nodes[o.key]
            node.mesh.is_visible = True
            self.scene.set_pose(node, o.matrix())
        K = np.asarray(K, dtype=np.float64)
        self._cam.fx, self._cam.fy, self._cam.cx, self._cam.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self._cam.znear, self._cam.zfar = znear, zfar

    def depth(self, objects: list[Posed], K: np.ndarray, znear: float = 0.01, zfar: float = 10.0) -> np.ndarray:
        """Depth (h, w) float32 in metres of the given objects together, 0 = background (single-sampled)."""
        self._setup(objects, K, znear, zfar)
        set_msaa(self._r, 0)
        d = self._r.render(self.scene, flags=self.pr.RenderFlags.DEPTH_ONLY)
        return np.ascontiguousarray(d, dtype=np.float32)

    def ids_depth(self, objects: list[Posed], K: np.ndarray, znear: float = 0.01, zfar: float = 10.0):
        """One single-sampled segmentation pass over all objects together.

        Returns depth (h, w) float32 m of the nearest surface (0 = none) and ids (h, w) int32: index into
        ``objects`` of the visible one, -1 = nothing. Faster than :meth:`render_scene` (one pass, no amodal
        depth, no coordinates); up to 254 objects.
        """
        if len(objects) > 254:
            raise ValueError(f"ids_depth takes at most 254 objects, got {len(objects)}")
        self._setup(objects, K, znear, zfar)
        set_msaa(self._r, 0)
        seg = {self._nodes[o.key]: (i + 1, 0, 0) for i, o in enumerate(objects)}
        col, depth = self._r.render(self.scene, flags=self.pr.RenderFlags.SEG, seg_node_map=seg)
        ids = col[..., 0].astype(np.int32) - 1
        ids[depth <= 0] = -1
        return np.ascontiguousarray(depth, dtype=np.float32), ids

    def render_scene(self, objects: list[Posed], K: np.ndarray, amodal: bool = False,
                     znear: float = 0.01, zfar: float = 10.0) -> SceneRender:
        """Depth, visible-object ids and exact NOCS coordinates of a scene of posed objects.

        Each object is rendered alone (its amodal depth); the visible one per pixel is the nearest.
        """
        n = len(objects)
        per = np.zeros((n, self.height, self.width), dtype=np.float32)
        for i, o in enumerate(objects):
            per[i] = self.depth([o], K, znear, zfar)
        far = np.where(per > 0, per, np.inf)
        ids = np.argmin(far, axis=0).astype(np.int16) if n else np.zeros((self.height, self.width), np.int16)
        depth = np.take_along_axis(far, ids[None].astype(np.intp), 0)[0] if n else np.full(ids.shape, np.inf)
        bg = ~np.isfinite(depth)
        ids[bg] = -1
        depth = np.where(bg, 0.0, depth).astype(np.float32)
        coords = np.zeros((self.height, self.width, 3), dtype=np.float32)
        X = cv.backproject(depth, K)
        for i, o in enumerate(objects):
            sel = ids == i
            if sel.any():
                coords[sel] = cv.to_nocs(X[sel], o.s, o.R, o.t)
        return SceneRender(depth=depth, ids=ids, coords=coords, amodal=per if amodal else None)

    def object_coords(self, obj: Posed, K: np.ndarray, znear: float | None = None, zfar: float | None = None):
        """Amodal (depth (h, w) float32 m, coords (h, w, 3) float32 NOCS, mask (h, w) bool) of one object.

        By default the clip planes hug the object (a NOCS model lies within 0.5 of its origin, so within
        0.5 s of t), which keeps the 24-bit depth buffer's error far below 1e-5 m.
        """
        tz = float(np.asarray(obj.t).reshape(3)[2])
        if znear is None:
            znear = max(1e-3, tz - 0.6 * obj.s)
        if zfar is None:
            zfar = tz + 0.6 * obj.s
        d = self.depth([obj], K, znear, zfar)
        mask = d > 0
        coords = np.zeros((self.height, self.width, 3), dtype=np.float32)
        X = cv.backproject(d, K)
        coords[mask] = cv.to_nocs(X[mask], obj.s, obj.R, obj.t)
        return d, coords, mask

    def rgb(self, objects: list[Posed], K: np.ndarray, lights: list[tuple[str, np.ndarray, np.ndarray, float]],
            ambient: float = 0.25, bg_color=(0, 0, 0), znear: float = 0.01, zfar: float = 10.0) -> np.ndarray:
        """Lit, anti-aliased (4x MSAA) RGB (h, w, 3) uint8 of the given objects.

        lights: (kind 'point'|'directional'|'spot', colour (3,) in [0, 1], position or direction (3,) in the
        OpenCV camera frame, intensity). Directional lights shine along the given direction.
        """
        self._setup(objects, K, znear, zfar)
        for ln in self._lights:
            self.scene.remove_node(ln)
        self._lights = []
        for kind, color, vec, intensity in lights:
            vec = np.asarray(vec, dtype=np.float64)
            pose = np.eye(4)
            if kind == "directional":
                z = -vec / np.linalg.norm(vec)  # a pyrender light points along its -z axis
                x = np.cross([0.0, 1.0, 0.0], z)
                if np.linalg.norm(x) < 1e-6:
                    x = np.array([1.0, 0.0, 0.0])
                x /= np.linalg.norm(x)
                pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
                light = self.pr.DirectionalLight(color=color, intensity=intensity)
            else:
                pose[:3, 3] = vec
                light = self.pr.PointLight(color=color, intensity=intensity)
            self._lights.append(self.scene.add(light, pose=pose))
        self.scene.ambient_light = np.full(3, ambient)
        self.scene.bg_color = np.array([*bg_color, 255]) / 255.0
        set_msaa(self._r, 4)  # anti-aliased colour; the next depth render switches back to 0 samples
        color, _ = self._r.render(self.scene)
        return np.ascontiguousarray(color[..., :3])

    def close(self) -> None:
        if self._r is not None:
            self._r.delete()
            self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
