"""Signed distance field of the airway lumen (mm, negative inside), its file, and a differentiable sampler."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from bronchopt import fileio
from bronchopt.errors import InputError


@dataclass
class SDFGrid:
    """A signed distance field on a voxel grid.

    Attributes:
        sdf: (I, J, K) float32 mm, negative inside the lumen, indexed [i, j, k].
        affine: (4, 4) float64, grid index -> world mm.
    """

    sdf: np.ndarray
    affine: np.ndarray

    def save(self, path: str | Path) -> None:
        spacing = np.linalg.norm(self.affine[:3, :3], axis=0)
        with fileio.atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, sdf=self.sdf.astype(np.float32), affine=self.affine,
                                    origin=self.affine[:3, 3], spacing=spacing)

    @classmethod
    def load(cls, path: str | Path) -> "SDFGrid":
        try:
            with np.load(path) as z:
                return cls(sdf=z["sdf"].astype(np.float32), affine=z["affine"].astype(np.float64))
        except (OSError, KeyError, ValueError) as e:
            raise InputError(f"{path}: not a bronchopt sdf.npz ({e}).") from None

    def sample(self, points_world: np.ndarray) -> np.ndarray:
        """Trilinear SDF (mm) at world points (..., 3); points outside the grid get the border value.

        NumPy twin of `sample_sdf` (same interpolation and border rule) for code that needs no gradient.
        """
        pts = np.asarray(points_world, dtype=np.float64)
        inv = np.linalg.inv(self.affine)
        ijk = pts.reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]
        ijk = np.clip(ijk, 0, np.array(self.sdf.shape) - 1)
        return ndimage.map_coordinates(self.sdf, ijk.T, order=1).reshape(pts.shape[:-1])

    def torch(self, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(sdf (I, J, K), world->index affine (4, 4)) as tensors, for `sample_sdf`."""
        return (torch.as_tensor(self.sdf, dtype=dtype, device=device),
                torch.as_tensor(np.linalg.inv(self.affine), dtype=dtype, device=device))


def compute_sdf(mask: np.ndarray, affine: np.ndarray, clip_mm: float | None = 10.0) -> SDFGrid:
    """SDF of a binary lumen mask (I, J, K) bool with axis spacing taken from `affine`.

    The zero level sits half a voxel outside the centres of boundary voxels, where marching cubes at
    0.5 puts the surface. Values are clipped at +`clip_mm` in tissue: far tissue only needs to read
    "outside", and the clipped field compresses ~4x better (ATM_001: 4.9 MB instead of 21 MB).
    """
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    half = 0.5 * float(spacing.min())
    d_out = ndimage.distance_transform_edt(~mask, sampling=spacing)
    d_in = ndimage.distance_transform_edt(mask, sampling=spacing)
    sdf = np.where(mask, half - d_in, d_out - half).astype(np.float32)
    if clip_mm is not None:
        np.minimum(sdf, clip_mm, out=sdf)
    return SDFGrid(sdf=sdf, affine=np.asarray(affine, dtype=np.float64))


def sample_sdf(points_world: torch.Tensor, sdf: torch.Tensor, world_to_index: torch.Tensor) -> torch.Tensor:
    """Differentiable trilinear sample of the SDF at world points.

    Args:
        points_world: (..., 3) mm.
        sdf: (I, J, K) mm, negative inside.
        world_to_index: (4, 4), the inverse of the grid's affine.

    Returns:
        (...) mm. Points beyond the grid take the value at its border (positive: tissue).
    """
    shape = points_world.shape[:-1]
    p = points_world.reshape(-1, 3).to(sdf.dtype)
    ijk = p @ world_to_index[:3, :3].T + world_to_index[:3, 3]
    size = torch.tensor(sdf.shape, dtype=sdf.dtype, device=sdf.device)
    # grid_sample wants (x, y, z) = (k, j, i) normalised to [-1, 1] with align_corners=True.
    g = (2.0 * ijk / (size - 1) - 1.0).flip(-1).view(1, 1, 1, -1, 3)
    out = torch.nn.functional.grid_sample(sdf[None, None], g, mode="bilinear", padding_mode="border",
                                          align_corners=True)
    return out.view(shape)
