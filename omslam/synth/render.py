"""CPU ray casting with Open3D: depth, colour, instance id and NOC per pixel."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .scene import Room, room_meshes
from .texture import Texture, random_texture


@dataclass
class Rendered:
    """depth [H x W] metres (0 = no hit), color [H x W x 3] float in [0, 1], instance [H x W] uint16,
    noc [H x W x 3] in [-0.5, 0.5] (valid where instance > 0), normal_dot [H x W] |cos| view angle."""

    depth: np.ndarray
    color: np.ndarray
    instance: np.ndarray
    noc: np.ndarray
    normal_dot: np.ndarray


class Renderer:
    def __init__(self, room: Room, K: np.ndarray, width: int, height: int, seed: int):
        rng = np.random.default_rng(seed + 7919)
        self.room, self.K, self.w, self.h = room, K, width, height
        self.scene = o3d.t.geometry.RaycastingScene()
        self.geom: list[tuple[int, Texture, object]] = []  # (instance id or 0, texture, object or None)
        for name, mesh in room_meshes(room):
            self._add(mesh, 0, random_texture(rng, 0.1 if name in ("floor", "wall") else 0.3), None)
        for obj in room.objects:
            tex = random_texture(rng, 0.15)
            for part in obj.parts:
                m = part.mesh()
                m.rotate(obj.rotation, center=(0, 0, 0))
                m.translate(obj.translation)
                self._add(m, obj.id, tex, obj)
        self.light = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])

    def _add(self, mesh, instance, tex, obj) -> None:
        gid = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        assert gid == len(self.geom)
        self.geom.append((instance, tex, obj))

    def rays(self, pose: np.ndarray) -> np.ndarray:
        """[H x W x 6] rays (origin, direction) through integer pixel coordinates, the convention
        omslam back-projects with (Open3D's create_rays_pinhole uses pixel centres, u + 0.5)."""
        v, u = np.mgrid[0 : self.h, 0 : self.w].astype(np.float64)
        d_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], -1)
        d = d_cam @ pose[:3, :3].T
        o = np.broadcast_to(pose[:3, 3], d.shape)
        return np.concatenate([o, d], -1)

    def render(self, pose: np.ndarray) -> Rendered:
        """Render from camera-to-world ``pose``."""
        rays = self.rays(pose)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = hit["t_hit"].numpy()
        gids = hit["geometry_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy()
        r = rays
        ok = np.isfinite(t)
        pts = r[..., :3] + r[..., 3:] * np.where(ok, t, 0)[..., None]
        z_axis = pose[:3, 2]
        depth = np.where(ok, (pts - pose[:3, 3]) @ z_axis, 0.0).astype(np.float32)
        color = np.zeros((self.h, self.w, 3))
        instance = np.zeros((self.h, self.w), np.uint16)
        noc = np.zeros((self.h, self.w, 3))
        view = r[..., 3:] / np.linalg.norm(r[..., 3:], axis=-1, keepdims=True)
        ndot = np.abs((normals * view).sum(-1))
        for gid in np.unique(gids[ok]):
            m = ok & (gids == gid)
            inst, tex, obj = self.geom[gid]
            p = pts[m]
            local = obj.to_object(p) if obj is not None else p
            base = tex.colour(local)
            n = normals[m]
            lambert = 0.55 + 0.45 * np.abs(n @ self.light)
            # A little specular highlight so colour depends on the viewpoint, as in real rooms.
            half = self.light[None] - view[m]
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            spec = 0.12 * np.abs((n * half).sum(1)) ** 20
            color[m] = np.clip(base * lambert[:, None] + spec[:, None], 0, 1)
            if obj is not None:
                instance[m] = inst
                noc[m] = local / obj.extent
        return Rendered(depth, color, instance, noc, np.where(ok, ndot, 0.0))
