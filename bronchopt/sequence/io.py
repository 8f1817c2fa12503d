"""The sequence folder (DESIGN §4): writing its parts, reading it back, and staging it atomically.

    <seq>/sequence.json      format "bronchopt-sequence/1", source (simulated | imported), fps, frames,
                             generator settings and seed (or the imported files), target (mm) or null
    <seq>/calibration.json   width, height, fx, fy, cx, cy, depth_scale [, fov_radius_px]
    <seq>/mesh.ply, centerline.json, sdf.npz, case.json   copies of the case it belongs to
    <seq>/frames/000000.png  RGB, one per frame, in time order
    <seq>/depths/000000.png  true depth (simulated only)
    <seq>/gt.txt             TUM `t tx ty tz qx qy qz qw`, t in seconds (simulated only)
    <seq>/tracker.txt        TUM, the tracked pose at each frame's timestamp

A sequence is written into a hidden temporary folder beside its destination and renamed into place
when complete (`staged_folder`), so a folder under the final name is always whole. case.json travels
with the other case files so that the folder loads as a case (`bronchopt.case.load_case`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from bronchopt import fileio
from bronchopt.case import CASE_FILES, Case, load_case
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.tum import read_tum, write_tum
from bronchopt.images import DEPTH_SCALE, read_depth_array, read_rgb_array

FORMAT = "bronchopt-sequence/1"


def frame_file(k: int) -> str:
    return f"{k:06d}.png"


@contextlib.contextmanager
def staged_folder(out: str | Path) -> Iterator[Path]:
    """Yield a new hidden folder beside `out`; on success it is renamed to `out` (which must not exist or
    be an empty folder), on an exception it is deleted and `out` is left as it was."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: the output exists and is not an empty folder; choose a new --out.")
    fileio.ensure_writable_dir(out.parent, "parent folder of the output")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    os.chmod(tmp, 0o777 & ~fileio._umask())  # mkdtemp makes it private; the result is an ordinary folder
    try:
        yield tmp
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def copy_case_files(case_dir: Path, out: Path) -> None:
    for name in CASE_FILES:
        shutil.copyfile(Path(case_dir) / name, out / name)


def write_calibration(out: Path, camera: Camera, fov_radius_px: float | None = None) -> None:
    cal = {**camera.to_dict(), "depth_scale": DEPTH_SCALE}
    if fov_radius_px is not None:
        cal["fov_radius_px"] = float(fov_radius_px)
    fileio.write_json(out / "calibration.json", cal)


def write_timed_tum(path: Path, times: np.ndarray, poses: np.ndarray, comment: str) -> None:
    """TUM with the timestamp (s, 6 decimals) as the id, as `evo` reads it."""
    write_tum(path, [f"{t:.6f}" for t in times], poses, comment=comment)


