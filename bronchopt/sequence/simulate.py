"""Simulated bronchoscopy sequences (`bronchopt simulate-sequence`): a scope driven from the upper trachea
to a target, its frames, and a drifting tracker.

- **Path**: the centerline graph (networkx; nodes are centerline points, a child's first point joins its
  parent's nearest point) from the point `start_mm` below the top of the trachea to the airway point
  nearest the target (default: the end of a leaf branch drawn by the seed, `end_margin_mm` short of
  it), resampled every 0.5 mm and smoothed (sigma `smooth_mm`) so that the scope rounds the carinas.
- **Motion** (`MotionConfig`): arc length advanced at a varying speed with pauses and short retractions;
  the tip off the centerline by up to `offset_fraction` of the local radius; the view direction turned
  from the path's tangent by up to `view_deviation_rad`; a slow roll. Every random profile is smooth
  noise (gaussian-filtered white noise, `_smooth_noise`). A tip position whose SDF is not below
  `-margin_mm` is pulled towards the centerline until it is, so the camera is always in the lumen.
- **Frames**: RGB (`Shader`, auto exposure) and true depth at every pose; frame k is at `t = k / fps`.
- **Divergence** (`divergence_mm > 0`): the frames are rendered in a smoothly deformed copy of the
  airway, `p -> p + D(p)` with `D = divergence_mm * w(p) * u(p)`, `u` a sum of random long-wavelength
  (80-160 mm) sinusoids and `w` growing linearly with the distance from the carina (0 at the carina, 1 at
  the farthest centerline point); `max |D|` over the centerline is exactly `divergence_mm`. The scope's
  physical position is `t + D(t)` (orientation kept); the ground truth stays the anatomical pose in the
  undeformed CT, which is what a method registering to the CT should recover, and the tracker follows
  the physical pose.
- **Tracker**: `tracker.py` on the physical poses, pivoting about the carina.

Everything is drawn from `SeedSequence(seed)`: the same case, settings and seed give the same files.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from pathlib import Path

import networkx as nx
import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

from bronchopt import __version__, fileio
from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree, unit_tangents
from bronchopt.case import Case, load_case
from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import look_along
from bronchopt.images import write_depth_png, write_rgb_png
from bronchopt.render.appearance import AppearanceConfig, Shader
from bronchopt.render.raycast import Raycaster
from bronchopt.sequence.io import (FORMAT, copy_case_files, frame_file, staged_folder, write_calibration,
                                   write_timed_tum)
from bronchopt.sequence.tracker import DEFAULT_TRACKER, simulate_tracker, tracker_preset

_STEP_MM = 0.5


@dataclass(frozen=True)
class MotionConfig:
    """How the simulated scope moves (lengths mm, angles rad, times s).

    The defaults were set by eye against bronchoscopy video: an operator advances in bursts, stops to
    look, pulls back a little at carinas, keeps the tip off-centre and looks at walls."""

    start_mm: float = 15.0
    """start this far below the top end of the trachea."""
    end_margin_mm: float = 4.0
    """stop this far before the end of a leaf branch (default target)."""
    smooth_mm: float = 3.0
    """gaussian smoothing of the path (rounds the turns at bifurcations)."""
    speed_variation: float = 0.5
    """relative standard deviation of the advancing speed (correlation 1 s)."""
    pauses_per_s: float = 0.1
    """rate of pauses, each 0.3-1.0 s long."""
    retractions_per_s: float = 0.08
    """rate of short retractions, each 0.3-0.7 s at half the mean speed backwards."""
    offset_fraction: float = 0.35
    """largest tip offset from the centerline, as a fraction of the local radius."""
    view_deviation_rad: float = 0.2
    """standard deviation of the view direction's deviation from the tangent, per axis (correlation 1.5 s)."""
    roll_rate_rad_s: float = 0.15
    """standard deviation of the roll rate (correlation 2 s)."""
    margin_mm: float = 0.5
    """the camera centre stays this far inside the lumen wall (SDF <= -margin)."""


