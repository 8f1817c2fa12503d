"""Load and validate an airway segmentation (NIfTI) into a binary mask with a world affine.

The mask is reduced to the selected label(s) and to its largest connected component, cropped to
its bounding box plus a margin of background (so the lumen surface is closed everywhere, even where
the trachea leaves the scan), and its affine is corrected when the user overrides the voxel spacing.
Every failure a user can cause is an `InputError` with one sentence.
"""

from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

from bronchopt.errors import InputError

# An adult trachea is 15-22 mm wide; a volume whose widest lumen is below this radius cannot hold one.
MIN_TRACHEA_RADIUS_MM = 2.5
# Shortest extent (mm) of the airway's bounding box along its longest axis.
MIN_AIRWAY_EXTENT_MM = 30.0
# Above this aspect ratio the trachea's cross-section is "far from round" (healthy: ~1.0-1.3).
ROUNDNESS_WARN_ASPECT = 1.35


@dataclass
class AirwayMask:
    """A binary airway mask in a cropped grid.

    Attributes:
        mask: (I, J, K) bool, True inside the airway lumen.
        affine: (4, 4) float64, grid index (i, j, k) -> world mm, for the cropped grid.
        spacing: (3,) mm per array axis, as used (the header's or the user's override).
        source: the file it came from.
        report: what loading found and did (components kept/dropped, labels, crop), for case.json.
        warnings: one-sentence warnings for the user.
    """

    mask: np.ndarray
    affine: np.ndarray
    spacing: np.ndarray
    source: str
    report: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _read_nifti(path: Path) -> nib.Nifti1Image:
    if not path.exists():
        raise InputError(f"{path}: no such file.")
    try:
        if path.name.endswith(".gz"):
            # zlib in one call is ~4x faster than nibabel's streaming gzip reader on large volumes.
            data = zlib.decompress(path.read_bytes(), 16 + zlib.MAX_WBITS)
            return nib.Nifti1Image.from_bytes(data)
        return nib.load(str(path))
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, nib.filebasedimages.ImageFileError, ValueError) as e:
        raise InputError(f"{path}: cannot read it as NIfTI ({type(e).__name__}: {e}).") from None


