"""A prepared case: the files `bronchopt prepare` writes for one airway, and loading them back.

    <case>/mesh.ply         lumen surface, normals into the lumen, world mm
    <case>/centerline.json  the airway tree (anatomy/tree.py)
    <case>/sdf.npz          signed distance field, negative inside, with its grid->world affine
    <case>/airway.nii.gz    only with --spacing: the binary mask that was meshed (cropped), with the
                            corrected affine, so that mesh and mask align in any viewer
    <case>/case.json        source, spacing used, checks, counts, timings, versions (written last)

World frame: the affine of the input NIfTI (after --spacing), which NIfTI defines as RAS+; mesh.ply
says so in its header (`comment SPACE=RAS`, read by 3D Slicer). All files are first written to a
hidden staging folder inside the case folder and moved in at the end (case.json last), so a failed
or interrupted run leaves no partial case; a non-empty folder is refused unless `overwrite`, which
replaces only the files named here.
"""

from __future__ import annotations

import os
import platform
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy
import skimage
import torch
import trimesh

from bronchopt import __version__, fileio
from bronchopt.anatomy import limits
from bronchopt.anatomy.centerline import CenterlineConfig, extract_centerline
from bronchopt.anatomy.io import ROUNDNESS_WARN_ASPECT, AirwayMask, cross_section, load_airway, save_mask_nifti
from bronchopt.anatomy.mesh import MeshConfig, extract_mesh, inward_normal_fraction, load_mesh, write_ply
from bronchopt.anatomy.sdf import SDFGrid, compute_sdf
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.errors import InputError

CASE_FILES = ("mesh.ply", "centerline.json", "sdf.npz", "case.json")
OWN_FILES = CASE_FILES + ("airway.nii.gz",)
"""Every file `prepare` writes in a case folder: the only ones `overwrite` replaces or removes."""
STAGING = ".bronchopt-prepare.partial"
CASE_FORMAT = "bronchopt-case/1"


@dataclass
class Case:
    """A prepared case loaded from its folder."""

    root: Path
    mesh: trimesh.Trimesh
    tree: AirwayTree
    sdf: SDFGrid
    info: dict

    @property
    def name(self) -> str:
        return self.root.name


def load_case(case_dir: str | Path) -> Case:
    """Load a prepared case; a missing, truncated or malformed file is an `InputError` naming it."""
    case_dir = Path(case_dir)
    for name in CASE_FILES:
        if not (case_dir / name).is_file():
            raise InputError(f"{case_dir}: not a prepared case ({name} is missing); run `bronchopt prepare` first.")
    return Case(root=case_dir, mesh=load_mesh(case_dir / "mesh.ply"), tree=AirwayTree.load(case_dir / "centerline.json"),
                sdf=SDFGrid.load(case_dir / "sdf.npz"), info=load_case_info(case_dir / "case.json"))


def load_case_info(path: str | Path) -> dict:
    """Read a `case.json`: a JSON object whose "format" is bronchopt-case/1; else an `InputError` naming it."""
    path = Path(path)
    info = fileio.read_json(path)
    if not isinstance(info, dict) or info.get("format") != CASE_FORMAT:
        got = info.get("format") if isinstance(info, dict) else type(info).__name__
        raise InputError(f"{path}: not a bronchopt case.json (format {got!r}, expected {CASE_FORMAT!r}).")
    return info


def trachea_sections(airway: AirwayMask, tree: AirwayTree,
                     fractions=tuple(np.linspace(0.15, 0.85, 9))) -> tuple[np.ndarray, np.ndarray]:
    """Cross-sections of the trachea perpendicular to its centerline at `fractions` of its length:
    (aspect ratios, areas mm^2), NaN where the centreline point is not in the lumen."""
    trachea = tree.by_id()[tree.root]
    p = trachea.points
    n = len(p)
    if n < 8:
        return np.full(len(fractions), np.nan), np.full(len(fractions), np.nan)
    r = float(np.median(trachea.radius))
    out = []
    for f in fractions:
        i = int(f * (n - 1))
        lo, hi = max(i - 4, 0), min(i + 4, n - 1)
        out.append(cross_section(airway.mask, airway.affine, p[i], p[hi] - p[lo], r))
    aspects, areas = np.array(out, dtype=np.float64).T
    return aspects, areas