@dataclass(frozen=True)
class SequenceConfig:
    """Everything that determines a simulated sequence (saved in sequence.json as `generator`)."""

    seed: int
    seconds: float = 10.0
    fps: float = 30.0
    tracker: str = DEFAULT_TRACKER
    divergence_mm: float = 0.0
    target_mm: tuple[float, float, float] | None = None
    camera: Camera = DEFAULT_CAMERA
    motion: MotionConfig = MotionConfig()
    appearance: AppearanceConfig = AppearanceConfig()

    def to_dict(self) -> dict:
        return {"seed": self.seed, "seconds": self.seconds, "fps": self.fps, "tracker": self.tracker,
                "tracker_preset": tracker_preset(self.tracker).to_dict(), "divergence_mm": self.divergence_mm,
                "target_mm": None if self.target_mm is None else list(self.target_mm),
                "camera": self.camera.to_dict(), "motion": asdict(self.motion),
                "appearance": asdict(self.appearance), "bronchopt": __version__}


# --- path ------------------------------------------------------------------------------------------

def centerline_graph(tree: AirwayTree) -> nx.Graph:
    """Nodes `(branch_id, index)` with attribute `pos` (3,) mm; edges weighted by length (mm)."""
    g = nx.Graph()
    index = tree.by_id()
    for b in tree.branches:
        for i, p in enumerate(b.points):
            g.add_node((b.id, i), pos=p, radius=float(b.radius[i]))
        for i in range(len(b.points) - 1):
            g.add_edge((b.id, i), (b.id, i + 1), weight=float(np.linalg.norm(b.points[i + 1] - b.points[i])))
    for b in tree.branches:
        if b.parent is not None and b.parent in index:
            parent = index[b.parent]
            j = int(np.argmin(np.linalg.norm(parent.points - b.points[0], axis=1)))
            g.add_edge((b.id, 0), (parent.id, j), weight=float(np.linalg.norm(parent.points[j] - b.points[0])))
    return g


def _resample(points: np.ndarray, values: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    q = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(q, s, points[:, k]) for k in range(3)], 1), np.interp(q, s, values)


