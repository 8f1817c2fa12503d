"""The evidence gate scaled to the case's anatomy (issue 9, session 15), simulated exactly from one
ungated run per set (BENCHMARKS.md "Session 15: an evidence gate scaled to the case's own anatomy").

    .venv/bin/python benchmarks/bench_case_gate.py --method bronchopt \
        --pool default=out/s15/sel/SET/ung:SET,SET... [--pool rand=...] [--output FILE]
    .venv/bin/python benchmarks/bench_case_gate.py --method bronchopt --key fit --absolute-only \
        --pool default=out/s16/sel/SET/bsu:SET,SET... [--look-gate 0.01:0.03]

`--key fit` (session 16): the gates judge the depth fit of the ungated pose (`Verifier.depth_fit`,
re-scored here from the results' `poses/<case>.txt` with the method's own verifier and estimator),
not the `score` column, which with the shading term on is the sum the candidates were ranked by.
It also re-scores each pose's shading term (`Verifier.gate_terms`), so that `--look-gate LOOSE:SMAX`
(session 17) can simulate the gate that knows the look (`VerifierConfig.look_max_score`,
`look_max_shading`): a pair moves where its fit is at most 0.005, or at most LOOSE with a shading term
of at most SMAX.

With one round and one final decision, a gated run's pose is the ungated run's where that pose's
verifier score (the `score` column of `pairs.csv`) is at most the gate, and `T_init` elsewhere. So
each candidate gate is applied to the ungated rows, with no second registration: absolute gates, and
the case's gate `max(0.005, m * Q90)` of `register/gate.py`, whose Q90 is computed here per case with
the method's own verifier and depth estimator (the same code the methods run on a case's first
frame). Phantoms only: never ATM_001 or the held-out looks.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from bronchopt.dataset.reader import load_dataset
from bronchopt.eval.metrics import precise, worse_than_initial
from bronchopt.register.verify import VerifierConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LEVELS = ("easy", "medium", "hard")
ABSOLUTE = (0.005, 0.0075, 0.01, 0.015, 0.02)
FACTORS = (1.0, 1.5, 2.0)


def method_for(name: str, factor: float | None = 1.0):
    """The shipped `bronchopt` or `diffrend-best` with the case's gate at `factor` (the verifier and
    depth source the calibration uses; None: the shipped verifier as it is)."""
    from dataclasses import replace

    if name == "bronchopt":
        from bronchopt.register.pipeline import VARIANTS, PipelineConfig, shipped_pipeline

        shipped = PipelineConfig().verifier
        return shipped_pipeline(**VARIANTS["bronchopt"], verifier=replace(shipped, case_gate=factor))
    from bronchopt.register.diffrend import VARIANTS, DiffRendMethod

    args = dict(VARIANTS["diffrend-best"])
    shipped = args.pop("verifier", VerifierConfig())
    return DiffRendMethod(**args, verifier=replace(shipped, case_gate=factor))


def case_q90(method_name: str, datasets: list[Path]) -> dict[str, tuple[float, int]]:
    """Case name -> (Q90 of its calibration views' true-pose scores, views with evidence), for every
    case of the datasets (a name is one mesh: the sets of a group copy the same cases)."""
    method = method_for(method_name)
    out: dict[str, tuple[float, int]] = {}
    for root in datasets:
        ds = load_dataset(root)
        for name, case in ds.cases.items():
            key = name
            if key in out:
                continue
            anatomy = case.anatomy()
            parts, _ = method.parts_for(anatomy)
            parts.calibrate_gate(anatomy, method.depth, case.camera)
            s = parts.gate_scores[np.isfinite(parts.gate_scores)]
            q = float(np.quantile(s, parts.verifier.config.case_gate_quantile)) if len(s) else float("nan")
            out[key] = (q, len(s))
            print(f"  case {key}: Q90 {q:.5f} over {len(s)} views; gate at m=1.5: "
                  f"{max(0.005, 1.5 * q):.5f}", flush=True)
    return out


def rows_of(res_dir: Path, q90: dict) -> list[dict]:
    """The ungated rows of one set, each with its case's Q90 (NaN when not calibrated)."""
    with open(res_dir / "pairs.csv") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["q90"] = q90.get(r["case"], (float("nan"), 0))[0]
    return rows


def ungated_pairs(rows: list[dict], res_dir: Path, dataset: Path, method):
    """Per row of the run `res_dir` on `dataset`: `(row, pair, case, parts, evidence, pose)`, with the
    method's own case parts, the evidence of its depth estimate of the frame, and the pose (4, 4) the
    run wrote for the pair (`poses/<case>.txt`)."""
    import torch

    from bronchopt.geometry.tum import read_tum
    from bronchopt.register.base import Frame

    ds = load_dataset(dataset)
    pairs = {(p.case, p.pair_id): p for p in ds.pairs()}
    poses = {}
    for name in ds.cases:
        ids, T = read_tum(res_dir / "poses" / f"{name}.txt")
        poses[name] = {int(i): T[k].numpy() for k, i in enumerate(ids)}
    for r in rows:
        pair = pairs[(r["case"], int(r["pair_id"]))]
        case = ds.cases[pair.case]
        parts, _ = method.parts_for(case.anatomy())
        frame = Frame(case=case.name, frame_id=pair.frame_id, rgb=case.image(pair.frame_id))
        with torch.inference_mode():
            evidence = parts.verifier.evidence(method.depth(frame, case.camera), pair.T_init, frame)
        yield r, pair, case, parts, evidence, np.array(poses[pair.case][pair.pair_id])


def add_fits(rows: list[dict], res_dir: Path, dataset: Path, method) -> None:
    """Each row's `fit` and `shading`: the depth fit and the unweighted shading term
    (`Verifier.gate_terms`) of the pose the run wrote for its pair (`poses/<case>.txt`), with the
    method's own verifier and depth estimate of the frame."""
    for r, _, case, parts, evidence, pose in ungated_pairs(rows, res_dir, dataset, method):
        r["fit"], r["shading"] = parts.verifier.gate_terms(pose, evidence, case.camera)


def outcome(rows: list[dict], gate, key: str = "score") -> dict[str, np.ndarray]:
    """Per row: final errors under `gate(row) -> threshold` (the ungated pose where its `key`, the
    score or the depth fit, is at most the threshold, `T_init` elsewhere)."""
    t = np.array([float(r["trans_err_mm"]) for r in rows])
    a = np.array([float(r["rot_err_rad"]) for r in rows])
    t0 = np.array([float(r["init_trans_err_mm"]) for r in rows])
    a0 = np.array([float(r["init_rot_err_rad"]) for r in rows])
    s = np.array([float(r[key]) for r in rows])
    th = np.array([gate(r) for r in rows])
    move = np.isfinite(s) & (s <= th)
    t, a = np.where(move, t, t0), np.where(move, a, a0)
    return {"t": t, "a": a, "worse": worse_than_initial(t, a, t0, a0), "precise": precise(t, a), "move": move,
            "level": np.array([r["level"] for r in rows])}


def cells(o: dict) -> str:
    worst = max(100 * o["worse"][o["level"] == lv].mean() for lv in LEVELS if (o["level"] == lv).any())
    return (f"{o['t'].mean():.4f} / {o['a'].mean():.5f} | {100 * o['worse'].mean():.2f} ({worst:.1f}) | "
            f"{100 * o['precise'].mean():.1f} | {100 * (1 - o['move'].mean()):.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("bronchopt", "diffrend-best"), default="bronchopt")
    parser.add_argument("--pool", action="append", default=[],
                        help="NAME=RESULTS_PATTERN:SET,SET,...  (RESULTS_PATTERN with SET in it; datasets out/ct/SET)")
    parser.add_argument("--data", type=Path, default=REPO / "out" / "ct")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--key", choices=("score", "fit"), default="score",
                        help="what the gate judges: the score column, or the depth fit re-scored from the poses")
    parser.add_argument("--absolute-only", action="store_true", help="only the absolute gates (no case calibration)")
    parser.add_argument("--look-gate", action="append", default=[], metavar="LOOSE:SMAX",
                        help="also the gate that knows the look (needs --key fit): fit <= 0.005, or <= LOOSE "
                             "where the shading term is <= SMAX")
    args = parser.parse_args()
    pools = {}
    for spec in args.pool:
        name, rest = spec.split("=", 1)
        pattern, sets = rest.rsplit(":", 1)
        pools[name] = [(s, Path(pattern.replace("SET", s)), args.data / s) for s in sets.split(",")]
    datasets = sorted({d for pool in pools.values() for _, _, d in pool})
    q90 = {}
    if not args.absolute_only:
        print(f"calibrating the cases of {len(datasets)} sets ({args.method})", flush=True)
        q90 = case_q90(args.method, datasets)
    gates = [(f"absolute {t:g}" + (" (shipped)" if t == 0.005 else ""), lambda r, t=t: t) for t in ABSOLUTE]
    for spec in args.look_gate:
        if args.key != "fit":
            parser.error("--look-gate needs --key fit")
        loose, smax = (float(x) for x in spec.split(":"))
        gates.append((f"look {loose:g} where shading <= {smax:g}",
                      lambda r, loose=loose, smax=smax: loose if r["shading"] <= smax else 0.005))
    if not args.absolute_only:
        gates += [(f"case max(0.005, {m:g} Q90)", lambda r, m=m: max(0.005, m * r["q90"])) for m in FACTORS]
    lines = [f"# bench_case_gate.py --method {args.method} --key {args.key}", *machine_lines(), ""]
    lines += [f"case {k}: Q90 {q:.5f} ({n} views)" for k, (q, n) in sorted(q90.items())]
    for name, pool in pools.items():
        rows_by_set = {s: rows_of(res, q90) for s, res, _ in pool}
        if args.key == "fit":
            method = method_for(args.method, None)
            for s, res, data in pool:
                add_fits(rows_by_set[s], res, data, method)
                print(f"  {s}: fits done", flush=True)
        groups = {}
        for s, rows in rows_by_set.items():
            groups.setdefault(s.split("_")[0], []).extend(rows)
        everything = [r for rows in rows_by_set.values() for r in rows]
        lines += ["", f"## pool {name}: {len(everything)} pairs, {len(pool)} sets",
                  "", "| gate | group | trans mm / rot rad | worse % (worst level) | precise % | kept T_init % |",
                  "|---|---|---|---|---|---|"]
        for label, gate in gates:
            lines.append(f"| {label} | all | {cells(outcome(everything, gate, args.key))} |")
            for g, rows in sorted(groups.items()):
                lines.append(f"| | {g} | {cells(outcome(rows, gate, args.key))} |")
    text = "\n".join(lines)
    print(text)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
