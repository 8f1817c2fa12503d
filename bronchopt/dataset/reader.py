"""Read a dataset written by `bronchopt make-dataset` (layout in `dataset/writer.py`, DESIGN §4).

`load_dataset(root)` checks the structure up front and raises an `InputError` naming the file, and the
line where there is one:

- dataset.json: valid JSON, the format version, the mode, the cases;
- per case: every case file present; calibration.json complete and positive; poses.txt and pairs.csv
  parse row by row, end with a newline (a file cut short does not) and hold as many frames and pairs
  as dataset.json counts (content checks such as levels and unit quaternions are `validate.py`'s);
- every frame's PNG (and, in train mode, every initial-pose PNG): present, a PNG from its signature to
  its closing IEND chunk, RGB (images) or one 16-bit channel (depths), at the size calibration.json says.

Pixel data is decoded lazily (`DatasetCase.image` / `depth`); a PNG whose data is corrupt inside is an
`InputError` naming it when it is read.

    ds = load_dataset("out/bench")
    for pair in ds.pairs():
        case = ds.cases[pair.case]
        rgb = case.image(pair.frame_id)          # (H, W, 3) uint8
        T_init = pair.T_init                     # (4, 4) float64, to be corrected
        T_gt = case.poses[pair.frame_id]         # (4, 4) float64, never shown to a method
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bronchopt.case import CASE_FILES, Case, load_case
from bronchopt.dataset.sampling import LEVELS, pose_from_values
from bronchopt.dataset.writer import FORMAT, PAIRS_HEADER, frame_name
from bronchopt.errors import InputError
from bronchopt.geometry.camera import Camera
from bronchopt.geometry.tum import read_tum
from bronchopt.images import read_depth_array, read_rgb_array

_CALIBRATION_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# Colour type and bit depth of the IHDR chunk: 8-bit RGB for images, 16-bit grey for depths.
_PNG_KINDS = {"images": (2, 8, "an 8-bit RGB"), "depths": (0, 16, "a 16-bit one-channel")}


@dataclass(frozen=True, eq=False)
class Pair:
    """One evaluation unit: a frame, the initial pose to correct, and its difficulty.

    Attributes:
        case: name of the case (key of `BenchmarkDataset.cases`).
        pair_id: unique within the case.
        frame_id: the frame whose image, depth and ground-truth pose belong to the pair.
        level: "easy" | "medium" | "hard".
        pose_distance: D = theta + 0.1 |dt| between initial and true pose (rad + 0.1/mm * mm).
        branch_id, generation: where on the airway tree the frame was sampled.
        T_init: (4, 4) float64 initial `T_world_cam` (mm), read-only.
    """

    case: str
    pair_id: int
    frame_id: int
    level: str
    pose_distance: float
    branch_id: int
    generation: int
    T_init: np.ndarray


@dataclass(eq=False)
class DatasetCase:
    """One case of a dataset: its camera, ground-truth poses, pairs, and lazy access to pixels and anatomy.

    Attributes:
        name: case name (its folder name).
        dir: the case folder inside the dataset.
        camera: intrinsics of every image of the case.
        poses: frame_id -> (4, 4) float64 ground-truth `T_world_cam` (mm), in file order.
        pairs: in file order.
        depth_scale: depth PNG value per mm (100.0).
        mode: "benchmark" or "train" (train has images at the initial poses).
    """

    name: str
    dir: Path
    camera: Camera
    poses: dict[int, np.ndarray]
    pairs: list[Pair]
    depth_scale: float = 100.0
    mode: str = "benchmark"
    _anatomy: Case | None = field(default=None, repr=False)

    def _png(self, folder: str, key: int) -> Path:
        return self.dir / folder / f"{frame_name(key)}.png"

    def _check_shape(self, a: np.ndarray, path: Path) -> np.ndarray:
        if a.shape[:2] != (self.camera.height, self.camera.width):
            raise InputError(f"{path}: image is {a.shape[1]} x {a.shape[0]} pixels, calibration.json says "
                             f"{self.camera.width} x {self.camera.height}.")
        return a

    def _frame(self, frame_id: int) -> int:
        if frame_id not in self.poses:
            raise KeyError(f"case {self.name} has no frame {frame_id}")
        return frame_id

    def image(self, frame_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB at the frame's ground-truth pose."""
        path = self._png("images", self._frame(frame_id))
        return self._check_shape(read_rgb_array(path), path)

    def depth(self, frame_id: int) -> np.ndarray:
        """(H, W) float32 z-depth in mm at the frame's ground-truth pose (0 = no surface)."""
        path = self._png("depths", self._frame(frame_id))
        return self._check_shape(read_depth_array(path, self.depth_scale), path)

    def init_image(self, pair_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB at the pair's initial pose (train mode only)."""
        path = self._png("images_init", pair_id)
        return self._check_shape(read_rgb_array(path), path)

    def init_depth(self, pair_id: int) -> np.ndarray:
        """(H, W) float32 z-depth in mm at the pair's initial pose (train mode only)."""
        path = self._png("depths_init", pair_id)
        return self._check_shape(read_depth_array(path, self.depth_scale), path)

    def anatomy(self) -> Case:
        """The case's mesh, centerline tree and SDF (loaded on first use, then cached)."""
        if self._anatomy is None:
            self._anatomy = load_case(self.dir)
        return self._anatomy


@dataclass(eq=False)
class BenchmarkDataset:
    """A dataset folder.

    Attributes:
        root: the dataset folder.
        meta: dataset.json content.
        cases: case name -> `DatasetCase`, in dataset.json order.
    """

    root: Path
    meta: dict
    cases: dict[str, DatasetCase]

    @property
    def mode(self) -> str:
        return self.meta["mode"]

    def pairs(self) -> list[Pair]:
        """Every pair, case by case in dataset.json order, each case's in pairs.csv order."""
        return [p for c in self.cases.values() for p in c.pairs]


def load_dataset(root: str | Path) -> BenchmarkDataset:
    """Open and check a dataset folder; see the module docstring for what is checked."""
    root = Path(root)
    meta_path = root / "dataset.json"
    if not meta_path.is_file():
        hint = " (the run did not finish; rerun make-dataset with --resume)" if (root / ".partial").is_dir() else ""
        raise InputError(f"{meta_path}: missing; {root} is not a finished bronchopt dataset{hint}.")
    try:
        meta = json.loads(meta_path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{meta_path}: not valid JSON ({e}).") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise InputError(f"{meta_path}: format is {found!r}, this reader reads {FORMAT!r}.")
    mode = meta.get("mode")
    if mode not in ("benchmark", "train"):
        raise InputError(f"{meta_path}: mode must be 'benchmark' or 'train', got {mode!r}.")
    try:
        entries = list(meta["cases"])
        names = [str(c["name"]) for c in entries]
    except (KeyError, TypeError):
        raise InputError(f"{meta_path}: 'cases' must be a list of objects with a 'name'.") from None
    cases = {name: _load_case(root / name, name, mode, entry, meta_path) for name, entry in zip(names, entries)}
    return BenchmarkDataset(root=root, meta=meta, cases=cases)


def _load_case(case_dir: Path, name: str, mode: str, entry: dict, meta_path: Path) -> DatasetCase:
    if not case_dir.is_dir():
        raise InputError(f"{case_dir}: case folder listed in dataset.json is missing.")
    for f in ("calibration.json", "poses.txt", "pairs.csv") + CASE_FILES:
        if not (case_dir / f).is_file():
            raise InputError(f"{case_dir / f}: missing case file.")
    camera, depth_scale = _read_calibration(case_dir / "calibration.json")
    poses = _read_poses(case_dir / "poses.txt")
    pairs = _read_pairs(case_dir / "pairs.csv", name, poses)
    _check_counts(entry, poses, pairs, case_dir, meta_path)
    views = [(folder, i, f"frame PNG missing (frame {i} is in poses.txt)") for i in poses
             for folder in ("images", "depths")]
    if mode == "train":
        views += [(folder, p.pair_id, f"initial-pose PNG missing (pair {p.pair_id} is in pairs.csv)") for p in pairs
                  for folder in ("images_init", "depths_init")]
    for folder, key, missing in views:
        path = case_dir / folder / f"{frame_name(key)}.png"
        if not path.is_file():
            raise InputError(f"{path}: {missing}.")
        _check_png(path, folder.removesuffix("_init"), camera)
    return DatasetCase(name=name, dir=case_dir, camera=camera, poses=poses, pairs=pairs,
                       depth_scale=depth_scale, mode=mode)


def _check_counts(entry: dict, poses: dict, pairs: list[Pair], case_dir: Path, meta_path: Path) -> None:
    """poses.txt and pairs.csv hold what dataset.json counts for the case (a file cut at a line end
    parses, but comes up short)."""
    if not isinstance(entry, dict):
        return
    path = case_dir / "pairs.csv"
    want = entry.get("pairs")
    if isinstance(want, int) and len(pairs) != want:
        raise InputError(f"{path}: {len(pairs)} pairs, but {meta_path} counts {want} for case {entry['name']} "
                         f"(the file is incomplete or from another run).")
    sampled, dropped = entry.get("frames_sampled"), entry.get("frames_dropped")
    if isinstance(sampled, int) and isinstance(dropped, int) and len(poses) != sampled - dropped:
        raise InputError(f"{case_dir / 'poses.txt'}: {len(poses)} frames, but {meta_path} counts "
                         f"{sampled - dropped} for case {entry['name']} (the file is incomplete or from another run).")


def _check_png(path: Path, kind: str, camera: Camera) -> None:
    """A whole PNG (signature, IHDR, closing IEND chunk) of the expected kind at the calibrated size.

    Reads the first 33 and the last 12 bytes only; the pixel data is checked when it is decoded.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(33)
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 12))
            tail = f.read(12)
    except OSError as e:
        raise InputError(f"{path}: cannot be read ({e.strerror or e}).") from None
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise InputError(f"{path}: not a PNG file (bad signature or header).")
    if tail != _PNG_IEND:
        raise InputError(f"{path}: the PNG is truncated (it does not end with the IEND chunk).")
    width, height, bit_depth, colour = struct.unpack(">IIBB", head[16:26])
    want_colour, want_depth, name = _PNG_KINDS[kind]
    if (colour, bit_depth) != (want_colour, want_depth):
        raise InputError(f"{path}: expected {name} PNG, got colour type {colour} at {bit_depth} bits.")
    if (width, height) != (camera.width, camera.height):
        raise InputError(f"{path}: image is {width} x {height} pixels, calibration.json says "
                         f"{camera.width} x {camera.height}.")


def _read_calibration(path: Path) -> tuple[Camera, float]:
    try:
        d = json.loads(path.read_text())
        missing = [k for k in _CALIBRATION_KEYS if k not in d]
        if missing:
            raise InputError(f"{path}: missing key(s) {', '.join(missing)}.")
        scale = float(d["depth_scale"])
        camera = Camera.from_dict(d)
    except (ValueError, TypeError) as e:
        raise InputError(f"{path}: malformed calibration ({e}).") from None
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: depth_scale must be a positive number, got {d['depth_scale']!r}.")
    return camera, scale


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of the non-blank, non-comment lines; the file must end with a
    newline, as every file bronchopt writes does (one cut short does not)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot be read as text ({e}).") from None
    if text and not text.endswith("\n"):
        raise InputError(f"{path}: the last line has no newline; the file is truncated.")
    return [(n, s) for n, line in enumerate(text.splitlines(), start=1)
            if (s := line.strip()) and not s.startswith("#")]


def _read_poses(path: Path) -> dict[int, np.ndarray]:
    lines = _data_lines(path)
    ids, T = read_tum(path)  # validates the numbers, naming file and line
    poses: dict[int, np.ndarray] = {}
    for (lineno, _), name, Ti in zip(lines, ids, T.numpy()):
        if not name.isdigit():
            raise InputError(f"{path} line {lineno}: frame id {name!r} is not a non-negative integer.")
        if int(name) in poses:
            raise InputError(f"{path} line {lineno}: frame id {name} appears twice.")
        Ti = Ti.copy()
        Ti.setflags(write=False)
        poses[int(name)] = Ti
    return poses


def _read_pairs(path: Path, case: str, poses: dict[int, np.ndarray]) -> list[Pair]:
    lines = _data_lines(path)
    expected = PAIRS_HEADER.split(",")
    if not lines or [h.strip() for h in lines[0][1].split(",")] != expected:
        first = lines[0] if lines else (1, "")
        raise InputError(f"{path} line {first[0]}: header must be {PAIRS_HEADER!r}, got {first[1]!r}.")
    pairs: list[Pair] = []
    seen: set[int] = set()
    for lineno, text in lines[1:]:
        where = f"{path} line {lineno}"
        fields = [f.strip() for f in text.split(",")]
        if len(fields) != len(expected):
            raise InputError(f"{where}: {len(fields)} fields, expected {len(expected)} ({PAIRS_HEADER}).")
        try:
            pair_id, frame_id, branch_id, generation = (int(fields[i]) for i in (0, 1, 4, 5))
        except ValueError:
            raise InputError(f"{where}: pair_id, frame_id, branch_id and generation must be integers: "
                             f"{text!r}.") from None
        level = fields[2]
        if level not in LEVELS:
            raise InputError(f"{where}: unknown level {level!r} (expected one of {', '.join(LEVELS)}).")
        try:
            numbers = [float(f) for f in [fields[3]] + fields[6:]]
        except ValueError:
            raise InputError(f"{where}: pose_distance and tx..qw must be numbers: {text!r}.") from None
        if not all(math.isfinite(x) for x in numbers):
            raise InputError(f"{where}: NaN or infinite value: {text!r}.")
        if math.sqrt(sum(x * x for x in numbers[4:])) < 1e-12:
            raise InputError(f"{where}: zero quaternion, which is not a rotation.")
        if frame_id not in poses:
            raise InputError(f"{where}: unknown frame id {frame_id} (not in {path.parent / 'poses.txt'}).")
        if pair_id in seen:
            raise InputError(f"{where}: pair id {pair_id} appears twice.")
        seen.add(pair_id)
        T = pose_from_values(numbers[1:])
        T.setflags(write=False)
        pairs.append(Pair(case=case, pair_id=pair_id, frame_id=frame_id, level=level, pose_distance=numbers[0],
                          branch_id=branch_id, generation=generation, T_init=T))
    return pairs