def equivalent_diameter(area_mm2: float) -> float:
    """Diameter (mm) of the circle of area `area_mm2`."""
    return float(2.0 * np.sqrt(area_mm2 / np.pi))


def _check_anatomy(seg_path, width_mm: float, n_branches: int) -> None:
    """Refuse a result outside `limits.TRACHEA_WIDTH_MM` or above `limits.MAX_BRANCHES` (module limits)."""
    lo, hi = limits.TRACHEA_WIDTH_MM
    if not (np.isfinite(width_mm) and lo <= width_mm <= hi):
        raise InputError(
            f"{seg_path}: the trachea comes out {width_mm:.1f} mm wide, outside the human {lo:.0f}-{hi:.0f} mm - "
            f"the voxel spacing (header or --spacing) or the labels are probably wrong."
        )
    if n_branches > limits.MAX_BRANCHES:
        raise InputError(
            f"{seg_path}: the centerline has {n_branches} branches, above the bound of {limits.MAX_BRANCHES} for an "
            f"airway tree - the mask is noisy or not a segmentation (a probability map needs --threshold T)."
        )


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: the output folder is a file.")
    if out_dir.is_dir():
        entries = sorted(p.name for p in out_dir.iterdir() if p.name != STAGING)
        if entries and not overwrite:
            raise InputError(
                f"{out_dir}: the output folder is not empty ({len(entries)} entries, e.g. {entries[0]}); pass "
                f"--overwrite to replace bronchopt's case files in it (others are left alone), or choose a new folder."
            )


def _install(staging: Path, out_dir: Path, written: list[str]) -> None:
    """Move the staged files into `out_dir` (case.json last, after removing the old one and any own
    file this run did not write) and remove the staging folder."""
    for name in ["case.json"] + [n for n in OWN_FILES if n not in written]:
        if (out_dir / name).is_file():
            (out_dir / name).unlink()
    for name in sorted(written, key=lambda n: n == "case.json"):
        os.replace(staging / name, out_dir / name)
    staging.rmdir()


