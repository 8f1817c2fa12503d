"""Tracking, sessions 2 and 3 (issue 10): what each part of the track loop buys, on phantom sequences only.

    .venv/bin/python benchmarks/bench_track_prior.py --work out/track_prior [--variants NAME ...]
        [--sequences ph100:1:15 ph100:7:15 phantom0:0:10 ph100:5:30 phantom0:5:30:3] [--cases-root out]

Each sequence `CASE:SEED:FPS[:DIVERGENCE_MM]` (10 s; `CASE` a prepared phantom under `--cases-root`:
session 2 used ph100 = `bronchopt phantom --seed 100` and the demo's phantom0, both prepared with defaults) is simulated once
into `--work` and reused. Each variant (`VARIANTS`: a `TrackingConfig` override, or a method) is tracked
on every sequence with the default method on one torch thread, and the rows give ATE RMSE / mean, max,
mean rotation error, in-lumen and branch rates, the share of frames worse than the tracker's own pose
(by more than 0.1 mm), accepted share and frames/s, with the per-stage ms (frames/s only compare within
one run: the machine is shared). The corrected poses go to `--work/<sequence>__<variant>.npy`. ATM_001 is
never used here.
Raw results: benchmarks/results/track_prior.txt.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_lines, stage_ms, write_results  # noqa: E402

from bronchopt.eval.metrics import translation_error_mm  # noqa: E402
from bronchopt.eval.sequence_metrics import trajectory_metrics  # noqa: E402
from bronchopt.register.base import make_method  # noqa: E402
from bronchopt.register.tracking import DEFAULT_METHOD, TrackingConfig, track_frames, track_refiner  # noqa: E402
from bronchopt.sequence.io import read_sequence  # noqa: E402
from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence  # noqa: E402


def _refiner(**overrides):
    """A `track_refiner` variant (RefinerConfig overrides) as a method factory."""
    def factory():
        return track_refiner(**overrides)
    factory.__name__ = "track-refiner " + " ".join(f"{k}={v}" for k, v in overrides.items())
    return factory


SESSION3 = {"lumen_carry": True, "tracker_pull": 0.0, "rotation_gate": None}
"""The session-3 defaults of the session-4 settings: every variant measured before session 4 changed
the defaults keeps them, so that its row reproduces."""

SESSION2 = {"rotation_mean": None, "axial_gate": None, **SESSION3}
"""The session-2 defaults of the session-3 settings: every variant measured before session 3 changed
the defaults keeps them, so that its row reproduces."""


def _s2(**overrides) -> dict:
    return {**SESSION2, **overrides}


# name -> (method name or factory, TrackingConfig overrides of the defaults)
VARIANTS: dict[str, tuple] = {
    "default": (DEFAULT_METHOD, {}),
    "session2": (DEFAULT_METHOD, _s2()),
    "session1": (DEFAULT_METHOD, _s2(min_confidence=0.1, anchor_axial_gain=1.0, lumen_margin_mm=None,
                                     register_hz=None, rotation_gain=1.0)),
    "every-frame": (DEFAULT_METHOD, _s2(register_hz=None)),
    "no-lumen": (DEFAULT_METHOD, _s2(lumen_margin_mm=None)),
    "no-anchor-axial": (DEFAULT_METHOD, _s2(anchor_axial_gain=1.0)),
    "min-confidence-0.1": (DEFAULT_METHOD, _s2(min_confidence=0.1)),
    "no-smoothing": (DEFAULT_METHOD, _s2(smoothing="none")),
    "register-10hz": (DEFAULT_METHOD, _s2(register_hz=10.0)),
    "steps-2-3": (_refiner(steps=(2, 3)), _s2()),
    "steps-3-2": (_refiner(steps=(3, 2)), _s2()),
    "steps-2-2": (_refiner(steps=(2, 2)), _s2()),
    "sizes-24-48": (_refiner(sizes=(24, 48)), _s2()),
    "steps-1-2": (_refiner(steps=(1, 2)), _s2()),
    "fine-only-2": (_refiner(sizes=(64,), steps=(2,)), _s2()),
    "fine-only-3": (_refiner(sizes=(64,), steps=(3,)), _s2()),
    "diffrend-best": ("diffrend-best", _s2()),
    "rotation-gain-1": (DEFAULT_METHOD, _s2(rotation_gain=1.0)),
    "rotation-gain-0": (DEFAULT_METHOD, _s2(rotation_gain=0.0)),
    # session 3: the per-frame observability gate (rotation_gate, axial_gate), the rotation gates with
    # rotation_gain 1 (the gate alone decides whether a rotation is kept; at inf the rotation is the
    # prior's whatever the gain); the running mean of the rotation (rotation_mean); a refiner whose
    # rotation is held at the prior's (a strong rotation prior on every level)
    "rot-gate-0": (DEFAULT_METHOD, _s2(rotation_gate=0.0, rotation_gain=1.0)),
    "rot-gate-0.5": (DEFAULT_METHOD, _s2(rotation_gate=0.5, rotation_gain=1.0)),
    "rot-gate-1": (DEFAULT_METHOD, _s2(rotation_gate=1.0, rotation_gain=1.0)),
    "rot-gate-inf": (DEFAULT_METHOD, _s2(rotation_gate=float("inf"))),
    "ax-gate-0": (DEFAULT_METHOD, _s2(axial_gate=0.0)),
    "ax-gate-0.1": (DEFAULT_METHOD, _s2(axial_gate=0.1)),
    "rot-gate-inf-ax-gate-0": (DEFAULT_METHOD, _s2(rotation_gate=float("inf"), axial_gate=0.0)),
    "rot-gate-inf-ax-gate-0.1": (DEFAULT_METHOD, _s2(rotation_gate=float("inf"), axial_gate=0.1)),
    "rot-gate-inf-ax-gate-0.25": (DEFAULT_METHOD, _s2(rotation_gate=float("inf"), axial_gate=0.25)),
    "rot-mean-inf": (DEFAULT_METHOD, _s2(rotation_mean=10 ** 9)),
    "rot-mean-50": (DEFAULT_METHOD, _s2(rotation_mean=50)),
    "rot-mean-20": (DEFAULT_METHOD, _s2(rotation_mean=20)),
    "rot-mean-inf-ax-gate-0": (DEFAULT_METHOD, _s2(rotation_mean=10 ** 9, axial_gate=0.0)),
    "rot-mean-inf-ax-gate-0.1": (DEFAULT_METHOD, _s2(rotation_mean=10 ** 9, axial_gate=0.1)),
    "rot-mean-20-ax-gate-0": (DEFAULT_METHOD, _s2(rotation_mean=20, axial_gate=0.0)),  # = session 3's default
    "session3": (DEFAULT_METHOD, SESSION3),
    # session 5: the axial gate on the session-4 defaults, re-chosen with the coarse-voxel depth network
    "s5-ax-gate-0.1": (DEFAULT_METHOD, {"axial_gate": 0.1}),
    "s5-ax-gate-0.25": (DEFAULT_METHOD, {"axial_gate": 0.25}),
    "s5-ax-gate-inf": (DEFAULT_METHOD, {"axial_gate": float("inf")}),
    # session 6: the axial step kept only where the verifier pins the position along the axis (a
    # two-sided test, `axial_probe_mm`), on the session-5 defaults
    "s6-probe-1": (DEFAULT_METHOD, {"axial_probe_mm": 1.0}),
    "s6-probe-2": (DEFAULT_METHOD, {"axial_probe_mm": 2.0}),
    "s6-probe-2-gate-0.1": (DEFAULT_METHOD, {"axial_probe_mm": 2.0, "axial_gate": 0.1}),
    # session 6, round 2: a stronger leak towards the tracker along the axis (`axial_pull`), and a
    # tighter error budget around the tracker (`max_correction_mm`)
    "s6-axial-pull-0.1": (DEFAULT_METHOD, {"axial_pull": 0.1}),
    "s6-axial-pull-0.2": (DEFAULT_METHOD, {"axial_pull": 0.2}),
    "s6-budget-6": (DEFAULT_METHOD, {"max_correction_mm": 6.0}),
    # session 7, round 4: a weaker axial leak, for a rule that puts "never worse than the tracker" first
    "s7-axial-pull-0.05": (DEFAULT_METHOD, {"axial_pull": 0.05}),
    # the default of rounds 1-4 (before session 7 made `axial_pull` 0.05 the default)
    "s6-default": (DEFAULT_METHOD, {"axial_pull": 0.0}),
    "rot-locked": (_refiner(prior_rot=100.0, prior_levels="all", contrast_fit=0.0, start_axial_mm=()),
                   _s2(rotation_gate=float("inf"))),
    # session 4: a leak towards the tracker's pose on every registered frame (`tracker_pull`)
    "pull-0.02": (DEFAULT_METHOD, {**SESSION3, "tracker_pull": 0.02}),
    "pull-0.05": (DEFAULT_METHOD, {**SESSION3, "tracker_pull": 0.05}),
    "pull-0.1": (DEFAULT_METHOD, {**SESSION3, "tracker_pull": 0.1}),
    # session 4: the lumen projection not carried into the next prior (`lumen_carry`)
    "no-lumen-carry": (DEFAULT_METHOD, {**SESSION3, "lumen_carry": False}),
    "no-lumen-carry-pull-0.02": (DEFAULT_METHOD, {**SESSION3, "lumen_carry": False, "tracker_pull": 0.02}),
    "no-lumen-carry-pull-0.05": (DEFAULT_METHOD, {**SESSION3, "lumen_carry": False, "tracker_pull": 0.05}),
    "no-lumen-carry-pull-0.1": (DEFAULT_METHOD, {**SESSION3, "lumen_carry": False, "tracker_pull": 0.1}),
    # session 4, second round: the same with the rotation held at the tracker's (`rotation_gate` inf)
    "no-lumen-carry-pull-0.05-rot-tracker": (DEFAULT_METHOD, {}),  # = session 4's default
    "no-lumen-carry-pull-0.1-rot-tracker": (DEFAULT_METHOD, {"tracker_pull": 0.1}),
    # session 11: the estimate's log-depth exponent fitted per pose (`contrast_fit`), and starts moved
    # along the optical axis (`start_axial_mm`) with a step budget that lets them be kept
    "s11-cf": (_refiner(contrast_fit=0.15, start_axial_mm=()), {"max_step_mm": 3.0}),
    "s11-cf-ax3": (_refiner(contrast_fit=0.15, start_axial_mm=(3.0,)), {"max_step_mm": 3.0}),
    "s11-cf-ax36-step6": (_refiner(contrast_fit=0.15, start_axial_mm=(3.0, 6.0)), {"max_step_mm": 6.0}),
    "s11-ax36-step6": (_refiner(contrast_fit=0.0, start_axial_mm=(3.0, 6.0)), {"max_step_mm": 6.0}),
    "s11-cf10-ax36-step6": (_refiner(contrast_fit=0.10, start_axial_mm=(3.0, 6.0)), {"max_step_mm": 6.0}),
    # the rule's choice, the default since session 11
    "s11-cf25-ax36-step6": (_refiner(contrast_fit=0.25, start_axial_mm=(3.0, 6.0)), {"max_step_mm": 6.0}),
    # session 11's speed follow-up: the same, the result picked among the finest level's iterates
    "s11-cf25-ax36-step6-final": (_refiner(contrast_fit=0.25, start_axial_mm=(3.0, 6.0), select="final"),
                                  {"max_step_mm": 6.0}),
    # session 11, round 2: the axial starts only where the camera is this far from the wall
    "s11-clear3": (_refiner(start_axial_clearance_mm=3.0), {}),
    "s11-clear4.5": (_refiner(start_axial_clearance_mm=4.5), {}),
    # session 11, round 3: a smaller step budget with the axial starts
    "s11-step3": (_refiner(), {"max_step_mm": 3.0}),
    "s11-step4.5": (_refiner(), {"max_step_mm": 4.5}),
}
SESSION10_REFINER = dict(contrast_fit=0.0, start_axial_mm=())
"""The session-10 tracking refiner's settings that session 11 changed (with `max_step_mm` 3)."""
for _name, (_method, _overrides) in VARIANTS.items():
    # every variant measured before session 7 made `axial_pull` 0.05 the default keeps 0, so that its
    # row reproduces; "default" follows the code
    if _name != "default" and "axial_pull" not in _overrides:
        _overrides["axial_pull"] = 0.0
    # likewise every variant measured before session 11 keeps its refiner and `max_step_mm` 3
    if _name != "default" and not _name.startswith("s11-"):
        _overrides.setdefault("max_step_mm", 3.0)
        if _method == DEFAULT_METHOD:
            VARIANTS[_name] = (_refiner(**SESSION10_REFINER), _overrides)


