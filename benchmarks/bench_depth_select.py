"""Can the depth estimator tell, per frame, which of two networks reads it better? (session 13)

    .venv/bin/python benchmarks/bench_depth_select.py --nets ctr=bronchopt/weights/depth_net.pt \
        ctrl=out/s13/run_ctrl/depth_net.pt --data ph_default=out/ct/ph_default ph_rand=out/ct/ph_rand ... \
        [--calibrate d_round=out/s13/d_round/data/p107ctn d_ring=out/s13/d_ring/data/p107ctn] \
        [--out benchmarks/results/depth_select_s13.txt]

For every frame of each dataset and each network, the log-depths of the four quarter turns (each
turned back, its image mean removed). A network's *disagreement* on a frame is the mean over pixels of
their variance across the turns: a frame unlike the network's training views tends to give turns that
disagree. Reported per dataset (mean SI against the true depth, DESIGN §6):
- each network with its four turns, and with two (0 and 180 degrees, the cost of half);
- `pick4`: per frame, the network with the lower four-turn disagreement (twice the cost);
- `pick2`: the same from two turns each (0 and 180 degrees: the cost of one network with four);
- `oracle`: per frame, the network with the lower SI (the bound of any picker);
- how often each picker takes the first network;
- with `--calibrate`: `fallback`, the first network unless its four-turn disagreement exceeds TAU, the
  largest it has on a frame of the calibration datasets (default-look validation frames of training
  phantoms), the second network there (`models.depth_net.DepthFallback`); and how often it falls back.
Phantom datasets only: this chooses nothing by itself, it says whether a picker is worth a rule.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.eval.metrics import scale_invariant_log
from bronchopt.images import resize_map, rgb_to_tensor
from bronchopt.models.depth_net import DepthNetEstimator, disagreement, load_depth_net

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TURNS = (0, 1, 2, 3)  # the quarter turns (`models.depth_net.TTA_ELEMENTS[4]`)
HALF = (0, 2)  # 0 and 180 degrees


def turn_log_depths(net, rgb: torch.Tensor) -> torch.Tensor:
    """(4, h, w): the log-depth of each quarter turn of `rgb (1, 3, H, W)`, turned back, mean removed."""
    z = DepthNetEstimator(net, elements=TURNS).element_log_depths(rgb)[:, 0]
    return z - z.mean(dim=(-2, -1), keepdim=True)


def si_of(z: torch.Tensor, d_g: np.ndarray) -> float:
    """SI of the log-depth `z (h, w)` against the true depth, at the true depth's size."""
    d_p = torch.exp(resize_map(z[None], d_g.shape))[0].numpy()
    return float(scale_invariant_log(d_p, d_g))


def views(root: Path, frames_only: bool = True):
    """(rgb (1, 3, H, W), true depth) of every frame of a dataset, and of a train-mode dataset's
    initial-pose views too unless `frames_only`."""
    ds = load_dataset(root)
    for pair in ds.pairs():
        case = ds.cases[pair.case]
        yield rgb_to_tensor(case.image(pair.frame_id))[None], case.depth(pair.frame_id)
        if ds.mode == "train" and not frames_only:
            yield rgb_to_tensor(case.init_image(pair.pair_id))[None], case.init_depth(pair.pair_id)


def calibrate(net, roots: list[Path]) -> float:
    """The largest four-turn disagreement of `net` over the frames of `roots` (the views at the true
    poses; a train-mode dataset's initial-pose views can stand against or through the wall, which no
    bronchoscope shows, and their disagreement has a long tail: up to 0.43 on p107ctn)."""
    with torch.no_grad():
        return max(float(disagreement(turn_log_depths(net, rgb)[:, None])[0]) for root in roots
                   for rgb, _ in views(root))


def rows_of(nets: dict, root: Path, tau: float | None) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    with torch.no_grad():
        for rgb, d_g in views(root):
            per = {}
            for name, net in nets.items():
                z = turn_log_depths(net, rgb)
                half = z[list(HALF)]
                per[name] = dict(si4=si_of(z.mean(0), d_g), si2=si_of(half.mean(0), d_g),
                                 u4=float(disagreement(z[:, None])[0]), u2=float(disagreement(half[:, None])[0]))
                for key, value in per[name].items():
                    out.setdefault(f"{name} {key}", []).append(value)
            a, b = list(nets)
            for picker, si, u in (("pick4", "si4", "u4"), ("pick2", "si2", "u2")):
                first = per[a][u] <= per[b][u]
                out.setdefault(picker, []).append(per[a if first else b][si])
                out.setdefault(f"{picker} takes {a}", []).append(float(first))
            out.setdefault("oracle", []).append(min(per[a]["si4"], per[b]["si4"]))
            if tau is not None:
                away = per[a]["u4"] > tau
                out.setdefault("fallback", []).append(per[b if away else a]["si4"])
                out.setdefault("fallback share", []).append(float(away))
    return {k: [float(np.mean(v)), len(v)] for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", nargs=2, required=True, metavar="NAME=FILE")
    ap.add_argument("--data", nargs="+", required=True, metavar="LABEL=FOLDER")
    ap.add_argument("--calibrate", nargs="*", default=[], metavar="LABEL=FOLDER")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "depth_select.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    nets = {k: load_depth_net(v).eval() for k, v in (s.split("=", 1) for s in args.nets)}
    a, b = list(nets)
    tau = calibrate(nets[a], [Path(s.split("=", 1)[1]) for s in args.calibrate]) if args.calibrate else None
    lines = machine_lines() + ["", "mean SI per dataset (frames); u = mean turn disagreement",
                               f"TAU (largest {a} disagreement over the frames of {' '.join(args.calibrate)}): "
                               + ("-" if tau is None else f"{tau:.5f}"), "",
                               f"| data | n | {a} 4 | {b} 4 | {a} 2 | {b} 2 | pick4 (takes {a}) | "
                               f"pick2 (takes {a}) | oracle | u4 {a} / {b} | fallback (falls back) |", "|---" * 11 + "|"]
    results = {"tau": tau}
    for label, folder in (s.split("=", 1) for s in args.data):
        r = rows_of(nets, Path(folder), tau)
        results[label] = r
        n = r["oracle"][1]
        lines.append(f"| {label} | {n} | {r[f'{a} si4'][0]:.4f} | {r[f'{b} si4'][0]:.4f} | {r[f'{a} si2'][0]:.4f} | "
                     f"{r[f'{b} si2'][0]:.4f} | {r['pick4'][0]:.4f} ({r[f'pick4 takes {a}'][0]:.0%}) | "
                     f"{r['pick2'][0]:.4f} ({r[f'pick2 takes {a}'][0]:.0%}) | {r['oracle'][0]:.4f} | "
                     f"{r[f'{a} u4'][0]:.4f} / {r[f'{b} u4'][0]:.4f} | "
                     + (f"{r['fallback'][0]:.4f} ({r['fallback share'][0]:.0%}) |" if tau is not None else "- |"))
        print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
