"""Load and validate an airway segmentation (NIfTI) into a binary mask with a world affine.

The mask is reduced to the selected label(s) and to its largest connected component, cropped to
its bounding box plus a margin of background (so the lumen surface is closed everywhere, even where
the trachea leaves the scan), and its affine is corrected when the user overrides the voxel spacing.
Every failure a user can cause is an `InputError` with one sentence: the file is read through its
header first, and its size, type, affine and values are checked against `limits` before the voxel
data is decompressed, so a truncated, corrupt or oversized file never reaches an allocation.

Mask semantics: without options every non-zero voxel is airway (integer or integral-valued data);
`labels` selects label values (each must occur); `threshold` takes the voxels >= T of a float map
(probabilities). A float map with fractional values and no threshold is refused.
"""

from __future__ import annotations

import io
import logging
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

from bronchopt.anatomy import limits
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


_CHUNK = 1 << 24  # bytes of compressed input read per step
_MAX_HEADER_OFFSET = 1 << 26  # a vox_offset beyond 64 MB is not a real NIfTI's extensions


class _Stream:
    """Sequential reader of a .nii or .nii.gz file (gzip detected by its magic bytes), bounded:
    `read_into` never produces more bytes than asked, so a gzip bomb costs no memory."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f = open(path, "rb")
        self.gz = self.f.read(2) == b"\x1f\x8b"
        self.f.seek(0)
        self.d = zlib.decompressobj(16 + zlib.MAX_WBITS) if self.gz else None

    def close(self) -> None:
        self.f.close()

    def read_into(self, buf: memoryview) -> int:
        """Fill `buf` from the stream; returns the bytes written (fewer only at the end of the file)."""
        if not self.gz:
            return self.f.readinto(buf) or 0
        n = 0
        while n < len(buf) and not self.d.eof:
            tail = self.d.unconsumed_tail
            if not tail:
                tail = self.f.read(_CHUNK)
                if not tail:
                    break
            try:
                out = self.d.decompress(tail, len(buf) - n)
            except zlib.error as e:
                raise InputError(f"{self.path}: the gzip data is corrupt ({e}).") from None
            buf[n:n + len(out)] = out
            n += len(out)
        return n

    def ends_cleanly(self, max_extra: int = 1 << 26) -> bool:
        """After the declared data: False when a gzip stream stops before its end (a cut file).
        More data than declared is read (up to `max_extra` bytes, then ignored) and accepted."""
        if not self.gz:
            return True
        scratch = memoryview(bytearray(1 << 20))
        extra = 0
        while not self.d.eof and extra <= max_extra:
            got = self.read_into(scratch)
            if got == 0:
                return self.d.eof
            extra += got
        return True

    def skip(self, count: int) -> int:
        scratch = memoryview(bytearray(min(count, _CHUNK) or 1))
        done = 0
        while done < count:
            got = self.read_into(scratch[: min(count - done, len(scratch))])
            if got == 0:
                break
            done += got
        return done


def _parse_header(path: Path, block: bytes):
    """The NIfTI-1 or NIfTI-2 header at the start of `block`, or an `InputError` saying why not."""
    if len(block) < 348:
        raise InputError(f"{path}: not a NIfTI file (only {len(block)} bytes; a header alone is 348).")
    size = {int.from_bytes(block[:4], "little"), int.from_bytes(block[:4], "big")}
    if 348 in size:
        cls, n = nib.Nifti1Header, 348
    elif 540 in size and len(block) >= 540:
        cls, n = nib.Nifti2Header, 540
    else:
        raise InputError(f"{path}: not a NIfTI file (its first bytes are not a NIfTI header).")
    nib_log = logging.getLogger("nibabel")
    level = nib_log.level
    nib_log.setLevel(logging.CRITICAL)  # nibabel logs header fixes to stderr; we report in one sentence
    try:
        header = cls.from_fileobj(io.BytesIO(block[:n] + b"\0" * 4))
    except Exception as e:  # nibabel raises HeaderDataError, ValueError, ... for a corrupt header
        raise InputError(f"{path}: the NIfTI header is corrupt ({e}).") from None
    finally:
        nib_log.setLevel(level)
    magic = bytes(header["magic"]).rstrip(b"\0")
    if magic not in (b"n+1", b"n+2"):
        raise InputError(f"{path}: not a single-file NIfTI (magic {magic!r}); convert it to .nii.gz first.")
    return header


def _read_nifti(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Read a NIfTI volume: (data (I, J, K), affine (4, 4) sform else qform, header zooms (3,),
    whether the header sets an sform or qform at all).

    The header is checked first (3-D, a plain numeric type, `limits.MAX_VOLUME_VOXELS` and
    `limits.MAX_VOLUME_BYTES`, a finite affine) and only then is the voxel data read, exactly as many
    bytes as the header declares; a shorter file is reported as truncated.
    """
    if not path.exists():
        raise InputError(f"{path}: no such file.")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; expected a NIfTI file (.nii or .nii.gz).")
    try:
        stream = _Stream(path)
    except OSError as e:
        raise InputError(f"{path}: cannot open it ({e.strerror or e}).") from None
    try:
        first = memoryview(bytearray(544))
        got = stream.read_into(first)
        if stream.gz and got < 348:
            raise InputError(f"{path}: the file is truncated (its gzip stream holds only {got} bytes, not even a "
                             f"NIfTI header).")
        header = _parse_header(path, bytes(first[:got]))
        shape = tuple(int(s) for s in header.get_data_shape())
        dtype = header.get_data_dtype()
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) != 3 or min(shape) < 1:
            raise InputError(f"{path}: expected a 3-D volume, got an array of shape {shape}.")
        if dtype.kind not in "biuf" or dtype.fields is not None:
            raise InputError(f"{path}: the voxel type {dtype} is not a mask type (integer, boolean or float).")
        n_vox = int(np.prod(shape, dtype=np.int64))
        n_bytes = n_vox * dtype.itemsize
        if n_vox > limits.MAX_VOLUME_VOXELS or n_bytes > limits.MAX_VOLUME_BYTES:
            raise InputError(
                f"{path}: the volume ({' x '.join(map(str, shape))} {dtype.name}, {n_bytes / 2**20:.0f} MiB) is above "
                f"the bound of {limits.MAX_VOLUME_VOXELS / 1e6:.0f} M voxels and "
                f"{limits.MAX_VOLUME_BYTES / 2**20:.0f} MiB of voxel data - crop it to the airway first."
            )
        # A single-file NIfTI's data starts at vox_offset, never inside the header (+4 extension bytes);
        # writers leaving vox_offset 0 mean "right after the header".
        offset = max(int(header.get_data_offset()), header.sizeof_hdr + 4)
        if offset > _MAX_HEADER_OFFSET:
            raise InputError(f"{path}: the NIfTI header's data offset ({offset} bytes) is implausible.")
        buf = bytearray(n_bytes)
        view = memoryview(buf)
        if offset < got:
            pre = bytes(first[offset:got])[:n_bytes]
            view[:len(pre)] = pre
            done = len(pre)
        else:
            if stream.skip(offset - got) < offset - got:
                raise InputError(f"{path}: the file is truncated (it ends inside the header extensions).")
            done = 0
        done += stream.read_into(view[done:])
        if done < n_bytes:
            raise InputError(f"{path}: the file is truncated ({done + offset} of the {n_bytes + offset} bytes "
                             f"its header declares).")
        if not stream.ends_cleanly():
            raise InputError(f"{path}: the file is truncated (the gzip stream ends before its trailer).")
    except OSError as e:
        raise InputError(f"{path}: cannot read it ({e.strerror or e}).") from None
    finally:
        stream.close()

    data = np.frombuffer(buf, dtype=dtype, count=n_vox).reshape(shape, order="F")
    slope, inter = header.get_slope_inter()
    if slope is not None and (slope != 1.0 or (inter or 0.0) != 0.0):
        data = data.astype(np.float32) * np.float32(slope) + np.float32(inter or 0.0)
    affine = np.asarray(header.get_best_affine(), dtype=np.float64)
    zooms = np.asarray(header.get_zooms()[:3], dtype=np.float64)
    oriented = bool(header["sform_code"] > 0 or header["qform_code"] > 0)
    return data, affine, zooms, oriented