def scope_path(tree: AirwayTree, sdf: SDFGrid, target_mm: np.ndarray | None, rng: np.random.Generator,
               motion: MotionConfig = MotionConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scope's path: (points (M, 3) mm every 0.5 mm, radius (M,) mm, goal (3,) mm).

    The goal is the centerline point nearest `target_mm`, or the end of a leaf drawn by `rng`. The path is
    cut where the smoothed curve comes within `margin_mm` of the wall."""
    g = centerline_graph(tree)
    trachea = tree.by_id()[tree.root]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trachea.points, axis=0), axis=1))])
    start = (trachea.id, int(np.searchsorted(s, min(motion.start_mm, 0.3 * s[-1]))))
    if target_mm is not None:
        nodes = list(g.nodes)
        pos = np.stack([g.nodes[n]["pos"] for n in nodes])
        goal = nodes[int(np.argmin(np.linalg.norm(pos - np.asarray(target_mm), axis=1)))]
    else:
        leaves = [b for b in tree.branches if not tree.children(b.id) and b.id != tree.root]
        if not leaves:
            raise InputError("The airway tree has no branch below the trachea to drive to.")
        leaf = leaves[int(rng.integers(len(leaves)))]
        sl = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(leaf.points, axis=0), axis=1))])
        goal = (leaf.id, int(max(0, np.searchsorted(sl, sl[-1] - motion.end_margin_mm) - 1)))
    try:
        nodes = nx.shortest_path(g, start, goal, weight="weight")
    except nx.NetworkXNoPath:
        raise InputError("The target is not connected to the trachea on the centerline graph.") from None
    points = np.stack([g.nodes[n]["pos"] for n in nodes])
    radius = np.array([g.nodes[n]["radius"] for n in nodes])
    if len(points) < 2:
        raise InputError("The target is at the start of the path; choose a target farther down the airway.")
    points, radius = _resample(points, radius, _STEP_MM)
    sigma = motion.smooth_mm / _STEP_MM
    points = gaussian_filter1d(points, sigma, axis=0, mode="nearest")
    radius = gaussian_filter1d(radius, sigma, mode="nearest")
    inside = sdf.sample(points) < -motion.margin_mm
    if not inside[0]:
        raise InputError("The start of the path in the trachea is not inside the lumen.")
    end = len(points) if inside.all() else int(np.argmin(inside))
    if end < 4:
        raise InputError("The path to the target leaves the lumen right away.")
    return points[:end], radius[:end], points[end - 1]


def path_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangent and two normals along a polyline by parallel transport: (t, n1, n2), each (M, 3)."""
    t = unit_tangents(points)
    n1 = np.zeros_like(t)
    a = np.eye(3)[int(np.argmin(np.abs(t[0])))]
    n1[0] = a - a @ t[0] * t[0]
    n1[0] /= np.linalg.norm(n1[0])
    for k in range(1, len(t)):
        v = n1[k - 1] - n1[k - 1] @ t[k] * t[k]
        n1[k] = v / np.linalg.norm(v)
    return t, n1, np.cross(t, n1)


# --- motion ----------------------------------------------------------------------------------------

def _smooth_noise(rng: np.random.Generator, n: int, fps: float, corr_s: float) -> np.ndarray:
    """(n,) stationary smooth gaussian noise with unit standard deviation, correlation ~`corr_s` s."""
    sigma = max(corr_s * fps, 1e-6)
    pad = int(4 * sigma) + 1
    x = gaussian_filter1d(rng.normal(size=n + 2 * pad), sigma, mode="wrap")[pad:pad + n]
    return x * np.sqrt(2.0 * np.sqrt(np.pi) * sigma)


def arclength_profile(n: int, fps: float, length_mm: float, rng: np.random.Generator,
                      motion: MotionConfig = MotionConfig()) -> np.ndarray:
    """(n,) arc length (mm) of the tip at each frame: 0 at the start, `length_mm` at the end, varying
    speed with pauses and retractions."""
    speed = np.clip(1.0 + motion.speed_variation * _smooth_noise(rng, n, fps, 1.0), 0.05, None)
    seconds = n / fps
    for rate, lo, hi, value in ((motion.pauses_per_s, 0.3, 1.0, 0.0),
                                (motion.retractions_per_s, 0.3, 0.7, -0.5)):
        for _ in range(rng.poisson(rate * seconds)):
            k0 = int(rng.integers(int(0.1 * n), max(int(0.1 * n) + 1, int(0.9 * n))))
            speed[k0:k0 + max(1, int(rng.uniform(lo, hi) * fps))] = value
    s = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    if s[-1] <= 0:
        return np.linspace(0.0, length_mm, n)
    return np.clip(s * (length_mm / s[-1]), 0.0, length_mm)


def scope_poses(points: np.ndarray, radius: np.ndarray, sdf: SDFGrid, n: int, fps: float,
                rng: np.random.Generator, motion: MotionConfig = MotionConfig()) -> np.ndarray:
    """(n, 4, 4) T_world_cam of the scope along the path `points (M, 3)` (0.5 mm apart)."""
    t_axis, n1, n2 = path_frames(points)
    s_path = np.arange(len(points)) * _STEP_MM
    s = arclength_profile(n, fps, s_path[-1], rng, motion)

    def at(a: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(s, s_path, a[:, k]) for k in range(a.shape[1])], 1)

    centre, tang, u1, u2 = at(points), at(t_axis), at(n1), at(n2)
    r = np.interp(s, s_path, radius)
    frac = motion.offset_fraction * np.tanh(np.abs(_smooth_noise(rng, n, fps, 1.5)))
    phi = rng.uniform(0, 2 * np.pi) + np.cumsum(0.6 * _smooth_noise(rng, n, fps, 2.0)) / fps
    offset = (frac * r)[:, None] * (np.cos(phi)[:, None] * u1 + np.sin(phi)[:, None] * u2)
    pos = centre + offset
    for _ in range(8):
        bad = sdf.sample(pos) >= -motion.margin_mm
        if not bad.any():
            break
        offset[bad] *= 0.6
        pos = centre + offset
    bad = sdf.sample(pos) >= -motion.margin_mm
    pos[bad] = centre[bad]
    dev1 = motion.view_deviation_rad * _smooth_noise(rng, n, fps, 1.5)
    dev2 = motion.view_deviation_rad * _smooth_noise(rng, n, fps, 1.5)
    forward = tang + np.tan(dev1)[:, None] * u1 + np.tan(dev2)[:, None] * u2
    roll = rng.uniform(-np.pi, np.pi) + np.cumsum(motion.roll_rate_rad_s * _smooth_noise(rng, n, fps, 2.0)) / fps
    T = look_along(torch.as_tensor(pos), torch.as_tensor(forward), roll=torch.as_tensor(roll),
                   up_hint=-torch.as_tensor(u1))
    return T.numpy()