def _parse_sequence(spec: str) -> tuple[str, int, float, float]:
    """`CASE:SEED:FPS[:DIVERGENCE_MM]`."""
    case, seed, fps, *div = spec.split(":")
    return case, int(seed), float(fps), float(div[0]) if div else 0.0


def run_variant(seq, case, method_name, overrides: dict, depth_noise: float = 0.0,
                noise_seed: int = 0, depth_net: Path | None = None, noise_grid: int = 6) -> tuple[list, float]:
    """`method_name`: a registered method, or a factory of one (a `track_refiner` variant).
    `depth_noise` > 0: the method's depth estimate is made poorer by `noisy_depth.NoisyDepth` (SI of the
    added log-depth noise, seeded by `noise_seed`), a stress condition of session 4. `depth_net`: another
    `depth_net.pt` in place of the shipped one (session 5); `noise_grid` the noise field's resolution (2: a
    ramp across the image, the shape of the worst ATM_001 depth errors, session 5)."""
    method = method_name() if callable(method_name) else make_method(method_name)
    if depth_noise > 0 or depth_net is not None:
        from bronchopt.models.depth_net import load_depth_estimator
        from bronchopt.register.diffrend import DepthSource
        from noisy_depth import NoisyDepth

        est = load_depth_estimator(depth_net)
        method.depth = DepthSource("estimate", NoisyDepth(est, depth_noise, noise_seed, grid=noise_grid) if depth_noise > 0
                                    else est)
    method_name = getattr(method_name, "__name__", method_name)
    t0 = time.perf_counter()
    records = track_frames(seq.rgb, seq.times, seq.tracker, case, seq.camera, method, method_name,
                           TrackingConfig(**overrides))
    return records, time.perf_counter() - t0


