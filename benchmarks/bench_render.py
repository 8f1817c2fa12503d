"""Rendering speed on a prepared airway case: Embree depth, a process pool, differentiable depth, RGB.

    .venv/bin/python benchmarks/bench_render.py [--case out/cases/ATM_001] [--poses 60]

(a) Embree depth at 200x200 in one process (target <= 6 ms per map), broken down into ray generation,
    the Embree call and post-processing; the improvements tried, each measured beside what it
    replaces: normals gathered with np.take (adopted), Embree's non-robust traversal (opt-in
    `Raycaster(robust=False)`, with a count of the rays that leak through edges over all poses),
    rays in tiles and a primID-only query (no gain, not adopted);
(b) throughput of a 2-process pool against a 1-process pool (maps/s);
(c) differentiable depth at 128x128, Embree cast + torch re-intersection + backward of a scalar loss
    (target <= 10 ms), and the re-intersection alone with the triangle ids reused;
(d) RGB shading at 200x200: the per-vertex `Shader` used everywhere, and the exact per-pixel `shade`.

Poses are spread evenly over the ground-truth poses of the benchmark sampler (every 5 mm along every
centerline, optical axis distal, camera at least 0.5 mm inside the wall by the SDF). Every figure is
the median over the poses. The table is printed and written to benchmarks/results/render.txt with the
date, the machine and the command. The machine may be shared: the load average is recorded with it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.case import load_case, prepare_case
from bronchopt.dataset.sampling import SamplingConfig, centerline_poses, spread_evenly
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import se3_exp
from bronchopt.render.appearance import Shader, shade
from bronchopt.render.diff import DepthRenderer
from bronchopt.render.raycast import Raycaster, _rays_cam_numpy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, median_ms, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ATM = REPO.parent / "shared" / "data" / "airways" / "ATM_001_0000.nii.gz"
ATM_SPACING = (0.5, 0.8203125, 0.8203125)
TARGET_DEPTH_MS = 6.0
TARGET_DIFF_MS = 10.0






def tile_order(camera: Camera, tile: int) -> np.ndarray:
    """Pixel permutation visiting the image in `tile x tile` blocks (row-major inside each block)."""
    v, u = np.meshgrid(np.arange(camera.height), np.arange(camera.width), indexing="ij")
    blocks_per_row = -(-camera.width // tile)
    key = ((v // tile) * blocks_per_row + (u // tile)) * tile * tile + (v % tile) * tile + (u % tile)
    return np.argsort(key.ravel(), kind="stable")


# --- (b) process pool: one scene per worker, built from the pickled Raycaster ----------------------

_WORKER: Raycaster | None = None


def _init_worker(raycaster: Raycaster, threads: int) -> None:
    global _WORKER
    torch.set_num_threads(threads)
    _WORKER = raycaster  # unpickling rebuilt the Embree scene in this process


def _depth_map(T: np.ndarray) -> np.ndarray:
    return _WORKER.cast(T, DEFAULT_CAMERA).depth[0].numpy()


def pool_maps_per_s(raycaster: Raycaster, poses: list[np.ndarray], processes: int, threads: int) -> float:
    ctx = mp.get_context("spawn")  # as a user's script on any OS would; startup is not timed
    with ctx.Pool(processes, initializer=_init_worker, initargs=(raycaster, threads)) as pool:
        pool.map(_depth_map, poses[: 2 * processes], chunksize=1)  # all workers up and warm
        t0 = time.perf_counter()
        maps = pool.map(_depth_map, poses, chunksize=4)
        elapsed = time.perf_counter() - t0
    assert len(maps) == len(poses) and maps[0].shape == (DEFAULT_CAMERA.height, DEFAULT_CAMERA.width)
    return len(poses) / elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", type=Path, default=REPO / "out" / "cases" / "ATM_001",
                        help="prepared case folder (default out/cases/ATM_001; prepared from ../shared if missing)")
    parser.add_argument("--poses", type=int, default=60, help="poses along the centerlines (default 60, at least 50)")
    parser.add_argument("--pool-maps", type=int, default=240, help="depth maps per pool measurement (default 240)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    parser.add_argument("--no-leak-check", dest="leak_check", action="store_false",
                        help="skip comparing robust and non-robust Embree traversal over all poses (~15 s)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "render.txt")
    args = parser.parse_args(argv)
    if args.poses < 50:
        parser.error("--poses must be at least 50")
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        case_dir = args.case
        if not (case_dir / "case.json").is_file():
            if not ATM.is_file():
                print(f"no prepared case at {case_dir} and no {ATM} to prepare one from", file=sys.stderr)
                return 2
            case_dir = Path(tmp) / "ATM_001"
            print(f"{args.case} is not a prepared case; preparing {ATM.name} into {case_dir} ...", flush=True)
            prepare_case(ATM, case_dir, spacing=ATM_SPACING, log=lambda _: None)
        rows, notes = run(case_dir, args)

    lines = machine_lines() + [f"case:     {case_dir if case_dir == args.case else 'ATM_001 prepared in a temp dir'}"]
    lines += notes + [""]
    width = max(len(r[0]) for r in rows)
    lines.append(f"{'measure':<{width}}  {'value':>10}  {'unit':<7}  target")
    lines.append("-" * (width + 40))
    for name, value, unit, target in rows:
        lines.append(f"{name:<{width}}  {value:>10.2f}  {unit:<7}  {target}")
    text = "\n".join(lines) + "\n"
    write_results(text, args.out)
    return 0


class Table:
    """Rows of (measure, value, unit, target note), each value a median over the poses."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, float, str, str]] = []

    def add(self, name: str, value: float, unit: str = "ms", target: float | None = None, note: str = "") -> float:
        if target is not None:
            note = f"<= {target:g} ({'met' if value <= target else 'MISSED'})"
        self.rows.append((name, value, unit, note))
        return value

    def time(self, name: str, fn, n: int, target: float | None = None, unit: str = "ms") -> float:
        """Median ms of `fn(i)` over pose indices `0..n-1`, each run 3 times."""
        return self.add(name, median_ms(fn, list(range(n)), repeat=3), unit, target)


