"""`make demo`: the main job end to end on the built-in phantom.

1. Anatomy and rendering: grow a phantom patient, prepare it as a case (mesh, centerline, SDF), fly a
   bronchoscope down the main path and write a contact sheet of what it sees (RGB | depth | normals).
2. Benchmark: render a benchmark dataset on the phantom (ground-truth poses every 5 mm on every branch,
   perturbed initial poses in three levels), evaluate the registration methods on it and print the table.
3. Video navigation: simulate a 10 s bronchoscopy sequence with a drifting EM tracker on the phantom
   (10 fps, to keep the demo near three minutes), track it with the default method and print the
   tracker's and the corrected trajectory's ATE.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import torch

from bronchopt.anatomy.phantom import generate_phantom, write_phantom
from bronchopt.anatomy.tree import AirwayTree, Branch
from bronchopt.case import load_case, prepare_case
from bronchopt.dataset.sampling import pose_on_branch
from bronchopt.dataset.writer import make_dataset
from bronchopt.eval.harness import evaluate
from bronchopt.eval.report import comparison_markdown, load_summary, text_table
from bronchopt.fileio import atomic_path, write_text
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.tum import write_tum
from bronchopt.render.appearance import AppearanceConfig, Shader
from bronchopt.render.colorize import depth_to_rgb, normals_to_rgb
from bronchopt.render.raycast import Raycaster


# Methods the demo evaluates, in table order; later capabilities add theirs.
DEMO_METHODS = ("init", "offsetnet", "diffrend", "diffrend-best", "bronchopt")
# Pairs in the demo benchmark (spread evenly over the tree), so the demo stays near three minutes.
DEMO_PAIRS = 150
# The demo's video: seconds and frames per second (100 frames: about 30 s to simulate and track).
DEMO_SEQUENCE = (10.0, 10.0)


def flythrough_poses(tree: AirwayTree, n_views: int = 8, start_mm: float = 15.0,
                     end_margin_mm: float = 15.0) -> list[tuple[np.ndarray, Branch, float]]:
    """`n_views` camera poses evenly spaced along the tree's main path (trachea -> widest children).

    Returns (T_world_cam (4, 4), branch, arc length along the whole path mm) per view.
    """
    path = tree.main_path()
    offsets = np.concatenate([[0.0], np.cumsum([b.length for b in path])])
    stops = np.linspace(start_mm, offsets[-1] - end_margin_mm, n_views)
    views = []
    for s in stops:
        k = int(np.clip(np.searchsorted(offsets, s, side="right") - 1, 0, len(path) - 1))
        views.append((pose_on_branch(path[k], float(s - offsets[k]), roll=0.0), path[k], float(s)))
    return views


def render_contact_sheet(case_dir: Path, out_png: Path, camera: Camera = DEFAULT_CAMERA,
                         n_views: int = 8, seed: int = 0) -> list[np.ndarray]:
    """Render RGB, depth and normals along the main path of a prepared case into one PNG.

    Returns the poses (4, 4) used, in order.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case = load_case(case_dir)
    raycaster = Raycaster.from_mesh(case.mesh)
    views = flythrough_poses(case.tree, n_views)
    T = torch.as_tensor(np.stack([v[0] for v in views]))
    hits = raycaster.cast(T, camera)
    rgb = Shader(raycaster, AppearanceConfig())(hits, T, camera, seed=seed)
    normals = hits.normals_cam(T)
    max_depth = float(np.percentile(hits.depth[hits.valid].numpy(), 98))

    fig, axes = plt.subplots(3, n_views, figsize=(1.9 * n_views, 6.3), squeeze=False)
    for j, (_, branch, s) in enumerate(views):
        panels = (
            (rgb[j].permute(1, 2, 0).numpy(), "RGB"),
            (depth_to_rgb(hits.depth[j], max_depth), "depth"),
            (normals_to_rgb(normals[j]), "normals"),
        )
        for i, (img, label) in enumerate(panels):
            ax = axes[i, j]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"{s:.0f} mm, gen {branch.generation}", fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=10)
    fig.suptitle(f"{case.name}: fly-through along the main path (depth 0–{max_depth:.0f} mm, "
                 "near = yellow; normals in the camera frame)", fontsize=10)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return [v[0] for v in views]


