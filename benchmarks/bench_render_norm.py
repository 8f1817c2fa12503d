"""Why the refiner and pose training normalise depth differently (`losses/render.py`, issue 13).

    .venv/bin/python benchmarks/bench_render_norm.py

On procedural phantom 200 (`generate_phantom(200)`, `prepare_case`; never ATM_001), at 30 poses on
the centerlines of generations <= 3 looking distally, the depth `d` rendered at the true pose at 48 px
(the pose task's default `render_size`) is compared by `msssim_render_loss` under both
normalisations with

    (a) itself scaled by k = 0.5 and 2 (a relative estimate's unknown scale): the refiner's target;
    (b) the depth rendered at the pose moved 1 mm along the optical axis, 1 mm sideways, or turned
        0.1 rad: how much of each pose error the term sees (mean loss; share of poses whose loss is
        above the true pose's loss against the scaled target, i.e. how often a pose error costs more
        than a scale error).

Results go to benchmarks/results/render_norm.txt.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from bronchopt.anatomy.phantom import generate_phantom, write_phantom
from bronchopt.case import load_case, prepare_case
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.geometry.se3 import look_along, se3_exp
from bronchopt.losses.render import msssim_render_loss
from bronchopt.render.raycast import Raycaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NORMS = ("log_sigmoid", "shared_max")


def poses(case, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    branches = [b for b in case.tree.branches if b.generation <= 3 and len(b.points) >= 12]
    out = []
    for k in range(n):
        b = branches[k % len(branches)]
        i = int(rng.integers(3, len(b.points) - 6))
        p, q = b.points[i], b.points[i + 3]
        out.append(look_along(torch.tensor(p), torch.tensor(q - p), roll=float(rng.uniform(-np.pi, np.pi))).numpy())
    return out


def main() -> None:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        nifti, _ = write_phantom(generate_phantom(200), Path(tmp) / "p200.nii.gz")
        prepare_case(nifti, Path(tmp) / "p200", log=lambda *_: None)
        case = load_case(Path(tmp) / "p200")
    caster = Raycaster.from_mesh(case.mesh)
    cam = DEFAULT_CAMERA.resized(48, 48)
    Ts = poses(case, 30)
    moves = {"forward 1 mm": [0, 0, 1.0, 0, 0, 0], "sideways 1 mm": [1.0, 0, 0, 0, 0, 0],
             "turned 0.1 rad": [0, 0, 0, 0.1, 0, 0]}

    def depth(T: np.ndarray) -> torch.Tensor:
        return caster.cast(T, cam).depth.float()  # (1, H, W) mm, 0 = no surface

    def loss(a: torch.Tensor, b: torch.Tensor, norm: str) -> float:
        return float(msssim_render_loss(a, a > 0, b, b > 0, normalization=norm)[0])

    rows = {}
    for norm in NORMS:
        r: dict[str, list[float]] = {}
        for T in Ts:
            d = depth(T)
            for k in (0.5, 2.0):
                r.setdefault(f"target x{k}", []).append(loss(d, k * d, norm))
            for name, xi in moves.items():
                moved = depth(T @ se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy())
                r.setdefault(name, []).append(loss(moved, d, norm))
        rows[norm] = {k: np.asarray(v) for k, v in r.items()}
    lines = machine_lines() + ["", f"phantom 200, {len(Ts)} centerline poses (generations <= 3), depth at 48 px",
                               "1 - MS-SSIM, mean [median] over poses; 'beats x0.5': share of poses whose pose-error "
                               "loss exceeds the loss of the true pose against the 0.5-scaled target", ""]
    lines.append(f"{'comparison':<16}" + "".join(f"{n:>26}" for n in NORMS))
    for key in rows[NORMS[0]]:
        cells = []
        for n in NORMS:
            v = rows[n][key]
            cell = f"{v.mean():.4f} [{np.median(v):.4f}]"
            if not key.startswith("target"):
                cell += f" {100 * np.mean(v > rows[n]['target x0.5']):3.0f}%"
            cells.append(f"{cell:>26}")
        lines.append(f"{key:<16}" + "".join(cells))
    write_results("\n".join(lines) + "\n", REPO / "benchmarks" / "results" / "render_norm.txt")


if __name__ == "__main__":
    main()
