"""Depth and normal maps as 8-bit RGB for viewing and overlays; misses (depth 0 / zero normal) are black."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch


def depth_to_rgb(depth: np.ndarray | torch.Tensor, max_depth: float | None = None) -> np.ndarray:
    """Colour a depth map `(H, W)` mm with the perceptually uniform viridis map: near yellow, far purple.

    Depths are scaled by `max_depth` (default: the largest valid depth) and clipped to it; pixels with
    depth <= 0 (no surface) are black. Returns `(H, W, 3)` uint8.
    """
    d = _numpy(depth).astype(np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    valid = d > 0
    if max_depth is None:
        max_depth = float(d[valid].max()) if valid.any() else 1.0
    if max_depth <= 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    x = np.clip(1.0 - d / max_depth, 0.0, 1.0)
    rgb = _viridis_lut()[np.round(x * 255).astype(np.int64)]
    rgb[~valid] = 0
    return rgb


def normals_to_rgb(normals: np.ndarray | torch.Tensor) -> np.ndarray:
    """Colour unit normals `(H, W, 3)` as `(n + 1) / 2`; zero vectors (misses) are black. `(H, W, 3)` uint8."""
    n = _numpy(normals).astype(np.float64)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"normals must be (H, W, 3), got {n.shape}")
    rgb = np.round(np.clip((n + 1.0) * 0.5, 0.0, 1.0) * 255).astype(np.uint8)
    rgb[~np.any(n != 0, axis=-1)] = 0
    return rgb


def _numpy(x: np.ndarray | torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@lru_cache(maxsize=1)
def _viridis_lut() -> np.ndarray:
    # matplotlib is imported on first use only: render workers that never colourise skip its import.
    from matplotlib import colormaps

    lut = np.round(colormaps["viridis"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    lut.setflags(write=False)
    return lut
