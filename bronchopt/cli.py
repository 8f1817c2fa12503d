"""The `bronchopt` command line. Bad input ends with one sentence on stderr and exit code 2."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from bronchopt.errors import InputError


def _cmd_phantom(args: argparse.Namespace) -> None:
    from bronchopt.anatomy.phantom import (PhantomConfig, check_phantom_out, ct_resample, generate_phantom,
                                           write_phantom)

    check_phantom_out(args.out)
    config = PhantomConfig(voxel_size_mm=args.voxel_size, generations=args.generations,
                           cartilage_ring_mm=args.cartilage_rings, large_airway_ovality=args.ovality)
    phantom = generate_phantom(args.seed, config)
    voxels = f"{args.voxel_size} mm"
    if args.segmentation_noise and args.ct_spacing is None:
        raise InputError("--segmentation-noise needs --ct-spacing (it roughens the resampled mask's boundary).")
    if args.ct_spacing is not None:
        phantom = ct_resample(phantom, tuple(args.ct_spacing), args.segmentation_noise, args.seed)
        voxels = " x ".join(f"{v:g}" for v in args.ct_spacing) + " mm (CT-resampled" + (
            f", segmentation noise {args.segmentation_noise:g})" if args.segmentation_noise else ")")
    nifti, centerline = write_phantom(phantom, args.out)
    print(f"phantom seed {args.seed}: {phantom.mask.shape} voxels at {voxels}, "
          f"{len(phantom.tree.branches)} branches -> {nifti} (ground truth: {centerline})")


def _cmd_prepare(args: argparse.Namespace) -> None:
    from bronchopt.case import prepare_case

    try:
        info = prepare_case(args.segmentation, args.out, spacing=tuple(args.spacing) if args.spacing else None,
                            labels=args.label, threshold=args.threshold, overwrite=args.overwrite)
    except MemoryError:
        raise InputError(f"{args.segmentation}: ran out of memory while preparing it (the stated bounds keep "
                         f"prepare under 4 GB; this machine or process allows less).") from None
    c, k = info["counts"], info["checks"]
    extra = ", airway.nii.gz (mask with the corrected header)" if "airway.nii.gz" in info["files"] else ""
    print(f"prepared {args.out}: {c['mesh_faces']} faces, {c['branches']} branches "
          f"(per generation {c['branches_per_generation']}), trachea {k['trachea_width_mm']} mm wide, "
          f"{sum(info['timings'].values()):.1f} s{extra}")


def _cmd_demo(args: argparse.Namespace) -> None:
    from bronchopt.demo import run_demo

    run_demo(Path(args.out), seed=args.seed)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from bronchopt.eval.report import comparison_markdown, load_summary, text_table

    if args.compare:
        if args.dataset is not None or args.method is not None or args.rerun is not None:
            raise InputError("--compare takes results folders only; leave out DATASET, --method and --rerun.")
        summaries = [load_summary(d) for d in args.compare]
        text = comparison_markdown(summaries)
        if args.out is not None:
            from bronchopt.fileio import write_text

            write_text(args.out, text)
            print(f"comparison table (all pairs and in-lumen pairs): {args.out}")
        else:
            print(text)
            return 0
        print(text_table(summaries))
        return 0
    from bronchopt.eval.harness import evaluate, rerun

    if args.rerun is not None:
        if args.dataset is not None or args.method is not None or args.out is None:
            raise InputError("--rerun RESULTS takes the method, dataset and options from RESULTS/summary.json: "
                             "give only --out NEW (and --workers).")
        if args.resume or args.blank or args.pairs is not None or args.figures is not None:
            raise InputError("--rerun repeats the recorded options; leave out --resume, --blank, --pairs and "
                             "--figures.")
        summary = rerun(args.rerun, args.out, workers=args.workers)
    else:
        if args.dataset is None or args.method is None or args.out is None:
            raise InputError("evaluate needs DATASET, --method NAME and --out RESULTS (or --compare RESULTS..., "
                             "or --rerun RESULTS --out NEW).")
        summary = evaluate(args.dataset, args.method, args.out, workers=args.workers, max_pairs=args.pairs,
                           figures=6 if args.figures is None else args.figures, blank=args.blank,
                           resume=args.resume)
    print(text_table([summary]))
    print(f"results: {args.out}/summary.md (all pairs and in-lumen pairs), pairs.csv, poses/, figures/")
    failed, n = summary["levels"]["all"].get("failed", 0), summary["levels"]["all"]["n"]
    if failed:
        what = "error" if args.strict else "warning"
        print(f"bronchopt evaluate: {what}: the method failed on {failed} of {n} pair(s) (raised, returned None "
              f"or a bad pose); they are scored at their initial pose, see status and error in "
              f"{args.out}/pairs.csv.", file=sys.stderr)
        return 3 if args.strict else 0
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bronchopt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("phantom", help="write a procedural airway phantom (NIfTI + ground-truth centerline)")
    p.add_argument("--seed", type=int, default=0, help="patient seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output .nii.gz path")
    p.add_argument("--voxel-size", type=float, default=0.5, help="voxel size in mm, 0.05-5 (default 0.5)")
    p.add_argument("--generations", type=int, default=6, help="airway generations below the trachea (default 6)")
    p.add_argument("--ct-spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"),
                   help="resample the mask as a CT of these voxel sizes (mm per axis, at least --voxel-size) "
                        "would segment it: the staircase and facets of real segmentations")
    p.add_argument("--segmentation-noise", type=float, default=0.0, metavar="SIGMA",
                   help="with --ct-spacing: roughen the boundary as a real segmentation's is (noise of this "
                        "share of a voxel, 0-0.5, on the partial volume; default 0)")
    p.add_argument("--cartilage-rings", type=float, default=0.0, metavar="MM",
                   help="ridges of about this height (0-2 mm) across the trachea's and main bronchi's wall every "
                        "3.5-5 mm, as cartilage rings make them in a real CT (default 0: a smooth wall)")
    p.add_argument("--ovality", type=float, default=0.0, metavar="A",
                   help="make the trachea's and main bronchi's cross-sections oval and D-shaped: second and third "
                        "harmonics of up to this share of the radius (0-0.2; default 0: round)")
    p.set_defaults(func=_cmd_phantom)

    p = sub.add_parser("prepare", help="airway segmentation -> mesh, centerline, SDF (a case folder)")
    p.add_argument("segmentation", type=Path, help="airway mask, NIfTI (.nii / .nii.gz)")
    p.add_argument("--out", type=Path, required=True, help="case folder to write")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"),
                   help="voxel size in mm per array axis, overriding the header (axis directions kept)")
    p.add_argument("--label", type=int, nargs="+", help="label value(s) that are airway, each must occur "
                   "(default: all non-zero)")
    p.add_argument("--threshold", type=float, metavar="T",
                   help="voxels >= T are airway (needed for a float probability map)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out, replacing only bronchopt's case files there")
    p.set_defaults(func=_cmd_prepare)

    p = sub.add_parser("demo", help="the main job on the built-in phantom: case, fly-through, benchmark, evaluation")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    p.set_defaults(func=_cmd_demo)

    from bronchopt.dataset.validate import add_validate_dataset_parser
    from bronchopt.dataset.writer import add_make_dataset_parser

    add_make_dataset_parser(sub)
    add_validate_dataset_parser(sub)
    from bronchopt.train.cli import add_train_parser

    add_train_parser(sub)
    from bronchopt.sequence.cli import add_sequence_parsers

    add_sequence_parsers(sub)
    from bronchopt.render.style import add_translate_parser

    add_translate_parser(sub)

    p = sub.add_parser("evaluate", help="run a registration method on a dataset and score it (or --compare results)")
    p.add_argument("dataset", type=Path, nargs="?", help="dataset folder written by make-dataset")
    p.add_argument("--method", help="method name (e.g. init) or package.module:factory")
    p.add_argument("--out", type=Path, help="results folder (with --compare: optional markdown file)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--pairs", type=int, help="evaluate at most N pairs, spread evenly")
    p.add_argument("--figures", type=int, help="sample pairs drawn in figures/pairs.png (default 6)")
    p.add_argument("--compare", type=Path, nargs="+", metavar="RESULTS", help="results folders to put side by side")
    p.add_argument("--strict", action="store_true", help="exit 3 when the method failed on any pair "
                   "(default: a warning, exit 0)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in --out, skipping the "
                   "pairs it scored (same method, dataset and options)")
    p.add_argument("--blank", action="store_true", help="replace every frame by uniform grey (RGB 128): the "
                   "method runs with no image evidence")
    p.add_argument("--rerun", type=Path, metavar="RESULTS", help="evaluate again with the method, dataset and "
                   "options recorded in RESULTS/summary.json, into --out")
    p.set_defaults(func=_cmd_evaluate)
    return parser


class Terminated(BaseException):
    """Raised in the main process by SIGTERM, so that it unwinds like Ctrl-C: pools are terminated,
    temporary files removed, and the command ends with one line."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


# Commands that can finish an interrupted run, and how.
_RESUME_HINT = {"make-dataset": "; rerun with --resume to finish", "evaluate": "; rerun with --resume to finish"}


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit codes: 0 done, 2 bad input (one sentence on stderr), 3 a failure that
    `--strict` turns into an error, 130 interrupted (SIGINT), 143 terminated (SIGTERM)."""
    args = build_parser().parse_args(argv)
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread: leave the handlers alone
        previous = None
    try:
        rc = args.func(args)
        return rc if isinstance(rc, int) else 0
    except InputError as e:
        print(f"bronchopt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bronchopt {args.command}: interrupted{_RESUME_HINT.get(args.command, '')}", file=sys.stderr)
        return 130
    except Terminated:
        print(f"bronchopt {args.command}: terminated{_RESUME_HINT.get(args.command, '')}", file=sys.stderr)
        return 143
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