def run(case_dir: Path, args) -> tuple[list[tuple[str, float, str, str]], list[str]]:
    case = load_case(case_dir)
    t0 = time.perf_counter()
    raycaster = Raycaster.from_mesh(case.mesh)
    build_ms = 1e3 * (time.perf_counter() - t0)
    fast = Raycaster.from_mesh(case.mesh, robust=False)
    sampling = SamplingConfig()
    samples = centerline_poses(case.tree, sampling, np.random.default_rng(0))
    # As the dataset sampler does: a camera needs clearance from the wall (in thin distal branches
    # the smoothed mesh can lie inside the SDF's zero level, leaving the camera outside the mesh).
    centres = np.stack([s.T_world_cam[:3, 3] for s in samples])
    inside = case.sdf.sample(centres) <= -sampling.min_wall_clearance_mm
    all_poses = [s.T_world_cam for s, ok in zip(samples, inside) if ok]
    poses = spread_evenly(all_poses, args.poses)
    n = len(poses)
    cam200, cam128 = DEFAULT_CAMERA, DEFAULT_CAMERA.resized(128, 128)
    H, W = cam200.height, cam200.width
    notes = [
        f"mesh:     {raycaster.num_faces} faces; Embree scene built in {build_ms:.0f} ms",
        f"poses:    {n} spread over the {len(all_poses)} benchmark poses (every 5 mm on every centerline, "
        f"SDF <= -{sampling.min_wall_clearance_mm} mm; {len(samples) - len(all_poses)} without that clearance "
        "dropped)",
    ]
    table = Table()

    # (a) depth at 200x200, and its parts replayed step by step as Raycaster.cast does them.
    rays = _rays_cam_numpy(cam200)

    def generate(i):
        R = poses[i][None, :3, :3].astype(np.float32)
        dirs = np.matmul(rays[None], R.transpose(0, 2, 1)).reshape(-1, 3)
        origins = np.repeat(poses[i][None, :3, 3].astype(np.float32), H * W, axis=0)
        return origins, dirs

    rays_in = [generate(i) for i in range(n)]
    outs = [raycaster._scene.run(o, d, output=1) for o, d in rays_in]

    def postprocess(i, gather):
        tri_id = outs[i]["primID"].astype(np.int64)
        t = outs[i]["tfar"].copy()
        t[tri_id == -1] = 0.0
        normals = gather(raycaster._normals_pad, tri_id).reshape(1, H, W, 3)
        depth, ids = torch.from_numpy(t.reshape(1, H, W)), torch.from_numpy(tri_id.reshape(1, H, W))
        return depth, ids, torch.from_numpy(normals)

    hit_fraction = float(np.mean([(out["primID"] >= 0).mean() for out in outs]))
    notes.append(f"hits:     {100 * hit_fraction:.2f} % of the 200x200 rays hit the wall")
    depth_ms = table.time("(a) Embree depth 200x200, Raycaster.cast", lambda i: raycaster.cast(poses[i], cam200), n,
                          target=TARGET_DEPTH_MS, unit="ms/map")
    table.time("    ray generation (R @ rays, origins)", generate, n)
    table.time("    EmbreeScene.run(output=1), robust", lambda i: raycaster._scene.run(*rays_in[i], output=1), n)
    take, fancy = (lambda a, k: np.take(a, k, axis=0)), (lambda a, k: a[k])
    table.time("    post-processing, np.take normals (now)", lambda i: postprocess(i, take), n)
    table.time("    post-processing, fancy-index normals (before)", lambda i: postprocess(i, fancy), n)
    table.time("    Raycaster.cast, robust=False", lambda i: fast.cast(poses[i], cam200), n, target=TARGET_DEPTH_MS,
               unit="ms/map")
    table.time("    EmbreeScene.run(output=1), robust=False", lambda i: fast._scene.run(*rays_in[i], output=1), n)
    # Variants of the Embree call that were tried and not adopted (no gain), and the binding's own
    # per-ray cost (a Cython loop over single-ray rtcIntersect1 calls) on a 1-triangle scene.
    tiles = tile_order(cam200, 8)
    tiled = [(o[tiles], d[tiles]) for o, d in rays_in]
    one_triangle = Raycaster(np.eye(3), np.array([[0, 1, 2]]))
    origins0 = np.zeros((H * W, 3), np.float32)
    away = np.tile(np.float32([[-1.0, -1.0, -1.0]]), (H * W, 1))
    table.time("    variant: rays in 8x8 tiles, robust", lambda i: raycaster._scene.run(*tiled[i], output=1), n)
    table.time("    variant: primID only (query INTERSECT), robust", lambda i: raycaster._scene.run(*rays_in[i]), n)
    table.time("    floor: same call, 1-triangle scene, all miss",
               lambda _: one_triangle._scene.run(origins0, away, output=1), 20)
    if args.leak_check:
        changed = leaked = 0
        for T in all_poses:
            a, b = raycaster.cast(T, cam200), fast.cast(T, cam200)
            changed += int((a.tri_id != b.tri_id).sum())
            leaked += int(((a.depth - b.depth).abs() > 1e-3 * a.depth).sum())
        notes.append(
            f"robust:   robust=False vs robust on all {len(all_poses)} poses "
            f"({len(all_poses) * H * W / 1e6:.1f} M rays): "
            f"{changed} rays hit another triangle, {leaked} of them at another depth (leaks through an edge)"
        )

    # (b) throughput of depth maps through a process pool.
    pool_poses = [poses[i % n] for i in range(args.pool_maps)]
    # Other jobs on a shared machine take cores from the pool; the load says how many were busy.
    notes.append(f"pool:     {args.pool_maps} maps per pool, chunks of 4, 'spawn' workers; load average "
                 f"{os.getloadavg()[0]:.2f} just before (b)")
    one = table.add("(b) pool of 1 process, 200x200 depth", pool_maps_per_s(raycaster, pool_poses, 1, args.threads),
                    "maps/s")
    two = pool_maps_per_s(raycaster, pool_poses, 2, args.threads)
    table.add("    pool of 2 processes", two, "maps/s", note=f"speed-up x{two / one:.2f}")
    table.add("    in-process serial (1000 / (a))", 1e3 / depth_ms, "maps/s")

    # (c) differentiable depth at 128x128, float32, loss = mean depth.
    renderer = DepthRenderer(raycaster)
    poses32 = [torch.as_tensor(T, dtype=torch.float32) for T in poses]
    tri_ids = [raycaster.cast(T, cam128).tri_id for T in poses32]

    def forward_backward(i, reuse_ids=False):
        xi = torch.zeros(6, requires_grad=True)
        T = poses32[i] @ se3_exp(xi)
        result = renderer.reintersect(T, cam128, tri_ids[i]) if reuse_ids else renderer(T, cam128)
        result.depth.mean().backward()
        return xi.grad

    def reintersect_no_grad(i):
        with torch.no_grad():
            return renderer.reintersect(poses32[i], cam128, tri_ids[i])

    table.time("(c) diff depth 128x128: cast + reintersect + backward", forward_backward, n, target=TARGET_DIFF_MS)
    table.time("    Embree cast alone, 128x128", lambda i: raycaster.cast(poses32[i], cam128), n)
    table.time("    reintersect + backward, tri ids reused", lambda i: forward_backward(i, reuse_ids=True), n)
    table.time("    reintersect forward only, no grad", reintersect_no_grad, n)

    # (d) RGB.
    hits = [raycaster.cast(T, cam200) for T in poses]
    shader = Shader(raycaster)
    table.time("(d) RGB Shader 200x200 (per-vertex texture, smooth normals)", lambda i: shader(hits[i], poses[i], cam200), n)
    table.time("    exact per-pixel shade 200x200 (reference)", lambda i: shade(hits[i], poses[i], cam200), n)
    table.time("    cast + Shader 200x200", lambda i: shader(raycaster.cast(poses[i], cam200), poses[i], cam200), n)
    return table.rows, notes


if __name__ == "__main__":
    sys.exit(main())
