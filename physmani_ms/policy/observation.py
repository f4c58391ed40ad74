"""The policy's input, built from a ManiSkill point-cloud observation or from a demo keyframe.

``PolicyObservation`` (batched, leading dim B; C cameras of H x W pixels, in the order of
``sensor_param``, ``front, left, right, high`` for PhysMani tasks):
- ``rgb`` [B, C, H, W, 3] uint8; ``xyz`` [B, C, H, W, 3] float32 world points (m);
  ``valid`` [B, C, H, W] bool (a surface was hit); ``segmentation`` [B, C, H, W] int16;
- ``proprio`` [B, P, 8]: TCP pose (p xyz m, q wxyz) and finger opening (m) at the current
  keyframe and the P - 1 before it, oldest first;
- for the future-aware module (``dynamics`` other than ``none``): ``gaussians`` [B, M, 3] world
  centres and their ``components`` [B, M, 6] ([v_x, v_y, v_z, w_z, w_y, w_x]), else None.

ManiSkill's ``obs_mode="pointcloud"`` gives ``pointcloud.xyzw/rgb/segmentation`` as the C
cameras' H*W points, camera by camera, in pixel order, with ``w = 0`` where nothing was hit:
:func:`from_pointcloud_obs` only reshapes them. A demo keyframe (``DemoDataset``) has
depth in mm with OpenCV intrinsics/extrinsics: :func:`from_keyframe` unprojects each pixel's
centre (u + 0.5, v + 0.5) at its depth, which matches the point cloud to the depth's 1 mm
quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from physmani_ms.world_model.gaussians import pointcloud_images, unproject


@dataclass
class PolicyObservation:
    rgb: torch.Tensor
    xyz: torch.Tensor
    valid: torch.Tensor
    segmentation: torch.Tensor
    proprio: torch.Tensor
    gaussians: torch.Tensor | None = None
    components: torch.Tensor | None = None

    FIELDS = ("rgb", "xyz", "valid", "segmentation", "proprio", "gaussians", "components")

    def _map(self, fn) -> PolicyObservation:
        return PolicyObservation(*(None if getattr(self, f) is None else fn(getattr(self, f)) for f in self.FIELDS))

    def to(self, device) -> PolicyObservation:
        return self._map(lambda t: t.to(device))

    def select(self, rows: list[int]) -> PolicyObservation:
        """The batch rows ``rows``, in that order."""
        index = torch.as_tensor(rows, dtype=torch.long, device=self.xyz.device)
        return self._map(lambda t: t[index.to(t.device)])

    @staticmethod
    def stack(items: list[PolicyObservation]) -> PolicyObservation:
        fields = [[getattr(o, f) for o in items] for f in PolicyObservation.FIELDS]
        return PolicyObservation(*(None if any(t is None for t in ts) else torch.cat(ts) for ts in fields))


def from_pointcloud_obs(obs: dict, proprio_history: torch.Tensor | None = None) -> PolicyObservation:
    """From ``gym.make(id, obs_mode="pointcloud")``'s observation dict. ``proprio_history``
    [B, P, 8] (oldest first) defaults to the current TCP pose and finger opening alone."""
    rgb, xyzw, segmentation = pointcloud_images(obs)
    if proprio_history is None:
        qpos = obs["agent"]["qpos"]
        current = torch.cat([obs["extra"]["tcp_pose"], (qpos[:, 7] + qpos[:, 8])[:, None]], dim=1)
        proprio_history = current[:, None]
    return PolicyObservation(rgb=rgb, xyz=xyzw[..., :3].float(), valid=xyzw[..., 3] > 0, segmentation=segmentation,
                             proprio=proprio_history.float())


def from_keyframe(sample: dict) -> PolicyObservation:
    """From one ``DemoDataset`` sample (unbatched arrays; see ``data/dataset.py``), B = 1."""
    depth = torch.as_tensor(np.asarray(sample["depth"]), dtype=torch.float64) / 1000  # [C, H, W] m
    world = unproject(depth, torch.as_tensor(np.asarray(sample["intrinsic_cv"])),
                      torch.as_tensor(np.asarray(sample["extrinsic_cv"])))
    return PolicyObservation(
        rgb=torch.as_tensor(np.asarray(sample["rgb"]))[None], xyz=world.float()[None], valid=(depth > 0)[None],
        segmentation=torch.as_tensor(np.asarray(sample["segmentation"]))[None],
        proprio=torch.as_tensor(np.asarray(sample["proprio_history"]), dtype=torch.float32)[None])