def _check_affine(path: Path, affine: np.ndarray, what: str = "the header's affine") -> None:
    """A grid->world affine must be finite and span 3-D space (no zero-length or parallel axes)."""
    if not np.all(np.isfinite(affine)):
        raise InputError(f"{path}: {what} holds NaN or infinite values.")
    m = affine[:3, :3]
    norms = np.linalg.norm(m, axis=0)
    if np.any(norms == 0) or abs(np.linalg.det(m)) < 1e-6 * float(np.prod(norms)):
        raise InputError(f"{path}: {what} is singular (its voxel axes do not span 3-D space).")


def override_spacing(affine: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Return `affine` with each column's length set to `spacing` mm, keeping its axis directions and origin."""
    out = np.array(affine, dtype=np.float64)
    norms = np.linalg.norm(out[:3, :3], axis=0)
    if not np.all(np.isfinite(norms)) or np.any(norms <= 0):
        raise InputError("the header's affine is degenerate (an axis of zero length); cannot apply --spacing.")
    out[:3, :3] = out[:3, :3] / norms * np.asarray(spacing, dtype=np.float64)
    return out


def _slabs(n: int, step: int = 32):
    for k in range(0, n, step):
        yield slice(k, min(k + step, n))


def _select(path: Path, data: np.ndarray, labels: list[int] | None, threshold: float | None) -> np.ndarray:
    """The airway voxels of `data` per the mask semantics (module docstring), as a bool array."""
    if labels and threshold is not None:
        raise InputError("--label and --threshold exclude each other: labels select integer values, a "
                         "threshold cuts a float map.")
    is_float = data.dtype.kind == "f"
    if is_float:
        for s in _slabs(data.shape[2]):  # slab-wise: a whole-volume temporary would double the memory
            if not np.isfinite(data[:, :, s]).all():
                raise InputError(f"{path}: the volume holds NaN or infinite values; a mask needs finite numbers.")
    if threshold is not None:
        if not np.isfinite(threshold):
            raise InputError(f"--threshold must be a finite number, got {threshold}.")
        return data >= threshold
    sample = data[::4, ::4, ::4]
    if is_float and any(np.any(data[:, :, s] != np.round(data[:, :, s])) for s in _slabs(data.shape[2])):
        raise InputError(
            f"{path}: the mask is not binary (float values from {float(data.min()):g} to {float(data.max()):g}, e.g. "
            f"a probability map); pass --threshold T to take the voxels >= T as airway."
        )
    if labels:
        mask = np.zeros(data.shape, dtype=bool)
        missing = []
        for value in labels:
            hit = data == value
            if not hit.any():
                missing.append(value)
            mask |= hit
            del hit
        if missing:
            present = np.unique(sample)[:12]
            raise InputError(
                f"{path}: label(s) {', '.join(map(str, missing))} asked for with --label do not occur in the volume "
                f"(values present include {', '.join(f'{v:g}' for v in present)})."
            )
        return mask
    distinct = np.unique(sample)
    if len(distinct) > 64 or distinct[0] < 0:
        raise InputError(
            f"{path}: the volume holds {'over 64' if len(distinct) > 64 else len(distinct)} distinct values "
            f"from {distinct[0]:g} to {distinct[-1]:g}, not a segmentation's few labels - is it the CT image "
            f"rather than its airway mask? (Select labels with --label, or cut a map with --threshold T.)"
        )
    return data != 0


def load_airway(
    path: str | Path,
    labels: list[int] | None = None,
    spacing: tuple[float, float, float] | None = None,
    margin_vox: int = 3,
    threshold: float | None = None,
) -> AirwayMask:
    """Load a NIfTI airway segmentation.

    Args:
        path: .nii or .nii.gz file.
        labels: voxel values that count as airway (each must occur); None -> every non-zero value.
        spacing: voxel size (mm) per array axis, overriding the header's zooms (axis directions kept).
        margin_vox: background voxels kept around the airway's bounding box.
        threshold: voxels with a value >= `threshold` are airway (for float probability maps).

    Returns:
        An `AirwayMask` of the largest 6-connected component, cropped.

    Raises:
        InputError: missing/unreadable/truncated file, not 3-D, above the size bounds (`limits`), a
            non-finite or singular affine, a non-binary float map without `threshold`, absent labels,
            spacing outside `limits.SPACING_MM`, an empty or full mask, too small to contain a trachea,
            a working grid or lumen surface above the bounds.
    """
    path = Path(path)
    data, affine, header_spacing, oriented = _read_nifti(path)
    shape = data.shape
    _check_affine(path, affine)
    if spacing is not None:
        spacing_arr = limits.check_spacing(spacing, "--spacing")
        affine = override_spacing(affine, spacing_arr)
    else:
        spacing_arr = np.linalg.norm(affine[:3, :3], axis=0)
        lo_s, hi_s = limits.SPACING_MM
        if np.any(spacing_arr < lo_s) or np.any(spacing_arr > hi_s):
            raise InputError(
                f"{path}: the header's voxel spacing ({', '.join(f'{v:g}' for v in spacing_arr)} mm) is outside the "
                f"accepted {lo_s}-{hi_s} mm per axis; pass the true one with --spacing SX SY SZ."
            )
    _check_affine(path, affine, "the affine with --spacing")

    mask = _select(path, data, labels, threshold)
    del data
    n_in = int(mask.sum())
    if n_in == 0:
        raise InputError(f"{path}: the mask is empty (no airway voxels).")
    if n_in == mask.size:
        raise InputError(f"{path}: the mask fills the whole volume; expected an airway segmentation.")

    # Crop to the selection's bounding box first: labelling a full CT grid costs seconds.
    lo, hi = _bounding_box(mask)
    # NIfTI data is Fortran-ordered; scipy's labelling is several times faster on a C-ordered crop.
    mask = np.ascontiguousarray(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    labelled, n_comp = ndimage.label(mask)
    del mask
    sizes = np.zeros(n_comp + 1, dtype=np.int64)
    for sl in _slabs(labelled.shape[0]):  # np.bincount casts to int64: slab-wise, not an 8-byte copy of it all
        sizes += np.bincount(labelled[sl].ravel(), minlength=n_comp + 1)
    sizes = sizes[1:]
    keep = int(np.argmax(sizes)) + 1
    box = ndimage.find_objects(labelled, max_label=keep)[keep - 1]
    lo2 = np.array([b.start for b in box])
    hi2 = np.array([b.stop for b in box])
    limits.check_grid(hi2 - lo2 + 2 * margin_vox, spacing_arr, f"{path}: the airway")
    mask = labelled[box] == keep
    del labelled
    dropped = sorted((int(s) for i, s in enumerate(sizes) if i + 1 != keep), reverse=True)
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
    del mask
    surface = int(np.count_nonzero(cropped & ~ndimage.binary_erosion(cropped)))
    if surface > limits.MAX_SURFACE_VOXELS:
        raise InputError(
            f"{path}: the airway's surface has {surface / 1e6:.1f} M voxels, above the bound of "
            f"{limits.MAX_SURFACE_VOXELS / 1e6:.0f} M - a noisy or spongy mask; clean it or use --threshold."
        )
    offset = lo - margin_vox
    crop_affine = affine.copy()
    crop_affine[:3, 3] = affine[:3, :3] @ offset + affine[:3, 3]

    warnings = []
    if not oriented:
        warnings.append("the header sets neither an sform nor a qform, so the orientation (RAS) is nibabel's "
                        "guess (x flipped); the mesh may be mirrored against other viewers")
    if len(dropped) > 100:
        warnings.append(f"the mask has {len(dropped)} pieces besides the airway ({sum(dropped)} voxels, dropped): "
                        f"speckle - check the segmentation (or its --threshold)")
    report = {
        "shape": [int(s) for s in shape],
        "header_spacing_mm": header_spacing.round(6).tolist(),
        "spacing_mm": spacing_arr.round(6).tolist(),
        "spacing_overridden": spacing is not None,
        "labels": labels if labels else "non-zero",
        "threshold": threshold,
        "voxels_selected": n_in,
        "components": int(n_comp),
        "voxels_kept": int(sizes[keep - 1]),
        "dropped_components": len(dropped),
        "dropped_voxels": int(sum(dropped)),
        "dropped_component_sizes": dropped[:100],
        "surface_voxels": surface,
        "crop_offset_vox": [int(o) for o in offset],
        "crop_shape": [int(s) for s in cropped.shape],
    }
    return AirwayMask(mask=cropped, affine=crop_affine, spacing=spacing_arr, source=str(path), report=report,
                      warnings=warnings)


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


def cross_section(
    mask: np.ndarray, affine: np.ndarray, centre: np.ndarray, tangent: np.ndarray, radius_mm: float,
    step_mm: float = 0.25, max_samples: int = 201,
) -> tuple[float, float]:
    """The lumen's cross-section through `centre` (world mm) perpendicular to `tangent`:
    (aspect ratio major / minor axis >= 1 from the second moments, area mm^2).

    The plane is sampled on a square of half-width 2.5 `radius_mm` every `step_mm`, coarsened so that
    it never holds more than `max_samples`^2 points (the cost is bounded whatever the spacing); only
    the connected piece around the centre counts, so a neighbouring bronchus cannot widen it.
    NaN, NaN when the centre is not in the lumen.
    """
    tangent = np.asarray(tangent, dtype=np.float64)
    tangent = tangent / np.linalg.norm(tangent)
    a = np.cross(tangent, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.5:
        a = np.cross(tangent, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(tangent, a)
    half = 2.5 * float(radius_mm)
    n = int(min(max_samples, 2 * np.ceil(half / step_mm) + 1)) | 1  # odd: a sample sits on the centre
    s = np.linspace(-half, half, n)
    step = s[1] - s[0]
    u, v = np.meshgrid(s, s, indexing="ij")
    pts = centre + u[..., None] * a + v[..., None] * b
    grid = mask.view(np.uint8) if mask.dtype == bool else mask
    inside = ndimage.map_coordinates(grid, world_to_voxel(affine, pts).reshape(-1, 3).T, order=1,
                                     mode="constant", output=np.float32).reshape(u.shape) > 0.5
    lab, _ = ndimage.label(inside)
    c = lab[n // 2, n // 2]
    if c == 0:
        return float("nan"), float("nan")
    sel = lab == c
    uv = np.stack([u[sel], v[sel]], axis=1)
    if len(uv) < 3:
        return float("nan"), float(len(uv) * step * step)
    ev = np.linalg.eigvalsh(np.cov(uv.T))
    return float(np.sqrt(ev[1] / max(ev[0], 1e-12))), float(sel.sum() * step * step)




def save_mask_nifti(mask: np.ndarray, affine: np.ndarray, path: str | Path, description: str = "") -> Path:
    """Write a binary mask (I, J, K) as a uint8 NIfTI whose sform and qform are `affine` (world mm,
    RAS+), atomically; returns `path`."""
    from bronchopt.fileio import atomic_path

    path = Path(path)
    affine = np.asarray(affine, dtype=np.float64)
    image = nib.Nifti1Image(np.asarray(mask, dtype=np.uint8), affine)
    header = image.header
    header.set_data_dtype(np.uint8)
    header.set_xyzt_units(xyz="mm")
    header.set_zooms(tuple(float(v) for v in np.linalg.norm(affine[:3, :3], axis=0)))
    image.set_sform(affine, code="scanner")
    image.set_qform(affine, code="scanner")
    header["descrip"] = description.encode()[:79]
    with atomic_path(path) as tmp:
        nib.save(image, str(tmp))
    return path