# --- divergence ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Divergence:
    """The smooth CT-to-body deformation `p -> p + D(p)` (module docstring)."""

    amplitude_mm: float
    carina: np.ndarray
    reach_mm: float
    k: np.ndarray  # (3, m, 3) wave vectors per output axis, 1/mm
    phase: np.ndarray  # (3, m)
    scale: float

    @classmethod
    def draw(cls, amplitude_mm: float, tree: AirwayTree, rng: np.random.Generator, waves: int = 3) -> "Divergence":
        carina = tree.by_id()[tree.root].points[-1]
        pts = tree.all_points()
        reach = float(np.linalg.norm(pts - carina, axis=1).max()) or 1.0
        dirs = rng.normal(size=(3, waves, 3))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        k = dirs * (2 * np.pi / rng.uniform(80.0, 160.0, size=(3, waves, 1)))
        d = cls(amplitude_mm, carina, reach, k, rng.uniform(0, 2 * np.pi, size=(3, waves)), 1.0)
        peak = float(np.linalg.norm(d._raw(pts), axis=1).max())
        return cls(amplitude_mm, carina, reach, k, d.phase, 1.0 / peak if peak > 0 else 0.0)

    def _raw(self, p: np.ndarray) -> np.ndarray:
        w = np.clip(np.linalg.norm(p - self.carina, axis=-1) / self.reach_mm, 0.0, 1.0)
        u = np.stack([np.sin(p @ self.k[a].T + self.phase[a]).sum(-1) for a in range(3)], -1) / self.k.shape[1]
        return w[..., None] * u

    def displacement(self, p: np.ndarray) -> np.ndarray:
        """D(p) (..., 3) mm at world points p (..., 3) mm."""
        return self.amplitude_mm * self.scale * self._raw(np.asarray(p, dtype=np.float64))


# --- the sequence ----------------------------------------------------------------------------------

def _check(config: SequenceConfig) -> int:
    if isinstance(config.seed, bool) or not isinstance(config.seed, (int, np.integer)) or config.seed < 0:
        raise InputError(f"The seed must be a non-negative integer, got {config.seed!r}.")
    if not (np.isfinite(config.fps) and config.fps > 0):
        raise InputError(f"--fps must be positive, got {config.fps}.")
    if not (np.isfinite(config.seconds) and config.seconds > 0):
        raise InputError(f"--seconds must be positive, got {config.seconds}.")
    if not (np.isfinite(config.divergence_mm) and config.divergence_mm >= 0):
        raise InputError(f"--divergence must be a non-negative number of mm, got {config.divergence_mm}.")
    if config.target_mm is not None and not np.all(np.isfinite(config.target_mm)):
        raise InputError("--target must be three finite numbers (mm).")
    tracker_preset(config.tracker)
    n = int(round(config.seconds * config.fps))
    if n < 2:
        raise InputError(f"The sequence would have {n} frame(s); give more --seconds or a higher --fps.")
    return n