def row(label: str, seq, case, records) -> str:
    P = np.stack([r.pose for r in records])
    m = trajectory_metrics(P, seq.gt, seq.times, case.sdf, case.tree, seq.target)
    k = trajectory_metrics(seq.tracker, seq.gt, seq.times, case.sdf, case.tree, seq.target)
    worse = np.mean(translation_error_mm(P, seq.gt) > translation_error_mm(seq.tracker, seq.gt) + 0.1)
    ms, stages = stage_ms(records)
    st = ", ".join(f"{a[:-2] if a.endswith('_s') else a} {b:.1f}" for a, b in stages.items())
    acc = np.mean([r.accepted for r in records])
    return (f"| {label} | {k['ate_mm']['rmse']:.2f} | {m['ate_mm']['rmse']:.2f} / {m['ate_mm']['mean']:.2f} | "
            f"{m['ate_mm']['max']:.2f} | {m['rot_rad']['mean']:.3f} | {100 * m['in_lumen']:.1f} | "
            f"{100 * m['branch_rate']:.1f} | {100 * worse:.1f} | {100 * acc:.0f} | {1000.0 / ms:.1f} | {st} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="folder for the simulated sequences (reused)")
    ap.add_argument("--cases-root", type=Path, default=Path("out"), help="folder holding the prepared phantoms")
    ap.add_argument("--sequences", nargs="+",
                    default=["phantom0:0:10", "ph100:1:15", "ph100:7:15", "ph100:5:30", "phantom0:5:30:3"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--depth-noise", type=float, nargs="+", default=[0.0],
                    help="stress conditions: SI of the log-depth noise added to the estimate (0: clean)")
    ap.add_argument("--noise-grid", type=int, default=6,
                    help="resolution of the depth-noise field (default 6; 2: a ramp across the image)")
    ap.add_argument("--depth-net", type=Path, nargs="+", default=[None], metavar="FILE",
                    help="depth_net.pt file(s) to track with, each a row (default: the shipped one)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/track_prior.txt"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    lines = machine_lines() + ["", "| sequence / variant | tracker ATE mm | ATE RMSE / mean mm | max mm | rot rad | "
                                   "in-lumen % | branch % | worse than tracker % | accepted % | fps | ms per stage |",
                               "|---|---|---|---|---|---|---|---|---|---|---|"]
    for spec in args.sequences:
        case_name, seed, fps, div = _parse_sequence(spec)
        name_seq = f"{case_name} s{seed} {fps:g} fps" + (f" div {div:g}" if div else "")
        seq_dir = args.work / name_seq.replace(" ", "_")
        if not (seq_dir / "sequence.json").is_file():
            simulate_sequence(args.cases_root / case_name, seq_dir, SequenceConfig(
                seed=seed, seconds=args.seconds, fps=fps, divergence_mm=div), progress=False)
        seq = read_sequence(seq_dir)
        case = seq.case()
        for net in args.depth_net:
            for noise in args.depth_noise:
                for name in args.variants:
                    method_name, overrides = VARIANTS[name]
                    records, _ = run_variant(seq, case, method_name, overrides, noise, seed, net, args.noise_grid)
                    grid = f"g{args.noise_grid}" if args.noise_grid != 6 else ""
                    tag = (f"{name}" + (f"__noise{noise:g}{grid}" if noise > 0 else "")
                           + (f"__{net.stem}" if net is not None else ""))
                    np.save(seq_dir.parent / f"{seq_dir.name}__{tag}.npy", np.stack([r.pose for r in records]))
                    lines.append(row(f"{name_seq} / {name}" + (f" / depth noise SI {noise:g}{grid}" if noise > 0 else "")
                                     + (f" / {net.stem}" if net is not None else ""), seq, case, records))
                    print(lines[-1], flush=True)
    write_results("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
