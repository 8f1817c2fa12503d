"""Frames and depth maps as arrays: every resize, normalisation and dtype conversion of them, and the
PNG files of the dataset format (DESIGN §3: 8-bit RGB images and 16-bit depth in 0.01 mm steps).

Conventions: a frame is `(H, W, 3) uint8` on disk and in `Frame.rgb`, `(3, H, W)` / `(B, 3, H, W)` float
in [0, 1] in torch; a depth map is z-depth in mm (or any positive scale, for an estimate), 0 or
non-finite where there is no surface.

Resizes (the one place each kind lives):
- `resize_rgb`: frames, bilinear with antialiasing (what the networks see);
- `resize_frame`: the same on a uint8 frame, rounded back to uint8 (the training caches);
- `resize_depth`: a depth map to a training side, averaging log-depth over each output pixel's valid
  input pixels ("area");
- `sample_depth`: a depth map at a camera's coarser pixel centres, bilinear over valid pixels only
  (the refiner's levels: point samples, like a render at that size);
- `resize_map`: a smooth per-pixel map (log-depth, a relative depth estimate), bilinear.
Normalisations: `rgb_to_input`, `depth_to_input` (the encoder's input convention).
Field of view: `fov_disc` (a calibrated circular mask), `detect_fov_mask` (the black surround of a
scope's frame), `resize_mask` (a validity mask at another size).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError

from bronchopt import fileio
from bronchopt.errors import InputError

DEPTH_SCALE = 100.0  # PNG value = round(depth_mm * DEPTH_SCALE); 0 = no surface
# zlib level 1: ~3x faster to write than the default at ~10 % larger files; lossless either way.
_PNG_COMPRESS = 1
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def rgb_to_tensor(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1] (a new, contiguous tensor)."""
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(torch.float32).div_(255.0).contiguous()


def rgb_to_uint8(rgb: torch.Tensor | np.ndarray) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    a = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8).transpose(1, 2, 0)


def depth_to_uint16(depth_mm: torch.Tensor | np.ndarray, scale: float = DEPTH_SCALE) -> np.ndarray:
    """(H, W) mm -> (H, W) uint16 in 1/scale mm; depths beyond the 16-bit range are an error."""
    d = depth_mm.detach().cpu().numpy() if isinstance(depth_mm, torch.Tensor) else np.asarray(depth_mm)
    q = np.round(np.where(np.isfinite(d) & (d > 0), d, 0.0) * scale)
    if q.max(initial=0) > 65535:
        raise ValueError(f"depth {q.max() / scale:.1f} mm exceeds the 16-bit PNG range ({65535 / scale:.1f} mm)")
    return q.astype(np.uint16)


def uint8_to_float(x: torch.Tensor) -> torch.Tensor:
    """A uint8 image tensor (any shape) -> float32 in [0, 1]."""
    return x.float() / 255.0


# --- resizes ---------------------------------------------------------------------------------------

