"""Real video in (`bronchopt import-sequence`): frames + calibration + tracker file -> a sequence folder.

- **Frames**: a video file (mp4, avi, ... decoded by PyAV; frame times from the presentation
  timestamps) or a folder of images (png, jpg, bmp, tif; sorted by name; `k / fps` s).
- **Calibration**: JSON with `width, height, fx, fy, cx, cy` (px) of the video frames, optionally
  `fov_radius_px` (and `fov_cx`, `fov_cy`, default the principal point): the circular field of view,
  which is cropped to its bounding square (inside the image), masked (black outside the circle) and
  recorded in the sequence's calibration.json as `fov_radius_px` at the working size.
- **Working size**: `--size W H`, default the frame scaled to 200 px on its longer side (never
  enlarged); the intrinsics follow (`Camera.resized`: f -> s f, c -> s (c + 0.5) - 0.5).
- **Tracker**: TUM (`t tx ty tz qx qy qz qw`, t in s) or CSV with a header naming the columns: a time
  column `t` (or `time`, `timestamp`) in s, the position `tx,ty,tz` (or `x,y,z`) in mm, and either a
  quaternion `qx,qy,qz,qw` or Euler angles `rx_deg,ry_deg,rz_deg` (extrinsic x, then y, then z, degrees;
  scipy's `"xyz"`). Poses are camera-to-CT `T_world_cam`. They are synchronised to the frame times by
  linear interpolation of the position and SLERP of the rotation (`interpolate_poses`); frames before
  the first or after the last tracker sample are left out (counted in sequence.json).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation, Slerp

from bronchopt import fileio
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.images import read_rgb_array, write_rgb_png
from bronchopt.provenance import sha256_file
from bronchopt.sequence.io import (FORMAT, copy_case_files, frame_file, read_timed_tum, read_video, staged_folder,
                                   write_calibration, write_timed_tum)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_TIME = ("t", "time", "timestamp")
_POS = (("tx", "ty", "tz"), ("x", "y", "z"))
_QUAT = ("qx", "qy", "qz", "qw")
_EULER = ("rx_deg", "ry_deg", "rz_deg")


def interpolate_poses(t_src: np.ndarray, T_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses `(M, 4, 4)` at `t_query (M,)` s from samples `T_src (N, 4, 4)` at increasing `t_src (N,)`:
    linear in position, SLERP in rotation. Every query must lie within `[t_src[0], t_src[-1]]`."""
    t_src, t_query = np.asarray(t_src, np.float64), np.asarray(t_query, np.float64)
    if len(t_src) < 2:
        raise ValueError("interpolation needs at least two samples")
    if t_query.min() < t_src[0] - 1e-9 or t_query.max() > t_src[-1] + 1e-9:
        raise ValueError("a query time lies outside the samples' time range")
    q = np.clip(t_query, t_src[0], t_src[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))(q).as_matrix()
    for a in range(3):
        out[:, a, 3] = np.interp(q, t_src, T_src[:, a, 3])
    return out


def _column(header: list[str], names: tuple[str, ...]) -> list[int] | None:
    low = [h.strip().lower() for h in header]
    return [low.index(n) for n in names] if all(n in low for n in names) else None


