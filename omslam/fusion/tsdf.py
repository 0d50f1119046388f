"""TSDF integration with Open3D.

``scalable``: the legacy ScalableTSDFVolume (memory grows with the observed surface). Verified on
open3d 0.19.0, which omslam pins: 0.20.0's ScalableTSDFVolume extracts empty meshes (seen on
the same frames and settings; pyproject.toml says so next to the pin).
``vbg``: the tensor VoxelBlockGrid (CPU here, CUDA where available), whose hash map is allocated
up front for ``block_count`` blocks of 16^3 voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..errors import ConfigError

INTEGRATORS = ("scalable", "vbg")


@dataclass
class FuseConfig:
    voxel: float = 0.01  # m
    trunc: float = 0.04  # m
    depth_max: float = 3.0  # m
    integrator: str = "scalable"
    block_count: int = 20000  # vbg only
    max_gap: float = 1.5  # s: frames between keyframes further apart than this are skipped
    every: int = 1  # fuse every n-th frame of the sequence

    def check(self) -> None:
        for name in ("voxel", "trunc", "depth_max"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be a positive number of metres, got {value}")
        if self.integrator not in INTEGRATORS:
            raise ConfigError("integrator", f"unknown integrator {self.integrator!r}; choose scalable or vbg")
        # Both were taken silently: every 0 or -2 fused every frame, max_gap nan every frame too.
        if not (np.isfinite(self.max_gap) and self.max_gap >= 0):
            raise ConfigError("max_gap", f"must be a number of seconds >= 0, got {self.max_gap}")
        if self.every < 1:
            raise ConfigError("every", f"must be at least 1, got {self.every}")


class Integrator:
    def __init__(self, conf: FuseConfig, K: np.ndarray, width: int, height: int):
        conf.check()
        self.conf, self.K = conf, K
        if conf.integrator == "scalable":
            self.vol = o3d.pipelines.integration.ScalableTSDFVolume(
                voxel_length=conf.voxel,
                sdf_trunc=conf.trunc,
                color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
            )
            self.intr = o3d.camera.PinholeCameraIntrinsic(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        else:
            dev = o3d.core.Device("CUDA:0" if o3d.core.cuda.is_available() else "CPU:0")
            self.dev = dev
            self.vbg = o3d.t.geometry.VoxelBlockGrid(
                attr_names=("tsdf", "weight", "color"),
                attr_dtypes=(o3d.core.float32,) * 3,
                attr_channels=((1), (1), (3)),
                voxel_size=conf.voxel,
                block_resolution=16,
                block_count=conf.block_count,
                device=dev,
            )
            self.Kt = o3d.core.Tensor(K, o3d.core.float64)

    def integrate(self, color: np.ndarray, depth: np.ndarray, pose: np.ndarray) -> None:
        """color [H x W x 3] uint8, depth [H x W] metres, pose camera-to-world."""
        extrinsic = np.linalg.inv(pose)
        if self.conf.integrator == "scalable":
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(color)),
                o3d.geometry.Image(np.ascontiguousarray(depth)),
                depth_scale=1.0,
                depth_trunc=self.conf.depth_max,
                convert_rgb_to_intensity=False,
            )
            self.vol.integrate(rgbd, self.intr, extrinsic)
        else:
            d = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))).to(self.dev)
            c = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(color, np.float32) / 255.0)).to(self.dev)
            ext = o3d.core.Tensor(extrinsic, o3d.core.float64)
            coords = self.vbg.compute_unique_block_coordinates(
                d, self.Kt, ext, 1.0, self.conf.depth_max, self.conf.trunc / self.conf.voxel
            )
            self.vbg.integrate(
                coords, d, c, self.Kt, self.Kt, ext, 1.0, self.conf.depth_max, self.conf.trunc / self.conf.voxel
            )

    def mesh(self) -> o3d.geometry.TriangleMesh:
        if self.conf.integrator == "scalable":
            m = self.vol.extract_triangle_mesh()
        else:
            m = self.vbg.extract_triangle_mesh().to_legacy()
        m.compute_vertex_normals()
        return m