def override_spacing(affine: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Return `affine` with each column's length set to `spacing` mm, keeping its axis directions and origin."""
    out = np.array(affine, dtype=np.float64)
    norms = np.linalg.norm(out[:3, :3], axis=0)
    if np.any(norms <= 0):
        raise InputError("the header's affine is degenerate (an axis of zero length); cannot apply --spacing.")
    out[:3, :3] = out[:3, :3] / norms * np.asarray(spacing, dtype=np.float64)
    return out


def load_airway(
    path: str | Path,
    labels: list[int] | None = None,
    spacing: tuple[float, float, float] | None = None,
    margin_vox: int = 3,
) -> AirwayMask:
    """Load a NIfTI airway segmentation.

    Args:
        path: .nii or .nii.gz file.
        labels: voxel values that count as airway; None -> every non-zero value.
        spacing: voxel size (mm) per array axis, overriding the header's zooms (axis directions kept).
        margin_vox: background voxels kept around the airway's bounding box.

    Returns:
        An `AirwayMask` of the largest 6-connected component, cropped.

    Raises:
        InputError: missing/unreadable file, not 3-D, empty mask, mask filling the volume, too small
            to contain a trachea, bad spacing or labels.
    """
    path = Path(path)
    img = _read_nifti(path)
    shape = img.shape
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) != 3:
        raise InputError(f"{path}: expected a 3-D volume, got an array of shape {tuple(img.shape)}.")
    data = np.asanyarray(img.dataobj).reshape(shape)
    if labels:
        present = set(np.unique(data).tolist())
        missing = [l for l in labels if l not in present]
        if len(missing) == len(labels):
            raise InputError(f"{path}: none of the labels {labels} occurs in the volume (values present: "
                             f"{sorted(present)[:10]}).")
        mask = np.isin(data, labels)
    else:
        mask = data != 0
    n_in = int(mask.sum())
    if n_in == 0:
        raise InputError(f"{path}: the mask is empty (no airway voxels).")
    if n_in == mask.size:
        raise InputError(f"{path}: the mask fills the whole volume; expected an airway segmentation.")

    affine = np.asarray(img.affine, dtype=np.float64)
    header_spacing = np.asarray(img.header.get_zooms()[:3], dtype=np.float64)
    if spacing is not None:
        spacing_arr = np.asarray(spacing, dtype=np.float64)
        if spacing_arr.shape != (3,) or not np.all(np.isfinite(spacing_arr)) or np.any(spacing_arr <= 0):
            raise InputError(f"--spacing needs three positive numbers (mm), got {spacing}.")
        affine = override_spacing(affine, spacing_arr)
    else:
        spacing_arr = np.linalg.norm(affine[:3, :3], axis=0)

    # Crop to the selection's bounding box first: labelling a full CT grid costs seconds.
    lo, hi = _bounding_box(mask)
    mask = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    labelled, n_comp = ndimage.label(mask)
    sizes = np.bincount(labelled.ravel())[1:]
    keep = int(np.argmax(sizes)) + 1
    mask = labelled == keep
    dropped = sorted((int(s) for i, s in enumerate(sizes) if i + 1 != keep), reverse=True)
    lo2, hi2 = _bounding_box(mask)
    mask = mask[lo2[0]:hi2[0], lo2[1]:hi2[1], lo2[2]:hi2[2]]
    lo = lo + lo2

    extent_mm = np.array(mask.shape) * spacing_arr
    # A plausibility check only: the EDT on every second voxel is 8x cheaper and within a voxel.
    max_radius = float(ndimage.distance_transform_edt(np.pad(mask[::2, ::2, ::2], 1), sampling=2 * spacing_arr).max())
    if extent_mm.max() < MIN_AIRWAY_EXTENT_MM or max_radius < MIN_TRACHEA_RADIUS_MM:
        raise InputError(
            f"{path}: the airway is too small to contain a trachea (extent {extent_mm.max():.1f} mm, widest "
            f"lumen radius {max_radius:.1f} mm; need >= {MIN_AIRWAY_EXTENT_MM:.0f} mm and "
            f">= {MIN_TRACHEA_RADIUS_MM} mm) - check the labels and --spacing."
        )

    cropped = np.pad(mask, margin_vox)
    offset = lo - margin_vox
    crop_affine = affine.copy()
    crop_affine[:3, 3] = affine[:3, :3] @ offset + affine[:3, 3]

    report = {
        "shape": [int(s) for s in shape],
        "header_spacing_mm": header_spacing.round(6).tolist(),
        "spacing_mm": spacing_arr.round(6).tolist(),
        "spacing_overridden": spacing is not None,
        "labels": labels if labels else "non-zero",
        "voxels_selected": n_in,
        "components": int(n_comp),
        "voxels_kept": int(sizes[keep - 1]),
        "dropped_component_sizes": dropped,
        "crop_offset_vox": [int(o) for o in offset],
        "crop_shape": [int(s) for s in cropped.shape],
    }
    return AirwayMask(mask=cropped, affine=crop_affine, spacing=spacing_arr, source=str(path), report=report)


def _bounding_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive-exclusive index bounds (lo, hi) of the True voxels of a non-empty mask."""
    lo, hi = [], []
    for axis in range(3):
        any_ = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        lo.append(any_[0])
        hi.append(any_[-1] + 1)
    return np.array(lo), np.array(hi)


def voxel_to_world(affine: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """Map grid indices (..., 3) to world mm (..., 3)."""
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def world_to_voxel(affine: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Map world mm (..., 3) to (fractional) grid indices (..., 3)."""
    inv = np.linalg.inv(affine)
    return xyz @ inv[:3, :3].T + inv[:3, 3]


def cross_section_aspect(
    mask: np.ndarray, affine: np.ndarray, centre: np.ndarray, tangent: np.ndarray, radius_mm: float,
    step_mm: float = 0.25,
) -> float:
    """Aspect ratio (major / minor axis, >= 1) of the lumen's cross-section through `centre` (world mm)
    perpendicular to `tangent`, from the second moments of the in-plane lumen samples."""
    tangent = tangent / np.linalg.norm(tangent)
    a = np.cross(tangent, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.5:
        a = np.cross(tangent, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(tangent, a)
    half = 2.5 * radius_mm
    s = np.arange(-half, half + step_mm, step_mm)
    u, v = np.meshgrid(s, s, indexing="ij")
    pts = centre + u[..., None] * a + v[..., None] * b
    inside = ndimage.map_coordinates(mask.astype(np.float32), world_to_voxel(affine, pts).reshape(-1, 3).T,
                                     order=1, mode="constant").reshape(u.shape) > 0.5
    # Only the connected piece around the centre: a neighbouring bronchus must not widen the section.
    lab, _ = ndimage.label(inside)
    c = lab[len(s) // 2, len(s) // 2]
    if c == 0:
        return float("nan")
    sel = lab == c
    uv = np.stack([u[sel], v[sel]], axis=1)
    ev = np.linalg.eigvalsh(np.cov(uv.T))
    return float(np.sqrt(ev[1] / max(ev[0], 1e-12)))