def prepare_case(
    seg_path: str | Path,
    out_dir: str | Path,
    spacing: tuple[float, float, float] | None = None,
    labels: list[int] | None = None,
    mesh_config: MeshConfig = MeshConfig(),
    centerline_config: CenterlineConfig = CenterlineConfig(),
    log=print,
    threshold: float | None = None,
    overwrite: bool = False,
) -> dict:
    """Turn an airway segmentation into a prepared case folder; returns the case.json content.

    Args:
        seg_path: NIfTI airway mask (see `load_airway` for `spacing`, `labels`, `threshold`).
        out_dir: case folder; refused when not empty unless `overwrite` (which replaces `OWN_FILES` only).

    All checks run before the first file is written, and the files are staged and moved in at the end,
    so a failure leaves no partial case (and, with `overwrite`, the previous case intact).

    Raises:
        InputError: bad input (load_airway), a non-empty `out_dir`, a trachea outside
            `limits.TRACHEA_WIDTH_MM` or more than `limits.MAX_BRANCHES` branches.
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        t0 = now

    airway = load_airway(seg_path, labels=labels, spacing=spacing, threshold=threshold)
    lap("load_s")
    rep = airway.report
    if rep["dropped_components"]:
        d = rep["dropped_component_sizes"]
        log(f"kept the largest component ({rep['voxels_kept']} voxels); dropped {rep['dropped_components']} smaller "
            f"one(s) of {', '.join(map(str, d[:8]))}{' ...' if rep['dropped_components'] > 8 else ''} voxels")
    created = not out_dir.exists()
    fileio.ensure_writable_dir(out_dir)
    staging = out_dir / STAGING
    try:
        info = _prepare(airway, seg_path, out_dir, staging, mesh_config, centerline_config, log, timings, lap)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise
    return info


def _prepare(airway: AirwayMask, seg_path, out_dir: Path, staging: Path, mesh_config: MeshConfig,
             centerline_config: CenterlineConfig, log, timings: dict, lap) -> dict:
    sdf = compute_sdf(airway.mask, airway.affine)
    lap("sdf_s")
    tree = extract_centerline(airway.mask, sdf, centerline_config)
    lap("centerline_s")
    trachea = tree.by_id()[tree.root]
    aspects, areas = trachea_sections(airway, tree)
    aspect = float(np.nanmedian(aspects)) if np.isfinite(aspects).any() else float("nan")
    width = equivalent_diameter(float(np.nanmedian(areas))) if np.isfinite(areas).any() else float("nan")
    _check_anatomy(seg_path, width, len(tree.branches))
    warnings = list(airway.warnings)
    if not np.isfinite(aspect) or aspect > ROUNDNESS_WARN_ASPECT:
        warnings.append(
            f"the trachea's cross-section is far from round (aspect {aspect:.2f}:1, expected <= "
            f"{ROUNDNESS_WARN_ASPECT}); the header's voxel spacing "
            f"{airway.report['header_spacing_mm']} may be wrong for the array axes - check it, or pass --spacing"
        )
    mesh = extract_mesh(airway.mask, airway.affine, mesh_config)
    lap("mesh_s")

    cl_sdf = sdf.sample(tree.all_points())
    inward = inward_normal_fraction(mesh, sdf.sample)
    generations = np.bincount([b.generation for b in tree.branches]).tolist()
    checks = {
        "trachea_aspect": round(aspect, 3),
        "trachea_roundness_ok": bool(np.isfinite(aspect) and aspect <= ROUNDNESS_WARN_ASPECT),
        "trachea_width_mm": round(width, 2),
        "trachea_width_method": "equivalent diameter of the lumen cross-section area, median of 9 sections "
                                "at 15-85 % of the trachea",
        "trachea_inscribed_width_mm": round(2.0 * float(np.median(trachea.radius)), 2),
        "trachea_length_mm": round(trachea.length, 2),
        "centerline_inside_fraction": round(float(np.mean(cl_sdf < 0)), 5),
        "centerline_max_sdf_mm": round(float(cl_sdf.max()), 3),
        "mesh_watertight": bool(mesh.is_watertight),
        "mesh_inward_normal_fraction": round(inward, 5),
    }
    for w in warnings:
        log(f"warning: {w}")

    shutil.rmtree(staging, ignore_errors=True)  # a stale one from a killed run
    staging.mkdir()
    written = ["mesh.ply", "centerline.json", "sdf.npz"]
    write_ply(mesh, staging / "mesh.ply")
    tree.save(staging / "centerline.json")
    sdf.save(staging / "sdf.npz")
    if airway.report["spacing_overridden"]:
        save_mask_nifti(airway.mask, airway.affine, staging / "airway.nii.gz",
                        "bronchopt airway, spacing " + " ".join(f"{v:g}" for v in airway.spacing))
        written.append("airway.nii.gz")
    lap("write_s")
    info = {
        "format": CASE_FORMAT,
        "source": str(Path(seg_path).resolve()),
        "frame": "world mm = the input NIfTI's affine (with --spacing applied): RAS+ per NIfTI; "
                 "mesh.ply carries 'comment SPACE=RAS'",
        "spacing_mm": airway.report["spacing_mm"],
        "spacing_overridden": airway.report["spacing_overridden"],
        "affine": np.round(airway.affine, 6).tolist(),
        "files": written + ["case.json"],
        "loading": airway.report,
        "warnings": warnings,
        "checks": checks,
        "counts": {
            "mask_voxels": int(airway.mask.sum()),
            "mesh_vertices": int(len(mesh.vertices)),
            "mesh_faces": int(len(mesh.faces)),
            "branches": len(tree.branches),
            "branches_per_generation": generations,
            "centerline_points": int(len(tree.all_points())),
            "sdf_shape": list(sdf.sdf.shape),
        },
        "config": {"mesh": asdict(mesh_config), "centerline": asdict(centerline_config)},
        "timings": timings,
        "versions": {
            "bronchopt": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "scikit-image": skimage.__version__, "trimesh": trimesh.__version__,
            "torch": torch.__version__, "platform": platform.platform(),
        },
    }
    fileio.write_json(staging / "case.json", info)
    written.append("case.json")
    _install(staging, out_dir, written)
    return info