def simulate_sequence(case_dir: str | Path, out: str | Path, config: SequenceConfig, progress: bool = True) -> dict:
    """Simulate a sequence of the prepared case into the new folder `out`; returns sequence.json's content."""
    from tqdm import tqdm

    n = _check(config)
    case: Case = load_case(case_dir)
    rng_path, rng_motion, rng_div, rng_tracker, rng_noise = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(config.seed)).spawn(5))
    target = None if config.target_mm is None else np.asarray(config.target_mm, dtype=np.float64)
    points, radius, goal = scope_path(case.tree, case.sdf, target, rng_path, config.motion)
    times = np.arange(n) / config.fps
    T_gt = scope_poses(points, radius, case.sdf, n, config.fps, rng_motion, config.motion)
    vertices = np.asarray(case.mesh.vertices, dtype=np.float64)
    T_phys = T_gt.copy()
    if config.divergence_mm > 0:
        div = Divergence.draw(config.divergence_mm, case.tree, rng_div)
        vertices = vertices + div.displacement(vertices)
        T_phys[:, :3, 3] += div.displacement(T_gt[:, :3, 3])
    carina = case.tree.by_id()[case.tree.root].points[-1]
    trace = simulate_tracker(T_phys, times, tracker_preset(config.tracker), carina, rng_tracker)
    noise_seeds = rng_noise.integers(0, 2**31 - 1, size=n)

    raycaster = Raycaster(vertices, np.asarray(case.mesh.faces))
    shader = Shader(raycaster, config.appearance)
    cam = config.camera
    meta = {
        "format": FORMAT, "source": "simulated", "case": case.name, "case_source": str(Path(case_dir).resolve()),
        "fps": config.fps, "frames": n, "seed": int(config.seed), "generator": config.to_dict(),
        "target_mm": (goal if target is None else target).round(4).tolist(),
        "path_end_mm": goal.round(4).tolist(), "path_length_mm": round((len(points) - 1) * _STEP_MM, 2),
        "tracker": trace.info, "dropout_frames": np.flatnonzero(trace.dropout).tolist(),
    }
    with staged_folder(out) as tmp:
        (tmp / "frames").mkdir()
        (tmp / "depths").mkdir()
        copy_case_files(Path(case_dir), tmp)
        write_calibration(tmp, cam)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # bit-identical shading whatever the machine's thread count
        try:
            for k in tqdm(range(n), disable=not progress, unit="frame", desc="simulate-sequence"):
                hits = raycaster.cast(T_phys[k], cam)
                rgb = shader(hits, torch.as_tensor(T_phys[k]), cam, seed=int(noise_seeds[k]))
                write_rgb_png(tmp / "frames" / frame_file(k), rgb[0])
                write_depth_png(tmp / "depths" / frame_file(k), hits.depth[0])
        finally:
            torch.set_num_threads(threads)
        write_timed_tum(tmp / "gt.txt", times, T_gt, f"bronchopt simulated sequence of {case.name}, seed "
                        f"{config.seed}: ground-truth T_world_cam in the CT frame (t s, mm)")
        write_timed_tum(tmp / "tracker.txt", times, trace.poses,
                        f"simulated tracker, preset {config.tracker}: T_world_cam (t s, mm)")
        fileio.write_json(tmp / "sequence.json", meta)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_simulate_sequence_parser(subparsers) -> argparse.ArgumentParser:
    from bronchopt.sequence.tracker import TRACKER_PRESETS

    p = subparsers.add_parser("simulate-sequence", help="prepared case -> simulated bronchoscopy video with "
                              "a drifting tracker (frames, true depth, gt.txt, tracker.txt)")
    p.add_argument("case", type=Path, metavar="CASE_DIR", help="prepared case folder")
    p.add_argument("--out", type=Path, required=True, help="sequence folder to write (new)")
    p.add_argument("--seed", type=int, default=0, help="seed of the path, motion, tracker and noise (default 0)")
    p.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="world point (mm) to drive to (default: the end of a leaf branch chosen by the seed)")
    p.add_argument("--seconds", type=float, default=10.0, help="duration (default 10)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--tracker", default=DEFAULT_TRACKER, choices=sorted(TRACKER_PRESETS),
                   help=f"tracker error preset (default {DEFAULT_TRACKER})")
    p.add_argument("--divergence", type=float, default=0.0, metavar="MM",
                   help="CT-to-body divergence: largest displacement (mm) of the deformed airway the frames "
                        "are rendered in (default 0)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size (default 200 200)")
    p.set_defaults(func=run_simulate_sequence)
    return p


def run_simulate_sequence(args: argparse.Namespace) -> None:
    camera = DEFAULT_CAMERA
    if args.size is not None:
        if min(args.size) < 8:
            raise InputError(f"--size must be at least 8 8, got {args.size[0]} {args.size[1]}.")
        camera = DEFAULT_CAMERA.resized(*args.size)
    config = SequenceConfig(seed=args.seed, seconds=args.seconds, fps=args.fps, tracker=args.tracker,
                            divergence_mm=args.divergence, camera=camera,
                            target_mm=None if args.target is None else tuple(args.target))
    meta = simulate_sequence(args.case, args.out, config)
    print(f"sequence {args.out}: {meta['frames']} frames at {meta['fps']:g} fps along {meta['path_length_mm']} mm "
          f"to {meta['path_end_mm']} (tracker {args.tracker}, divergence {args.divergence:g} mm)")
