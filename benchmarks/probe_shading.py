"""Does the verifier's shading term separate the true pose from turned and shifted ones? (issue 9,
session 16; phantoms only)

    .venv/bin/python benchmarks/probe_shading.py --bench out/ct/ph_default [--pairs 30]

Per pair (spread over the levels): the true pose and 42 confusers made from it (rolls and tilts of
±0.05-0.4 rad about the camera axes, shifts of ±0.5-2 mm along them), scored with the shipped depth
estimate of the frame by: the depth + SDF score alone; the shading term alone under three light models
(plain `cos / r^2`; softened falloff; softened falloff and vignetting, the training look's); and depth +
w × shading. Printed: the share of pairs whose true pose scores lowest of all, and the share of
(pair, confuser) comparisons the truth wins per family (the ±0.05 rad and ±0.5 mm ones left out of the
families) and against each roll. Raw lines go to benchmarks/results/probe_shading.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.geometry.se3 import right_perturb
from bronchopt.register.base import Frame
from bronchopt.register.diffrend import DiffRendMethod, VARIANTS
from bronchopt.register.verify import Evidence, Verifier, VerifierConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, write_results  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODELS = {  # label -> (falloff softening mm, vignetting)
    "cos/r^2": (0.0, 0.0),
    "+ falloff": (2.0, 0.0),
    "+ falloff + vignetting (shipped)": (VerifierConfig().shading_falloff_mm, VerifierConfig().shading_vignetting),
}


def confusers() -> tuple[list[str], torch.Tensor]:
    names, xi = [], []
    for a in (0.05, 0.1, 0.2, 0.4):
        for s in (1, -1):
            for axis, label in ((5, "roll"), (3, "tiltx"), (4, "tilty")):
                v = [0.0] * 6
                v[axis] = s * a
                names.append(f"{label}{s * a:+.2f}")
                xi.append(v)
    for d in (0.5, 1.0, 2.0):
        for s in (1, -1):
            for axis, label in ((0, "x"), (1, "y"), (2, "z")):
                v = [0.0] * 6
                v[axis] = s * d
                names.append(f"{label}{s * d:+.1f}")
                xi.append(v)
    return names, torch.tensor(xi, dtype=torch.float64)


def family(name: str) -> str | None:
    if "0.05" in name or "0.5" in name:
        return None
    return "roll" if name.startswith("roll") else "tilt" if name.startswith("tilt") else "z" if name[0] == "z" else "xy"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "probe_shading.txt")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.bench)
    pairs = [p for level in ("easy", "medium", "hard")
             for p in spread_evenly([q for q in ds.pairs() if q.level == level], args.pairs // 3)]
    method = DiffRendMethod(**{**VARIANTS["diffrend-best"], "verifier": VerifierConfig()})
    names, xi = confusers()
    rows = []
    for pair in pairs:
        case = ds.cases[pair.case]
        T_gt = torch.from_numpy(np.asarray(case.poses[pair.frame_id], dtype=np.float64))
        frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
        parts, _ = method.parts_for(case.anatomy())
        evidence = Evidence(method.depth(frame, case.camera), T_gt.numpy(), frame.rgb)  # centred on the truth
        T = torch.cat([T_gt[None], right_perturb(T_gt[None].expand(len(xi), 4, 4), xi)]).numpy()
        base = parts.verifier.score(T, evidence, case.camera)
        row = {"depth + SDF": base}
        for label, (eps, vig) in MODELS.items():
            v = Verifier(parts.verifier.scene, parts.refiner.config,
                         VerifierConfig(shading=1.0, shading_falloff_mm=eps, shading_vignetting=vig))
            row[f"shading {label}"] = v.score(T, evidence, case.camera) - base
        rows.append(row)
    lines = [f"# probe_shading.py --bench {args.bench} --pairs {args.pairs}", *machine_lines(), ""]

    def report(label, fn):
        wins, fam = [], {}
        for row in rows:
            s = fn(row)
            wins.append(bool(np.all(s[0] < s[1:])))
            for j, name in enumerate(names):
                if family(name):
                    fam.setdefault(family(name), []).append(s[0] < s[1 + j])
                if name.startswith("roll+"):
                    fam.setdefault(name, []).append(s[0] < s[1 + j])
        lines.append(f"{label:48s} truth first {100 * np.mean(wins):5.1f} % | "
                     + " ".join(f"{k} {100 * np.mean(v):3.0f}" for k, v in fam.items()))

    report("depth + SDF", lambda r: r["depth + SDF"])
    for label in MODELS:
        report(f"shading {label} alone", lambda r, k=f"shading {label}": r[k])
    for w in (0.1, 0.3, 1.0):
        report(f"depth + {w} shading (shipped model)",
               lambda r, w=w: r["depth + SDF"] + w * r["shading + falloff + vignetting (shipped)"])
    write_results("\n".join(lines) + "\n", args.output)


if __name__ == "__main__":
    main()
