"""The stated bounds on what `bronchopt phantom` and `bronchopt prepare` accept and produce.

Every size that user input can blow up is checked against one of these before the memory is
allocated, so that `prepare` stays below 4 GB peak on any input (BENCHMARKS.md, "Hostile input:
prepare"); every anatomy that comes out outside the human ranges below is refused. The README
("Your own data") states the same numbers.
"""

from __future__ import annotations

import numpy as np

from bronchopt.errors import InputError

SPACING_MM = (0.05, 5.0)
"""Accepted voxel size per axis (mm), from the header or from --spacing / --voxel-size."""
MAX_VOLUME_VOXELS = 2**28
"""Voxels in the input volume (268 M: e.g. 512 x 512 x 1024)."""
MAX_VOLUME_BYTES = 1536 * 2**20
"""Decompressed voxel data of the input volume (1.5 GiB: a 512 x 512 x 700 float64 map)."""
MAX_GRID_VOXELS = 2**26
"""Voxels of the working grid: the airway's bounding box plus margin, on which the SDF, skeleton and
mesh are computed (67 M: e.g. 400 x 400 x 420; the default phantom needs 50 M, ATM_001 21 M)."""
MAX_SURFACE_VOXELS = 6_000_000
"""Lumen voxels that touch the background; marching cubes makes about two triangles per such voxel."""
MAX_BRANCHES = 2000
"""Centerline branches (an adult tree to generation 10 has ~2000; segmentations ~100-400)."""
TRACHEA_WIDTH_MM = (8.0, 35.0)
"""Accepted trachea width (cross-section equivalent diameter); adults are 15-25 mm."""


def check_spacing(spacing, what: str) -> np.ndarray:
    """`spacing` (3,) mm as float64, or an `InputError` naming `what` when an axis is outside `SPACING_MM`."""
    s = np.asarray(spacing, dtype=np.float64).reshape(-1)
    lo, hi = SPACING_MM
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < lo) or np.any(s > hi):
        shown = ", ".join(f"{v:g}" for v in s)
        raise InputError(f"{what} ({shown} mm) is outside the accepted {lo}-{hi} mm per axis.")
    return s


def check_grid(shape, spacing, what: str, hint: str = "use coarser voxels or crop the volume") -> None:
    """Refuse a working grid of more than `MAX_GRID_VOXELS` voxels before it is allocated."""
    n = int(np.prod([int(v) for v in shape], dtype=np.float64))
    if n > MAX_GRID_VOXELS:
        dims = " x ".join(str(int(v)) for v in shape)
        raise InputError(
            f"{what} needs a {dims} grid ({n / 1e6:.0f} M voxels at {', '.join(f'{v:g}' for v in spacing)} mm), "
            f"above the {MAX_GRID_VOXELS / 1e6:.0f} M-voxel bound - {hint}."
        )