def read_tracker_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,) s, poses (N, 4, 4)) from a CSV tracker file (module docstring)."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"Tracker file {path} cannot be read as text ({e}).") from None
    if len(rows) < 3:
        raise InputError(f"Tracker file {path} needs a header and at least two rows.")
    header = rows[0]
    t_col = next((c for n in _TIME if (c := _column(header, (n,)))), None)
    p_col = next((c for n in _POS if (c := _column(header, n))), None)
    q_col, e_col = _column(header, _QUAT), _column(header, _EULER)
    if t_col is None or p_col is None or (q_col is None and e_col is None):
        raise InputError(f"Tracker file {path} must have columns t, tx, ty, tz and qx, qy, qz, qw or "
                         f"rx_deg, ry_deg, rz_deg (got {', '.join(header)}).")
    cols = t_col + p_col + (q_col if q_col is not None else e_col)
    try:
        v = np.array([[float(r[c]) for c in cols] for r in rows[1:]], dtype=np.float64)
    except (ValueError, IndexError):
        raise InputError(f"Tracker file {path} has a row with a missing or non-numeric value.") from None
    if not np.isfinite(v).all():
        raise InputError(f"Tracker file {path} has a NaN or infinite value.")
    if q_col is not None:
        norm = np.linalg.norm(v[:, 4:8], axis=1)
        if norm.min() < 1e-12:
            raise InputError(f"Tracker file {path} has a zero quaternion, which is not a rotation.")
        R = Rotation.from_quat(v[:, 4:8] / norm[:, None]).as_matrix()
    else:
        R = Rotation.from_euler("xyz", v[:, 4:7], degrees=True).as_matrix()
    T = np.tile(np.eye(4), (len(v), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, v[:, 1:4]
    if not np.all(np.diff(v[:, 0]) > 0):
        raise InputError(f"Tracker file {path}: the timestamps are not strictly increasing.")
    return v[:, 0], T


def read_tracker(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A tracker file, TUM or CSV (by the `.csv` suffix): (times (N,) s, poses (N, 4, 4) mm)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"Tracker file {path} does not exist.")
    t, T = read_tracker_csv(path) if path.suffix.lower() == ".csv" else read_timed_tum(path)
    if len(t) < 2:
        raise InputError(f"Tracker file {path} holds fewer than two poses; it cannot be interpolated.")
    return t, T


def read_calibration(path: str | Path) -> tuple[Camera, tuple[float, float, float] | None]:
    """(camera of the source frames, (fov_cx, fov_cy, fov_radius_px) or None)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        camera = Camera.from_dict(d)
    except FileNotFoundError:
        raise InputError(f"Calibration file {path} does not exist.") from None
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise InputError(f"Calibration file {path} must be JSON with width, height, fx, fy, cx, cy ({e}).") from None
    if "fov_radius_px" not in d:
        return camera, None
    try:
        fov = (float(d.get("fov_cx", camera.cx)), float(d.get("fov_cy", camera.cy)), float(d["fov_radius_px"]))
    except (TypeError, ValueError):
        raise InputError(f"Calibration file {path}: fov_radius_px, fov_cx, fov_cy must be numbers.") from None
    if not fov[2] > 0:
        raise InputError(f"Calibration file {path}: fov_radius_px must be positive.")
    return camera, fov


def _read_frames(source: Path, fps: float | None) -> tuple[list[np.ndarray], np.ndarray]:
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"{source}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)}).")
        frames = [read_rgb_array(p) for p in files]
        rate = 30.0 if fps is None else float(fps)
        if not rate > 0:
            raise InputError(f"--fps must be positive, got {fps}.")
        return frames, np.arange(len(frames)) / rate
    if not source.is_file():
        raise InputError(f"{source}: no such video file or frame folder.")
    return read_video(source)


def _crop_box(camera: Camera, fov) -> tuple[int, int, int, int]:
    if fov is None:
        return 0, 0, camera.width, camera.height
    cx, cy, r = fov
    x0, y0 = max(0, int(np.floor(cx - r))), max(0, int(np.floor(cy - r)))
    x1, y1 = min(camera.width, int(np.ceil(cx + r)) + 1), min(camera.height, int(np.ceil(cy + r)) + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise InputError("The field-of-view circle of the calibration lies (almost) outside the image.")
    return x0, y0, x1, y1


def import_sequence(source: str | Path, calibration: str | Path, tracker: str | Path, out: str | Path,
                    case_dir: str | Path, size: tuple[int, int] | None = None, fps: float | None = None,
                    progress: bool = True) -> dict:
    """Import a real sequence (module docstring) into the new folder `out`; returns sequence.json's content."""
    from tqdm import tqdm

    from bronchopt.case import load_case

    source = Path(source)
    cam_src, fov = read_calibration(calibration)
    t_trk, T_trk = read_tracker(tracker)
    case = load_case(case_dir)
    frames, times = _read_frames(source, fps)
    h, w = frames[0].shape[:2]
    if (w, h) != (cam_src.width, cam_src.height):
        raise InputError(f"{source}: frames are {w}x{h} but the calibration is for {cam_src.width}x{cam_src.height}.")
    if any(f.shape != frames[0].shape for f in frames):
        raise InputError(f"{source}: the frames do not all have the same size.")
    x0, y0, x1, y1 = _crop_box(cam_src, fov)
    cropped = Camera(width=x1 - x0, height=y1 - y0, fx=cam_src.fx, fy=cam_src.fy, cx=cam_src.cx - x0,
                     cy=cam_src.cy - y0)
    if size is None:
        s = min(1.0, 200.0 / max(cropped.width, cropped.height))
        size = (max(8, int(round(cropped.width * s))), max(8, int(round(cropped.height * s))))
    if min(size) < 8:
        raise InputError(f"--size must be at least 8 8, got {size[0]} {size[1]}.")
    camera = cropped.resized(*size)
    keep = np.flatnonzero((times >= t_trk[0] - 1e-9) & (times <= t_trk[-1] + 1e-9))
    if len(keep) == 0:
        raise InputError(f"{tracker}: its time range {t_trk[0]:.3f}-{t_trk[-1]:.3f} s covers none of the frame "
                         f"times ({times[0]:.3f}-{times[-1]:.3f} s).")
    T = interpolate_poses(t_trk, T_trk, times[keep])
    mask, fov_out = None, None
    if fov is not None:
        sx = camera.width / cropped.width
        fcx, fcy = sx * (fov[0] - x0 + 0.5) - 0.5, camera.height / cropped.height * (fov[1] - y0 + 0.5) - 0.5
        fov_out = fov[2] * sx
        v, u = np.mgrid[0:camera.height, 0:camera.width]
        mask = (u - fcx) ** 2 + (v - fcy) ** 2 > fov_out ** 2
    meta = {"format": FORMAT, "source": "imported", "case": case.name, "case_source": str(Path(case_dir).resolve()),
            "fps": float((len(keep) - 1) / (times[keep[-1]] - times[keep[0]])) if len(keep) > 1 else 30.0,
            "frames": int(len(keep)), "frames_left_out": int(len(frames) - len(keep)), "target_mm": None,
            "camera": camera.to_dict(),
            "files": {name: {"path": str(Path(p).resolve()), "sha256": sha256_file(p) if Path(p).is_file() else None}
                      for name, p in (("video", source), ("calibration", calibration), ("tracker", tracker))},
            "crop_box_px": [x0, y0, x1, y1], "time_offset_s": float(times[keep[0]])}
    with staged_folder(out) as tmp:
        (tmp / "frames").mkdir()
        copy_case_files(Path(case_dir), tmp)
        write_calibration(tmp, camera, fov_out)
        for i, k in enumerate(tqdm(keep, disable=not progress, unit="frame", desc="import-sequence")):
            img = Image.fromarray(frames[k][y0:y1, x0:x1])
            if img.size != (camera.width, camera.height):
                img = img.resize((camera.width, camera.height), Image.BILINEAR)
            a = np.asarray(img, dtype=np.uint8).copy()
            if mask is not None:
                a[mask] = 0
            write_rgb_png(tmp / "frames" / frame_file(i), a)
        write_timed_tum(tmp / "tracker.txt", times[keep] - times[keep[0]], T,
                        f"imported tracker {Path(tracker).name}, interpolated to the frame times (t s, mm)")
        fileio.write_json(tmp / "sequence.json", meta)
    return meta
