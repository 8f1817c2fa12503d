"""The `bronchopt` command line. Bad input ends with one sentence on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bronchopt.errors import InputError


def _cmd_phantom(args: argparse.Namespace) -> None:
    from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom

    config = PhantomConfig(voxel_size_mm=args.voxel_size, generations=args.generations)
    phantom = generate_phantom(args.seed, config)
    nifti, centerline = write_phantom(phantom, args.out)
    print(f"phantom seed {args.seed}: {phantom.mask.shape} voxels at {args.voxel_size} mm, "
          f"{len(phantom.tree.branches)} branches -> {nifti} (ground truth: {centerline})")


def _cmd_prepare(args: argparse.Namespace) -> None:
    from bronchopt.case import prepare_case

    info = prepare_case(args.segmentation, args.out, spacing=tuple(args.spacing) if args.spacing else None,
                        labels=args.label)
    c, k = info["counts"], info["checks"]
    print(f"prepared {args.out}: {c['mesh_faces']} faces, {c['branches']} branches "
          f"(per generation {c['branches_per_generation']}), trachea {k['trachea_width_mm']} mm wide, "
          f"{sum(info['timings'].values()):.1f} s")


def _cmd_demo(args: argparse.Namespace) -> None:
    from bronchopt.demo import run_demo

    run_demo(Path(args.out), seed=args.seed)


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from bronchopt.eval.report import comparison_markdown, load_summary, text_table

    if args.compare:
        if args.dataset is not None or args.method is not None:
            raise InputError("--compare takes results folders only; leave out DATASET and --method.")
        summaries = [load_summary(d) for d in args.compare]
        text = comparison_markdown(summaries)
        if args.out is not None:
            from bronchopt.fileio import write_text

            write_text(args.out, text)
            print(f"comparison table (all pairs and in-lumen pairs): {args.out}")
        else:
            print(text)
            return
        print(text_table(summaries))
        return
    if args.dataset is None or args.method is None or args.out is None:
        raise InputError("evaluate needs DATASET, --method NAME and --out RESULTS (or --compare RESULTS...).")
    from bronchopt.eval.harness import evaluate

    summary = evaluate(args.dataset, args.method, args.out, workers=args.workers, max_pairs=args.pairs,
                       figures=args.figures)
    from bronchopt.eval.report import text_table

    print(text_table([summary]))
    print(f"results: {args.out}/summary.md (all pairs and in-lumen pairs), pairs.csv, poses/, figures/")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bronchopt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("phantom", help="write a procedural airway phantom (NIfTI + ground-truth centerline)")
    p.add_argument("--seed", type=int, default=0, help="patient seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output .nii.gz path")
    p.add_argument("--voxel-size", type=float, default=0.5, help="voxel size in mm (default 0.5)")
    p.add_argument("--generations", type=int, default=6, help="airway generations below the trachea (default 6)")
    p.set_defaults(func=_cmd_phantom)

    p = sub.add_parser("prepare", help="airway segmentation -> mesh, centerline, SDF (a case folder)")
    p.add_argument("segmentation", type=Path, help="airway mask, NIfTI (.nii / .nii.gz)")
    p.add_argument("--out", type=Path, required=True, help="case folder to write")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"),
                   help="voxel size in mm per array axis, overriding the header (axis directions kept)")
    p.add_argument("--label", type=int, nargs="+", help="label value(s) that are airway (default: all non-zero)")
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
    from bronchopt.render.style import add_translate_parser

    add_translate_parser(sub)

    p = sub.add_parser("evaluate", help="run a registration method on a dataset and score it (or --compare results)")
    p.add_argument("dataset", type=Path, nargs="?", help="dataset folder written by make-dataset")
    p.add_argument("--method", help="method name (e.g. init) or package.module:factory")
    p.add_argument("--out", type=Path, help="results folder (with --compare: optional markdown file)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--pairs", type=int, help="evaluate at most N pairs, spread evenly")
    p.add_argument("--figures", type=int, default=6, help="sample pairs drawn in figures/pairs.png (default 6)")
    p.add_argument("--compare", type=Path, nargs="+", metavar="RESULTS", help="results folders to put side by side")
    p.set_defaults(func=_cmd_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except InputError as e:
        print(f"bronchopt {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bronchopt {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
