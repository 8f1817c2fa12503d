"""The polish (`register/polish.py`, issue 9, sessions 18-19), simulated from one ungated run per set.

    .venv/bin/python benchmarks/bench_polish.py --pool default=out/s18/sel/SET/bsu:SET,SET... \
        [--pool rand=...] [--polish '{"steps": 6}'] [--output FILE] [--rows FILE.json]

`bronchopt` has one round and one final decision. With the polish on, its pose is the ungated run's
best pose polished on the verifier's score, where both that pose and the polished one pass the
shipped evidence gates (the depth fit at most `max_score`, or at most `look_max_score` with a
shading term at most `look_max_shading`), and `T_init` elsewhere. The ungated run is
`evaluate --method candidates:bronchopt` with `BRONCHOPT_MAX_SCORE=inf BRONCHOPT_PIPELINE='{"polish":
null}'` (its `poses/<case>.txt`): the polish, which now ships, off there. Without the polish (row `no polish`,
session 17's method) it is the ungated pose where that pose passes the gates. Both are computed here
with the shipped verifier, depth estimator and `polish` (with `--polish`'s settings), so no second
registration is needed. A real run checks the simulation: it matched on all 120 pairs in session 18
and on 29 of 30 in session 19, where a near tie between two moves went the other way (BENCHMARKS.md
"Session 18", "Session 19"). Phantoms only: never ATM_001 or the held-out looks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_case_gate import method_for, rows_of, ungated_pairs  # noqa: E402
from common import machine_lines  # noqa: E402

from bronchopt.eval.metrics import precise, worse_than_initial  # noqa: E402

LEVELS = ("easy", "medium", "hard")


def simulate(res_dir: Path, dataset: Path, method, config) -> list[dict]:
    """Per pair of the ungated run `res_dir` on `dataset`: the initial, ungated and polished errors,
    and the gates' terms (depth fit, shading) of the ungated and the polished pose."""
    import torch

    from bronchopt.geometry.se3 import rotation_angle, translation_distance
    from bronchopt.register.polish import polish

    out = []
    for r, pair, case, parts, evidence, P0 in ungated_pairs(rows_of(res_dir, {}), res_dir, dataset, method):
        row = {"case": r["case"], "pair_id": int(r["pair_id"]), "level": r["level"],
               "t0": float(r["init_trans_err_mm"]), "a0": float(r["init_rot_err_rad"]),
               "t": float(r["trans_err_mm"]), "a": float(r["rot_err_rad"])}
        row["fit"], row["sh"] = parts.verifier.gate_terms(P0, evidence, case.camera)
        if np.allclose(P0, pair.T_init, rtol=0.0, atol=1e-6):  # the run kept T_init: no polish (TUM rounds)
            P = P0
        else:
            with torch.inference_mode():
                P, _ = polish(parts.verifier, P0, float("nan"), evidence, case.camera, config)
        T_true = torch.from_numpy(np.array(case.poses[pair.frame_id]))[None]
        Pt = torch.from_numpy(P)[None]
        row["tp"] = float(translation_distance(Pt, T_true)[0])
        row["ap"] = float(rotation_angle(Pt[:, :3, :3], T_true[:, :3, :3])[0])
        row["fitp"], row["shp"] = parts.verifier.gate_terms(P, evidence, case.camera)
        out.append(row)
    return out


def outcomes(rows: list[dict], verifier) -> dict[str, dict[str, np.ndarray]]:
    """Final errors per pair, without (`no polish`) and with the polish, under the evidence gates of
    `verifier` (the shipped `VerifierConfig`)."""
    g = {k: np.array([r[k] for r in rows], dtype=float) for k in ("t0", "a0", "t", "a", "fit", "sh", "tp", "ap",
                                                                    "fitp", "shp")}
    moved = verifier.passes_gates(g["fit"], g["sh"])
    res = {}
    for name, t, a, move in (("no polish", g["t"], g["a"], moved),
                             ("polish", g["tp"], g["ap"], moved & verifier.passes_gates(g["fitp"], g["shp"]))):
        T, A = np.where(move, t, g["t0"]), np.where(move, a, g["a0"])
        res[name] = {"t": T, "a": A, "worse": worse_than_initial(T, A, g["t0"], g["a0"]),
                     "precise": precise(T, A), "kept": ~move}
    return res


def line(label: str, o: dict, m: np.ndarray) -> str:
    return (f"{label:<22} {m.sum():>5}  {o['t'][m].mean():.4f} / {o['a'][m].mean():.5f} / "
            f"worse {100 * o['worse'][m].mean():.2f} % / precise {100 * o['precise'][m].mean():.1f} % / "
            f"kept {100 * o['kept'][m].mean():.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pool", action="append", required=True,
                    help="NAME=RESULTS_PATTERN:SET,SET... (SET in the pattern is replaced; datasets in out/ct/SET)")
    ap.add_argument("--polish", default="{}", help="JSON PolishConfig fields (default: its defaults)")
    ap.add_argument("--datasets", type=Path, default=Path("out/ct"))
    ap.add_argument("--output", type=Path)
    ap.add_argument("--rows", type=Path, help="also write every pair's row (JSON)")
    ap.add_argument("--wait", action="store_true", help="wait for each set's run to finish (its summary.json)")
    args = ap.parse_args()
    from dataclasses import asdict

    from bronchopt.register.polish import PolishConfig

    config = PolishConfig(**json.loads(args.polish))
    method = method_for("bronchopt", None)
    v = method.config.verifier
    gate = {"max_score": v.max_score, "look_max_score": v.look_max_score, "look_max_shading": v.look_max_shading}
    lines = machine_lines() + [f"polish: {asdict(config)}; gates: {gate}"]
    all_rows = {}
    for spec in args.pool:
        name, _, rest = spec.partition("=")
        pattern, _, sets = rest.rpartition(":")
        rows = []
        for s in sets.split(","):
            while args.wait and not (Path(pattern.replace("SET", s)) / "summary.json").is_file():
                time.sleep(10)
            part = simulate(Path(pattern.replace("SET", s)), args.datasets / s, method, config)
            for r in part:
                r["set"] = s
            rows += part
            print(f"  {name} {s}: {len(part)} pairs", flush=True)
        all_rows[name] = rows
        res = outcomes(rows, v)
        group = np.array([r["set"].split("_")[0] for r in rows])
        level = np.array([r["level"] for r in rows])
        every = np.ones(len(rows), dtype=bool)
        lines.append(f"pool {name} ({len(rows)} pairs; trans mm / rot rad):")
        for method_name, o in res.items():
            lines.append(line(f" {method_name}, all", o, every))
            for gname in sorted(set(group)):
                lines.append(line(f"   {gname}", o, group == gname))
            for lv in LEVELS:
                if (level == lv).any():
                    lines.append(line(f"   {lv}", o, level == lv))
    text = "\n".join(lines)
    print(text)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    if args.rows:
        args.rows.write_text(json.dumps(all_rows))


if __name__ == "__main__":
    main()
