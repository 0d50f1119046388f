"""Pictures of a mesh without a display: Open3D CPU ray casting, vertex colours, the camera path."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from ..geometry import invert


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0, 0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    P = np.eye(4)
    P[:3, :3] = np.stack([x, y, z], 1)
    P[:3, 3] = eye
    return P


def render_view(mesh: o3d.geometry.TriangleMesh, pose: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """[h x w x 3] uint8 RGB of ``mesh`` seen from camera-to-world ``pose``; background white."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(invert(pose)), w, h)
    hit = scene.cast_rays(rays)
    ok = np.isfinite(hit["t_hit"].numpy())
    img = np.full((h, w, 3), 255.0)
    pid = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    uv = hit["primitive_uvs"].numpy()[ok]
    tris = np.asarray(mesh.triangles)[pid]
    cols = np.asarray(mesh.vertex_colors)
    if len(cols) == 0:
        cols = np.full((len(mesh.vertices), 3), 0.7)
    c = (1 - uv[:, :1] - uv[:, 1:]) * cols[tris[:, 0]] + uv[:, :1] * cols[tris[:, 1]] + uv[:, 1:] * cols[tris[:, 2]]
    n = hit["primitive_normals"].numpy()[ok]
    d = rays.numpy()[..., 3:][ok]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shade = 0.45 + 0.55 * np.abs((n * d).sum(1))
    img[ok] = np.clip(c * shade[:, None], 0, 1) * 255
    return img.astype(np.uint8)


def _project(points: np.ndarray, pose: np.ndarray, K: np.ndarray) -> np.ndarray:
    q = points @ invert(pose)[:3, :3].T + invert(pose)[:3, 3]
    q = q[q[:, 2] > 0.05]
    return np.stack([K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2], K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]], 1)


def mesh_picture(mesh: o3d.geometry.TriangleMesh, camera_poses: np.ndarray, w: int = 480, h: int = 360) -> np.ndarray:
    """Top and oblique views side by side (BGR for cv2.imwrite), with the camera path in red."""
    verts = np.asarray(mesh.vertices)
    centre = np.median(verts, 0)
    extent = np.percentile(verts, 95, 0) - np.percentile(verts, 5, 0)
    radius = max(float(np.linalg.norm(extent)), 0.5)
    # Cameras are held upright: world up is the mean of the cameras' -y axes.
    up = -camera_poses[:, :3, 1].mean(0)
    up /= max(np.linalg.norm(up), 1e-9)
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    first_fwd = camera_poses[0, :3, 2]
    side = first_fwd - up * (first_fwd @ up)
    side = side / max(np.linalg.norm(side), 1e-9)
    views = [
        ("top", _look_at(centre + up * 1.3 * radius, centre, side)),
        ("oblique", _look_at(centre - side * 1.1 * radius + up * 0.8 * radius, centre, up)),
    ]
    tiles = []
    for name, pose in views:
        img = cv2.cvtColor(render_view(mesh, pose, K, w, h), cv2.COLOR_RGB2BGR)
        path = _project(camera_poses[:, :3, 3], pose, K)
        if len(path) > 1:
            cv2.polylines(img, [np.round(path).astype(np.int32).reshape(-1, 1, 2)], False, (0, 0, 220), 2, cv2.LINE_AA)
        cv2.putText(img, name, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 40), 1, cv2.LINE_AA)
        tiles.append(img)
    return np.hstack(tiles)
