"""PNG files of the dataset format (DESIGN §3): 8-bit RGB images and 16-bit depth in 0.01 mm steps."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from bronchopt import fileio
from bronchopt.errors import InputError

DEPTH_SCALE = 100.0  # PNG value = round(depth_mm * DEPTH_SCALE); 0 = no surface
# zlib level 1: ~3x faster to write than the default at ~10 % larger files; lossless either way.
_PNG_COMPRESS = 1
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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


def read_rgb_png(path: str | Path) -> torch.Tensor:
    """(3, H, W) float32 in [0, 1]."""
    img = _open(Path(path)).convert("RGB")
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1).contiguous()


def read_depth_png(path: str | Path, scale: float = DEPTH_SCALE) -> torch.Tensor:
    """(H, W) float32 z-depth in mm (0 = no surface)."""
    return torch.from_numpy(read_depth_array(path, scale))