def run_demo(out: Path, seed: int = 0) -> Path:
    """Phantom -> prepared case -> fly-through contact sheet, under `out`. Returns the sheet's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    print(f"[1/6] growing phantom patient seed {seed} (Kitaoka rules, 6 generations, 0.5 mm voxels)")
    nifti, truth = write_phantom(generate_phantom(seed), out / "phantom" / "airway.nii.gz")

    case_dir = out / f"phantom{seed}"
    print(f"[2/6] preparing {nifti} -> {case_dir} (mesh, centerline, SDF)")
    info = prepare_case(nifti, case_dir, log=lambda *a, **k: None, overwrite=True)  # the demo owns its folder
    counts, checks = info["counts"], info["checks"]
    print(f"      {counts['branches']} branches, {counts['mesh_faces']} faces, trachea "
          f"{checks['trachea_width_mm']} mm wide, {sum(info['timings'].values()):.0f} s")

    sheet = out / "flythrough.png"
    print(f"[3/6] rendering a fly-through of 8 views along the main path")
    poses = render_contact_sheet(case_dir, sheet, seed=seed)
    write_tum(out / "flythrough_poses.txt", np.arange(len(poses)), np.stack(poses))

    bench = out / "benchmark"
    print(f"[4/6] rendering a benchmark on the phantom -> {bench}")
    if bench.exists():
        shutil.rmtree(bench)
    meta = make_dataset([case_dir], bench, mode="benchmark", seed=seed, workers=2, pairs_per_case=DEMO_PAIRS)
    counts = meta["counts"]
    print("      " + ", ".join(f"{counts.get(k, 0)} {k}" for k in ("easy", "medium", "hard")) + " pairs")

    results = {}
    for k, method in enumerate(DEMO_METHODS):
        results[method] = out / "results" / method
        print(f"[5/6] evaluating `{method}` ({k + 1}/{len(DEMO_METHODS)}) -> {results[method]}")
        evaluate(bench, method, results[method], workers=2)
    summaries = [load_summary(r) for r in results.values()]
    track = run_sequence_stage(out, case_dir, seed)
    write_text(out / "comparison.md", comparison_markdown(summaries, title="Demo: phantom benchmark"))
    print("\nAll pairs (means; the pose errors ± std; rates in %):\n" + text_table(summaries) + "\n")

    print(f"Done in {time.perf_counter() - t0:.0f} s. The demo grew a synthetic patient's airway tree, "
          f"turned it into a navigable case, flew a virtual bronchoscope down its main path, rendered a "
          f"benchmark of {sum(counts.get(k, 0) for k in ('easy', 'medium', 'hard'))} perturbed poses on it "
          f"and scored {', '.join(DEMO_METHODS)} (`init` = no correction: the error to beat; `offsetnet` = "
          f"the one-shot CNN baseline; `diffrend` = the paper's differentiable-rendering refiner on depth "
          f"estimated from the frame; `diffrend-best` = our refiner settings; `bronchopt` = the full pipeline: "
          f"encoder + PoseOpt, then the refiner, with the shipped weights trained on other phantoms).")
    print(f"  contact sheet (RGB | depth | normals per view): {sheet}")
    print(f"  benchmark dataset: {bench}   prepared case: {case_dir}   phantom: {nifti}")
    for method, r in results.items():
        print(f"  {method}: {r}/summary.md, figures in {r}/figures/ (pairs.png, errors.png)")
    print(f"  side-by-side table: {out / 'comparison.md'}")
    print(f"  video navigation: tracker ATE {track['tracker']['ate_mm']['rmse']:.2f} mm -> corrected "
          f"{track['corrected']['ate_mm']['rmse']:.2f} mm; overlay video {out / 'track' / 'overlay.mp4'}, "
          f"summary {out / 'track' / 'summary.md'}, sequence {out / 'sequence'}")
    return sheet


def run_sequence_stage(out: Path, case_dir: Path, seed: int) -> dict:
    """Simulate the demo's sequence on the case and track it with the default method; returns the
    tracking summary."""
    from bronchopt.register.tracking import DEFAULT_METHOD
    from bronchopt.sequence.cli import track_sequence
    from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence

    seconds, fps = DEMO_SEQUENCE
    seq, track = out / "sequence", out / "track"
    print(f"[6/6] simulating a {seconds:g} s bronchoscopy video at {fps:g} fps with a drifting EM tracker -> {seq}, "
          f"tracking it with `{DEFAULT_METHOD}` -> {track}")
    for folder in (seq, track):
        if folder.exists():
            shutil.rmtree(folder)
    simulate_sequence(case_dir, seq, SequenceConfig(seed=seed, seconds=seconds, fps=fps))
    s = track_sequence(seq, DEFAULT_METHOD, track)
    print(f"      tracker ATE {s['tracker']['ate_mm']['rmse']:.2f} mm -> corrected {s['corrected']['ate_mm']['rmse']:.2f} "
          f"mm (max {s['corrected']['ate_mm']['max']:.2f} mm), {s['timing']['fps']:.1f} frames/s")
    return s