def _hw(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def resize_rgb(rgb: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """(B, 3, H, W) float -> (B, 3, h, w), `size` = side or (h, w); bilinear with antialiasing (the
    input itself when already that size)."""
    hw = _hw(size)
    if tuple(rgb.shape[-2:]) == hw:
        return rgb
    return F.interpolate(rgb, size=hw, mode="bilinear", align_corners=False, antialias=True)


def resize_frame(rgb: np.ndarray, size: int) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, size, size) uint8: `resize_rgb`, rounded back to 8 bits. The one
    resize of frames into the training caches (depth, encoder, pose, OffsetNet) and OffsetNet's inference."""
    return (resize_rgb(rgb_to_tensor(rgb)[None], size)[0] * 255.0).round().clamp(0, 255).to(torch.uint8)


def resize_depth(depth: torch.Tensor, size: int) -> torch.Tensor:
    """(H, W) depth mm, 0 = no surface -> (size, size): mean log-depth over each output pixel's valid
    input pixels ("area" footprints), 0 where fewer than half of them are valid."""
    if tuple(depth.shape) == (size, size):
        return depth.clone()
    valid = (depth > 0).float()[None, None]
    z = torch.log(torch.where(depth > 0, depth, 1.0))[None, None] * valid
    zs = F.interpolate(z, size=(size, size), mode="area")
    vs = F.interpolate(valid, size=(size, size), mode="area")
    return torch.where(vs > 0.5, torch.exp(zs / vs.clamp_min(1e-6)), 0.0)[0, 0]


def sample_depth(depth: torch.Tensor, valid: torch.Tensor, size: tuple[int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """A depth map `(H, W)` (0 where not `valid (H, W)`) at the pixel centres of a `size = (h, w)`
    image: `(depth (1, h, w), known (1, h, w) bool)`.

    Bilinear at the output pixels' centres (`Camera.resized`'s mapping, align_corners=False), i.e.
    point samples like a depth rendered at that size, so that the true depth matches the render at
    the true pose; an output pixel is known only where its four input neighbours are valid.
    """
    m = valid.to(torch.float32)[None, None]
    num = F.interpolate(depth[None, None], size=size, mode="bilinear", align_corners=False)
    den = F.interpolate(m, size=size, mode="bilinear", align_corners=False)
    known = den > 0.999
    out = torch.where(known, num / den.clamp_min(1e-6), torch.zeros_like(num))
    return out[:, 0], known[:, 0]


def resize_map(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A smooth per-pixel map `(B, H, W)` (log-depth, a relative depth estimate) -> `(B, h, w)`,
    bilinear at the output pixels' centres (the input itself when already that size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]


# --- the scope's field of view ---------------------------------------------------------------------

def fov_disc(height: int, width: int, cx: float, cy: float, radius_px: float) -> np.ndarray:
    """(H, W) bool, True inside the circular field of view of radius `radius_px` about `(cx, cy)` px
    (a calibrated scope: `calibration.json`'s `fov_radius_px` about the principal point)."""
    v, u = np.mgrid[0:height, 0:width]
    return (u - cx) ** 2 + (v - cy) ** 2 <= radius_px ** 2


def detect_fov_mask(rgb: np.ndarray, dark_level: float = 12.0, min_share: float = 0.01,
                    margin_px: int = 1) -> np.ndarray | None:
    """The field of view of a frame `(H, W, 3) uint8` whose scope shows black outside it: (H, W) bool,
    True inside; None when there is no such region (nothing to ignore).

    Outside = the near-black pixels (grey <= `dark_level`, 0-255) connected to the image border, when
    they cover at least `min_share` of the frame, grown by `margin_px` (the soft or compressed edge).
    A dark lumen inside the image is not connected to the border through black, so it stays inside.
    """
    from scipy import ndimage

    grey = np.asarray(rgb, dtype=np.float32).mean(-1)
    dark = grey <= dark_level
    if not dark.any():
        return None
    labels, n = ndimage.label(dark)
    border = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    outside = np.isin(labels, border[border > 0])
    if outside.mean() < min_share or outside.all():
        return None
    if margin_px > 0:
        outside = ndimage.binary_dilation(outside, iterations=margin_px)
    return ~outside


def fill_outside(rgb: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """A frame `(H, W, 3) uint8` whose pixels outside the field of view `inside (H, W) bool` take the
    colour of the nearest pixel inside it: (H, W, 3) uint8. A network trained on frames without a
    black surround then sees none. A mask with no pixel inside leaves the frame as it is."""
    from scipy import ndimage

    inside = np.asarray(inside, dtype=bool)
    if inside.shape != rgb.shape[:2]:
        raise ValueError(f"the mask {inside.shape} and the frame {rgb.shape[:2]} differ in size")
    if inside.all() or not inside.any():
        return np.array(rgb, copy=True)
    rows, cols = ndimage.distance_transform_edt(~inside, return_distances=False, return_indices=True)
    return np.ascontiguousarray(rgb[rows, cols])


def resize_mask(mask: np.ndarray | torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A validity mask `(H, W)` bool at `size = (h, w)`: (h, w) bool, True where at least half of the
    output pixel's area is True."""
    m = torch.as_tensor(np.asarray(mask, dtype=np.float32))[None, None]
    if tuple(m.shape[-2:]) == tuple(size):
        return m[0, 0] > 0.5
    return F.interpolate(m, size=size, mode="area")[0, 0] >= 0.5


# --- the encoder's input convention ----------------------------------------------------------------

def rgb_to_input(rgb: torch.Tensor) -> torch.Tensor:
    """rgb: (B, 3, H, W) float in [0, 1] -> (B, 3, H, W) normalised with the ImageNet mean and std
    (what DINOv3 was trained on)."""
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B, 3, H, W), got shape {tuple(rgb.shape)}")
    mean = torch.tensor(IMAGENET_MEAN, dtype=rgb.dtype, device=rgb.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=rgb.dtype, device=rgb.device)[:, None, None]
    return (rgb - mean) / std


def depth_to_input(depth: torch.Tensor, quantile: float = 0.99) -> torch.Tensor:
    """Depth map as encoder input: normalised inverse depth as a grey image, then `rgb_to_input`.

    `g = clamp((1/d) / Q, 0, 1)` with Q the `quantile` of 1/d over the image's valid pixels, and `g = 0`
    where there is no surface (d <= 0 or not finite, i.e. infinitely far). Dividing by a per-image
    statistic of 1/d makes the result invariant to scaling the depth (metric, rendered or up-to-scale
    estimates all look alike); a high quantile rather than the maximum keeps one near pixel from
    darkening the image. Near walls are bright and the distal lumen dark, as in a bronchoscope frame
    lit from the tip. The grey image goes to all three channels, which then get the ImageNet
    normalisation, so both modalities share one input convention.

    Args:
        depth: (B, H, W) or (B, 1, H, W) z-depth in mm (any positive scale); 0 means no surface.
        quantile: the inverse-depth quantile that maps to 1.
    Returns:
        (B, 3, H, W) float; an image without any valid pixel gives the normalised black image.
    """
    if depth.ndim == 4 and depth.shape[1] == 1:
        depth = depth[:, 0]
    if depth.ndim != 3:
        raise ValueError(f"depth must be (B, H, W) or (B, 1, H, W), got shape {tuple(depth.shape)}")
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    depth = depth.float()
    valid = torch.isfinite(depth) & (depth > 0)
    inv = torch.where(valid, 1.0 / torch.where(valid, depth, torch.ones_like(depth)), torch.zeros_like(depth))
    flat = torch.where(valid, inv, torch.full_like(inv, float("nan"))).flatten(1)
    q = torch.nanquantile(flat, quantile, dim=1)  # NaN for an image with no valid pixel
    q = torch.where(torch.isfinite(q) & (q > 0), q, torch.ones_like(q))
    grey = (inv / q[:, None, None]).clamp(0.0, 1.0)
    return rgb_to_input(grey[:, None].expand(-1, 3, -1, -1))


def encode_png(a: np.ndarray) -> bytes:
    """A PNG file's bytes for (H, W, 3) uint8 RGB or (H, W) uint16 grey.

    Every row uses the "Up" filter (the difference to the row above, vectorised in NumPy) and zlib level
    1: for bronchoscope frames that is as small as Pillow's adaptive filtering at the same level and
    about twice as fast to write (1.6 vs 3.9 ms per 200x200 RGB frame; 0.7 vs 1.2 ms per depth map).
    No timestamp or other metadata, so equal arrays give equal bytes.
    """
    a = np.ascontiguousarray(a)
    if a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        colour_type, bit_depth, rows = 2, 8, a.reshape(a.shape[0], -1)
    elif a.ndim == 2 and a.dtype == np.uint16:
        colour_type, bit_depth, rows = 0, 16, a.astype(">u2").view(np.uint8)
    else:
        raise ValueError(f"encode_png takes (H, W, 3) uint8 or (H, W) uint16, got {a.shape} {a.dtype}")
    height, width = a.shape[:2]
    filtered = np.empty((height, rows.shape[1] + 1), dtype=np.uint8)
    filtered[:, 0] = 2  # filter type Up
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])  # modulo 256, as PNG defines it
    header = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return b"".join([_PNG_SIGNATURE, _chunk(b"IHDR", header),
                     _chunk(b"IDAT", zlib.compress(filtered.tobytes(), _PNG_COMPRESS)), _chunk(b"IEND", b"")])


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_rgb_png(path: str | Path, rgb: torch.Tensor | np.ndarray) -> None:
    """Write (3, H, W) float [0, 1] (or (H, W, 3) uint8) as an 8-bit RGB PNG, atomically."""
    a = rgb if isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 else rgb_to_uint8(rgb)
    data = encode_png(a)
    with fileio.atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_depth_png(path: str | Path, depth_mm: torch.Tensor | np.ndarray, scale: float = DEPTH_SCALE) -> None:
    """Write (H, W) z-depth in mm as a 16-bit PNG holding round(depth * scale), atomically."""
    data = encode_png(depth_to_uint16(depth_mm, scale))
    with fileio.atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise InputError(f"{path}: image file is missing.")
    try:
        img = Image.open(path)
        img.load()
        return img
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputError(f"{path}: corrupt or unreadable PNG ({e}).") from None


def read_rgb_array(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8. A missing, corrupt or non-RGB file is an InputError naming it."""
    img = _open(Path(path))
    if img.mode != "RGB":
        raise InputError(f"{path}: expected an 8-bit RGB PNG, got mode {img.mode}.")
    return np.array(img, dtype=np.uint8)  # a writable copy


def read_depth_array(path: str | Path, scale: float = DEPTH_SCALE) -> np.ndarray:
    """(H, W) float32 z-depth in mm (0 = no surface) from a 16-bit depth PNG."""
    img = _open(Path(path))
    a = np.asarray(img)
    if a.ndim != 2 or img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise InputError(f"{path}: a depth PNG must be one 16-bit channel, got mode {img.mode}, shape {a.shape}.")
    return a.astype(np.float32) / np.float32(scale)


def dihedral(x: torch.Tensor, k: int) -> torch.Tensor:
    """Element `k` (0..7) of the square's symmetry group on the last two dims of x (..., H, W):
    a left-right flip when k >= 4, then `k % 4` counter-clockwise quarter turns."""
    if not 0 <= k < 8:
        raise ValueError(f"k must be in 0..7, got {k}")
    if k >= 4:
        x = x.flip(-1)
    return torch.rot90(x, k % 4, dims=(-2, -1))


def dihedral_inverse(x: torch.Tensor, k: int) -> torch.Tensor:
    """The inverse of `dihedral(., k)`: `dihedral_inverse(dihedral(x, k), k) == x`."""
    if not 0 <= k < 8:
        raise ValueError(f"k must be in 0..7, got {k}")
    x = torch.rot90(x, -(k % 4), dims=(-2, -1))
    return x.flip(-1) if k >= 4 else x
