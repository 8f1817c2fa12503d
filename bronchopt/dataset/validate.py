"""Independent check of a dataset folder (`bronchopt validate-dataset DIR`).

Uses only the dataset's own files — `mesh.ply`, `poses.txt`, `pairs.csv`, `calibration.json`,
`sdf.npz` and the PNGs — never the generator's code path or the prepared case:

- structure: everything `load_dataset` checks (format version, files, rows, frame PNGs);
- depth: a sample of frames re-rendered from mesh.ply at the poses.txt pose with the calibration; the
  median |depth PNG - render| over pixels valid in both must be < 0.05 mm, and at most 1 % of the
  pixels may be valid in one map only (train mode: the initial-pose depth of the same pairs too);
- images: the sampled frames' RGB PNGs decode at the calibrated size;
- rotations: every pose in poses.txt and pairs.csv has a unit quaternion in the file (|q| - 1 < 1e-6)
  and a proper rotation matrix (det = 1, R^T R = I within 1e-6);
- lumen: every initial camera centre has SDF < 0 (sdf.npz);
- levels: D = theta + 0.1 |dt| recomputed from the two poses matches pose_distance (1e-6) and the
  level, and D < 1.6; dataset.json's counts per level match pairs.csv.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bronchopt.anatomy.mesh import load_mesh
from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.dataset.reader import BenchmarkDataset, DatasetCase, load_dataset
from bronchopt.dataset.sampling import LEVELS, MAX_DISTANCE, level_of, pose_distance_np
from bronchopt.errors import InputError
from bronchopt.images import read_rgb_array
from bronchopt.render.raycast import Raycaster

DEPTH_TOLERANCE_MM = 0.05
MAX_VALIDITY_MISMATCH = 0.01
POSE_TOLERANCE = 1e-6


@dataclass
class Report:
    """Outcome of `validate_dataset`.

    Attributes:
        root: the dataset folder.
        frames_checked: frames re-rendered.
        pairs_checked: pairs whose poses, SDF and level were checked (all of them).
        depth_median_abs_mm: the largest per-frame median |depth difference| among the re-rendered frames.
        failures: one line per problem found; empty when the dataset is valid.
    """

    root: Path
    frames_checked: int = 0
    pairs_checked: int = 0
    depth_median_abs_mm: float = 0.0
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        head = (f"{self.root}: {self.pairs_checked} pairs checked, {self.frames_checked} frames re-rendered "
                f"(worst median |depth error| {self.depth_median_abs_mm:.4f} mm)")
        if self.ok:
            return f"{head}: OK"
        shown = self.failures[:20]
        more = [f"  ... and {len(self.failures) - len(shown)} more"] if len(self.failures) > len(shown) else []
        return "\n".join([f"{head}: FAILED ({len(self.failures)} problem(s))"] + [f"  {f}" for f in shown] + more)


def validate_dataset(root: str | Path, sample: int = 20, seed: int = 0) -> Report:
    """Check a dataset folder (see the module docstring); `sample` frames (over all cases, chosen with
    `seed`) are re-rendered. Structural errors raise `InputError` (from `load_dataset`); content errors
    are listed in the returned report."""
    ds = load_dataset(root)
    report = Report(root=Path(root))
    _check_counts(ds, report)
    for case in ds.cases.values():
        _check_poses_and_levels(case, report)
    frames = [(c, f) for c in ds.cases.values() for f in c.poses]
    rng = np.random.default_rng(seed)
    picks = sorted(rng.choice(len(frames), size=min(sample, len(frames)), replace=False).tolist()) if frames else []
    by_case: dict[str, list[int]] = {}
    for i in picks:
        by_case.setdefault(frames[i][0].name, []).append(frames[i][1])
    for name, frame_ids in by_case.items():
        _check_renders(ds, ds.cases[name], frame_ids, report)
    return report


def _check_counts(ds: BenchmarkDataset, report: Report) -> None:
    for entry in ds.meta["cases"]:
        case = ds.cases[entry["name"]]
        actual = {lv: sum(p.level == lv for p in case.pairs) for lv in LEVELS}
        if entry.get("counts") != actual:
            report.failures.append(f"{ds.root / 'dataset.json'}: case {case.name} counts {entry.get('counts')} "
                                   f"but pairs.csv has {actual}")
    total = {lv: sum(p.level == lv for p in ds.pairs()) for lv in LEVELS}
    total["total"] = len(ds.pairs())
    if ds.meta.get("counts") != total:
        report.failures.append(f"{ds.root / 'dataset.json'}: total counts {ds.meta.get('counts')} but pairs.csv "
                               f"files have {total}")


def _file_quaternions(path: Path, columns: slice, skip_header: bool) -> np.ndarray:
    rows = []
    lines = [s for line in path.read_text().splitlines() if (s := line.strip()) and not s.startswith("#")]
    for s in lines[1:] if skip_header else lines:
        fields = s.replace(",", " ").split()
        rows.append([float(x) for x in fields[columns]])
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def _rotation_problems(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return abs(np.linalg.det(R) - 1.0) > POSE_TOLERANCE or np.abs(R.T @ R - np.eye(3)).max() > POSE_TOLERANCE


def _check_poses_and_levels(case: DatasetCase, report: Report) -> None:
    fail = report.failures.append
    quaternion_columns = ((case.dir / "poses.txt", slice(4, 8), False), (case.dir / "pairs.csv", slice(9, 13), True))
    for path, cols, header in quaternion_columns:
        q = _file_quaternions(path, cols, header)
        bad = np.nonzero(np.abs(np.linalg.norm(q, axis=1) - 1.0) > POSE_TOLERANCE)[0]
        if len(bad):
            fail(f"{path}: {len(bad)} quaternion(s) not of unit norm (first at data row {bad[0] + 1})")
    for frame_id, T in case.poses.items():
        if _rotation_problems(T):
            fail(f"{case.dir / 'poses.txt'}: frame {frame_id} rotation is not proper (det/orthonormality)")
    if not case.pairs:
        return
    sdf = SDFGrid.load(case.dir / "sdf.npz")
    centres = np.stack([p.T_init[:3, 3] for p in case.pairs])
    inside = sdf.sample(centres)
    for p, s in zip(case.pairs, inside):
        where = f"{case.dir / 'pairs.csv'} pair {p.pair_id}"
        report.pairs_checked += 1
        if _rotation_problems(p.T_init):
            fail(f"{where}: initial rotation is not proper (det/orthonormality)")
        if not s < 0:
            fail(f"{where}: initial camera centre outside the lumen (SDF {s:.3f} mm)")
        d = pose_distance_np(case.poses[p.frame_id], p.T_init)
        if abs(d - p.pose_distance) > POSE_TOLERANCE:
            fail(f"{where}: pose_distance {p.pose_distance:.6f} but the poses give D = {d:.6f}")
        if d >= MAX_DISTANCE or level_of(d) != p.level:
            fail(f"{where}: level {p.level} but D = {d:.6f} is {level_of(d) or 'beyond hard (>= 1.6)'}")


def _check_renders(ds: BenchmarkDataset, case: DatasetCase, frame_ids: list[int], report: Report) -> None:
    raycaster = Raycaster.from_mesh(load_mesh(case.dir / "mesh.ply"))
    pair_of = {p.frame_id: p for p in case.pairs}
    for frame_id in frame_ids:
        report.frames_checked += 1
        views = [("depths", frame_id, case.poses[frame_id], case.depth)]
        if case.mode == "train" and frame_id in pair_of:
            p = pair_of[frame_id]
            views.append(("depths_init", p.pair_id, p.T_init, case.init_depth))
        for folder, key, T, read in views:
            where = f"{case.dir / folder / f'{key:06d}.png'}"
            try:
                stored = read(key)
            except InputError as e:
                report.failures.append(str(e))
                continue
            rendered = raycaster.cast(T, case.camera).depth[0].numpy()
            both = (stored > 0) & (rendered > 0)
            mismatch = float(np.mean((stored > 0) != (rendered > 0)))
            err = float(np.median(np.abs(stored[both] - rendered[both]))) if both.any() else float("inf")
            report.depth_median_abs_mm = max(report.depth_median_abs_mm, err)
            if not err < DEPTH_TOLERANCE_MM:
                report.failures.append(f"{where}: median |depth - re-render| {err:.4f} mm >= {DEPTH_TOLERANCE_MM} mm")
            if mismatch > MAX_VALIDITY_MISMATCH:
                report.failures.append(f"{where}: {100 * mismatch:.1f} % of pixels have depth in only one of file "
                                       f"and re-render")
        try:
            img = read_rgb_array(case.dir / "images" / f"{frame_id:06d}.png")
            if img.shape[:2] != (case.camera.height, case.camera.width):
                report.failures.append(f"{case.dir / 'images' / f'{frame_id:06d}.png'}: size {img.shape[1]} x "
                                       f"{img.shape[0]} does not match calibration.json")
        except InputError as e:
            report.failures.append(str(e))


# --- command line ----------------------------------------------------------------------------------

def add_validate_dataset_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bronchopt validate-dataset` on an argparse subparsers object."""
    p = subparsers.add_parser("validate-dataset", help="check a dataset folder against its own mesh and poses")
    p.add_argument("root", type=Path, metavar="DIR", help="dataset folder (holds dataset.json)")
    p.add_argument("--sample", type=int, default=20, help="frames to re-render (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the frame sample (default 0)")
    p.set_defaults(func=run_validate_dataset)
    return p


def run_validate_dataset(args: argparse.Namespace) -> None:
    """Print the verdict; a failed check raises InputError (the CLI's exit code 2)."""
    if args.sample < 0:
        raise InputError(f"--sample must be >= 0, got {args.sample}.")
    report = validate_dataset(args.root, sample=args.sample, seed=args.seed)
    print(report.summary())
    if not report.ok:
        raise InputError(f"{args.root}: the dataset failed {len(report.failures)} check(s), listed above.")
