"""Signed distance field of the airway lumen (mm, negative inside), its file, and a differentiable sampler."""

from __future__ import annotations

import zlib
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
        """Read an `sdf.npz`, checked: a zip holding `sdf` (3-D float, finite, at most
        `limits.MAX_GRID_VOXELS`, shape read from its header before it is decompressed) and `affine`
        (4 x 4, finite, invertible).

        Raises:
            InputError: one sentence naming the file and what is wrong with it.
        """
        import zipfile

        from bronchopt.anatomy.limits import MAX_GRID_VOXELS

        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such file.")
        try:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                if not {"sdf.npy", "affine.npy"} <= names:
                    raise InputError(f"{path}: not a bronchopt sdf.npz (it lacks 'sdf' or 'affine').")
                with zf.open("sdf.npy") as f:
                    version = np.lib.format.read_magic(f)
                    shape, _, dtype = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                                       else np.lib.format.read_array_header_2_0(f))
                if len(shape) != 3 or dtype.kind != "f" or int(np.prod(shape)) > MAX_GRID_VOXELS:
                    raise InputError(f"{path}: the SDF is {shape} {dtype}, not a 3-D float grid of at most "
                                     f"{MAX_GRID_VOXELS} voxels.")
            with np.load(path) as z:
                sdf = z["sdf"].astype(np.float32)
                affine = z["affine"].astype(np.float64)
        except InputError:
            raise
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error) as e:
            raise InputError(f"{path}: truncated or corrupt sdf.npz ({type(e).__name__}: {e}).") from None
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
            raise InputError(f"{path}: the SDF's affine is not a finite, invertible 4 x 4 matrix.")
        if not np.all(np.isfinite(sdf)):
            raise InputError(f"{path}: the SDF holds NaN or infinite values.")
        return cls(sdf=sdf, affine=affine)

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


SLAB_VOXELS = 16_000_000
"""Voxels per slab of the slab-wise distance transform (~25 bytes per voxel: scipy's feature
transform and a float32 distance; scipy's own distance output would need ~60)."""


def _edt(feature_free: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Euclidean distance (float32 mm) of each True voxel to the nearest False one: scipy's feature
    transform, turned into distances in float32 one axis at a time (no index grid, no float64)."""
    ft = ndimage.distance_transform_edt(feature_free, sampling=spacing, return_distances=False, return_indices=True)
    d2 = np.zeros(feature_free.shape, dtype=np.float32)
    for k in range(3):
        shape = [1, 1, 1]
        shape[k] = feature_free.shape[k]
        diff = (ft[k] - np.arange(feature_free.shape[k], dtype=ft.dtype).reshape(shape)).astype(np.float32)
        diff *= np.float32(spacing[k])
        diff *= diff
        d2 += diff
        del diff
    del ft
    return np.sqrt(d2, out=d2)


def _edt_slabs(feature_free: np.ndarray, spacing: np.ndarray, halo_mm: float) -> np.ndarray:
    """Euclidean distance (mm, float32) from each True voxel of `feature_free` to the nearest False
    one, computed slab by slab along the longest axis with `halo_mm` of overlap.

    Exact wherever the distance is <= `halo_mm` (the nearest False voxel then lies inside the slab and
    its halo); elsewhere it is larger than `halo_mm` (inf where a slab holds no False voxel). Memory
    is that of one slab, not of the whole grid.
    """
    axis = int(np.argmax(feature_free.shape))
    n = feature_free.shape[axis]
    per_slice = feature_free.size // n
    h = int(np.ceil(halo_mm / spacing[axis])) + 1
    core = max(SLAB_VOXELS // max(per_slice, 1) - 2 * h, 3 * h, 8)
    out = np.empty(feature_free.shape, dtype=np.float32)
    for k0 in range(0, n, core):
        k1 = min(k0 + core, n)
        a, b = max(k0 - h, 0), min(k1 + h, n)
        index = [slice(None)] * 3
        index[axis] = slice(a, b)
        piece = feature_free[tuple(index)]
        index[axis] = slice(k0, k1)
        inner = [slice(None)] * 3
        inner[axis] = slice(k0 - a, k1 - a)
        if piece.all():
            out[tuple(index)] = np.inf
            continue
        out[tuple(index)] = _edt(piece, spacing)[tuple(inner)]
    return out


def compute_sdf(mask: np.ndarray, affine: np.ndarray, clip_mm: float | None = 10.0) -> SDFGrid:
    """SDF of a binary lumen mask (I, J, K) bool with axis spacing taken from `affine`.

    The zero level sits half a voxel outside the centres of boundary voxels, where marching cubes at
    0.5 puts the surface. Values are clipped at +`clip_mm` in tissue: far tissue only needs to read
    "outside", and the clipped field compresses ~4x better (ATM_001: 4.9 MB instead of 21 MB).
    With a clip the distance transforms run slab-wise (`_edt_slabs`), so the memory is ~10 bytes per
    voxel plus one slab instead of ~130 bytes per voxel; the result is the same (inside: checked against the slab halo, redone
    with a wider halo if a lumen is wider than estimated).
    """
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    half = 0.5 * float(spacing.min())
    if clip_mm is None:
        d_out = ndimage.distance_transform_edt(~mask, sampling=spacing)
        d_in = ndimage.distance_transform_edt(mask, sampling=spacing)
        sdf = np.where(mask, half - d_in, d_out - half).astype(np.float32)
        return SDFGrid(sdf=sdf, affine=np.asarray(affine, dtype=np.float64))
    sdf = _edt_slabs(~mask, spacing, clip_mm + half)
    sdf -= half
    np.minimum(sdf, clip_mm, out=sdf)
    # The widest lumen, from every second voxel (8x cheaper), sets the halo of the inside transform.
    coarse = ndimage.distance_transform_edt(np.pad(mask[::2, ::2, ::2], 1), sampling=2 * spacing).max()
    halo = 1.25 * float(coarse) + 2.0 * float(spacing.max())
    while True:
        d_in = _edt_slabs(mask, spacing, halo)
        widest = float(d_in[mask].max()) if mask.any() else 0.0
        if widest <= halo:
            break
        halo *= 2.0
    np.subtract(half, d_in, out=d_in)
    sdf[mask] = d_in[mask]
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