def read_timed_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,) s, poses (N, 4, 4)) of a TUM file whose ids are timestamps; InputError otherwise."""
    ids, T = read_tum(path)
    try:
        t = np.array([float(i) for i in ids], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: the first column must be a timestamp in seconds.") from None
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise InputError(f"{path}: the timestamps are not strictly increasing.")
    return t, T.numpy()


@dataclass
class Sequence:
    """A sequence folder, read (frames are read on demand).

    Attributes:
        root: the folder.
        meta: sequence.json.
        camera: the frames' intrinsics.
        fov_radius_px: radius of the circular field of view about the principal point, or None.
        times: (N,) float64 s.
        tracker: (N, 4, 4) float64 tracked T_world_cam (mm).
        gt: (N, 4, 4) float64 ground truth, or None (imported video). Never given to a method.
    """

    root: Path
    meta: dict
    camera: Camera
    fov_radius_px: float | None
    times: np.ndarray
    tracker: np.ndarray
    gt: np.ndarray | None

    def __len__(self) -> int:
        return len(self.times)

    @property
    def target(self) -> np.ndarray | None:
        t = self.meta.get("target_mm")
        return None if t is None else np.asarray(t, dtype=np.float64)

    def rgb(self, k: int) -> np.ndarray:
        """(H, W, 3) uint8 frame k."""
        return read_rgb_array(self.root / "frames" / frame_file(k))

    def true_depth(self, k: int) -> np.ndarray:
        """(H, W) float32 mm true depth of frame k (simulated sequences; evaluation and tests only)."""
        return read_depth_array(self.root / "depths" / frame_file(k))

    def case(self) -> Case:
        return load_case(self.root)


def read_sequence(root: str | Path) -> Sequence:
    """Read a sequence folder; a missing or inconsistent part is an InputError naming it."""
    root = Path(root)
    meta_path = root / "sequence.json"
    if not meta_path.is_file():
        raise InputError(f"{root}: not a sequence folder (sequence.json is missing).")
    try:
        meta = json.loads(meta_path.read_text())
        cal = json.loads((root / "calibration.json").read_text())
        camera = Camera.from_dict(cal)
    except FileNotFoundError:
        raise InputError(f"{root}: calibration.json is missing.") from None
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{root}: malformed sequence.json or calibration.json ({e}).") from None
    if meta.get("format") != FORMAT:
        raise InputError(f"{root}: sequence.json has format {meta.get('format')!r}, expected {FORMAT!r}.")
    times, tracker = read_timed_tum(root / "tracker.txt")
    gt = None
    if (root / "gt.txt").is_file():
        t_gt, gt = read_timed_tum(root / "gt.txt")
        if len(t_gt) != len(times) or np.abs(t_gt - times).max(initial=0) > 1e-5:
            raise InputError(f"{root}: gt.txt and tracker.txt have different timestamps.")
    n = len(times)
    if n == 0:
        raise InputError(f"{root}: tracker.txt holds no poses.")
    frames = root / "frames"
    if not (frames / frame_file(0)).is_file() or not (frames / frame_file(n - 1)).is_file() \
            or (frames / frame_file(n)).is_file():
        raise InputError(f"{root}: frames/ does not hold exactly one image per tracker pose ({n}).")
    return Sequence(root=root, meta=meta, camera=camera, fov_radius_px=cal.get("fov_radius_px"), times=times,
                    tracker=tracker, gt=gt)


# --- video (PyAV) ----------------------------------------------------------------------------------

class VideoWriter:
    """Write RGB frames `(H, W, 3) uint8` to an H.264 mp4 (yuv420p, so any player opens it) atomically:
    the file appears under `path` only after `close()`. Odd sizes are padded by one black pixel."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self.fps = Fraction(float(fps)).limit_denominator(1001)
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(fileio.atomic_path(self.path))
        self._container = None
        self._stream = None

    def write(self, rgb: np.ndarray) -> None:
        import av

        rgb = np.asarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        if h % 2 or w % 2:
            rgb = np.pad(rgb, ((0, h % 2), (0, w % 2), (0, 0)))
        if self._container is None:
            self._container = av.open(str(self._tmp), mode="w", format="mp4")
            self._stream = self._container.add_stream("libx264", rate=self.fps)
            self._stream.width, self._stream.height = rgb.shape[1], rgb.shape[0]
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": "20", "preset": "veryfast"}
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
        self._stack.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            if self._container is not None:
                self._container.close()
            self._stack.__exit__(exc_type, exc, tb)


def read_video(path: str | Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Decode a video (mp4, avi, ... whatever FFmpeg reads): (frames `(H, W, 3) uint8`, times (N,) s from
    the presentation timestamps, starting at 0). InputError for a file that is not a readable video."""
    import av

    path = Path(path)
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InputError(f"{path}: the file holds no video stream.")
            stream = container.streams.video[0]
            rate = float(stream.average_rate or stream.guessed_rate or 30)
            for k, frame in enumerate(container.decode(stream)):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.pts * stream.time_base) if frame.pts is not None else k / rate)
    except InputError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable video ({type(e).__name__}: {e}).") from None
    if not frames:
        raise InputError(f"{path}: the video holds no frames.")
    t = np.asarray(times, dtype=np.float64)
    return frames, t - t[0]
