"""A prepared case: the files `bronchopt prepare` writes for one airway, and loading them back.

    <case>/mesh.ply         lumen surface, normals into the lumen, world mm
    <case>/centerline.json  the airway tree (anatomy/tree.py)
    <case>/sdf.npz          signed distance field, negative inside, with its grid->world affine
    <case>/case.json        source, spacing used, checks, counts, timings, versions (written last)
"""

from __future__ import annotations

import json
import platform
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
from bronchopt.anatomy.centerline import CenterlineConfig, extract_centerline
from bronchopt.anatomy.io import ROUNDNESS_WARN_ASPECT, AirwayMask, cross_section_aspect, load_airway
from bronchopt.anatomy.mesh import MeshConfig, extract_mesh, inward_normal_fraction, write_ply
from bronchopt.anatomy.sdf import SDFGrid, compute_sdf
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.errors import InputError

CASE_FILES = ("mesh.ply", "centerline.json", "sdf.npz", "case.json")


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
    """Load a prepared case; a missing or unreadable file is an `InputError` naming it."""
    case_dir = Path(case_dir)
    for name in CASE_FILES:
        if not (case_dir / name).is_file():
            raise InputError(f"{case_dir}: not a prepared case ({name} is missing); run `bronchopt prepare` first.")
    try:
        mesh = trimesh.load(case_dir / "mesh.ply", process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for a corrupt file
        raise InputError(f"{case_dir / 'mesh.ply'}: cannot read the mesh ({e}).") from None
    try:
        tree = AirwayTree.load(case_dir / "centerline.json")
        info = json.loads((case_dir / "case.json").read_text())
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{case_dir}: malformed centerline.json or case.json ({e}).") from None
    return Case(root=case_dir, mesh=mesh, tree=tree, sdf=SDFGrid.load(case_dir / "sdf.npz"), info=info)


def trachea_aspect(airway: AirwayMask, tree: AirwayTree) -> float:
    """Median aspect ratio of the trachea's cross-section at 25 %, 50 % and 75 % of its length."""
    trachea = tree.by_id()[tree.root]
    p = trachea.points
    n = len(p)
    if n < 8:
        return float("nan")
    ratios = []
    for f in (0.25, 0.5, 0.75):
        i = int(f * (n - 1))
        lo, hi = max(i - 4, 0), min(i + 4, n - 1)
        r = float(np.median(trachea.radius))
        ratios.append(cross_section_aspect(airway.mask, airway.affine, p[i], p[hi] - p[lo], r))
    return float(np.nanmedian(ratios))



def prepare_case(
    seg_path: str | Path,
    out_dir: str | Path,
    spacing: tuple[float, float, float] | None = None,
    labels: list[int] | None = None,
    mesh_config: MeshConfig = MeshConfig(),
    centerline_config: CenterlineConfig = CenterlineConfig(),
    log=print,
) -> dict:
    """Turn an airway segmentation into a prepared case folder; returns the case.json content.

    All checks run before the first file is written, so a failure leaves no partial case.
    """
    out_dir = Path(out_dir)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        timings[name] = round(now - t0, 3)
        t0 = now

    airway = load_airway(seg_path, labels=labels, spacing=spacing)
    lap("load_s")
    if airway.report["dropped_component_sizes"]:
        d = airway.report["dropped_component_sizes"]
        log(f"kept the largest component ({airway.report['voxels_kept']} voxels); dropped {len(d)} smaller "
            f"one(s) of {', '.join(map(str, d[:8]))}{' ...' if len(d) > 8 else ''} voxels")
    fileio.ensure_writable_dir(out_dir)
    sdf = compute_sdf(airway.mask, airway.affine)
    lap("sdf_s")
    tree = extract_centerline(airway.mask, sdf, centerline_config)
    lap("centerline_s")
    aspect = trachea_aspect(airway, tree)
    warnings = list(airway.warnings)
    if not np.isfinite(aspect) or aspect > ROUNDNESS_WARN_ASPECT:
        warnings.append(
            f"the trachea's cross-section is far from round (aspect {aspect:.2f}:1, expected <= "
            f"{ROUNDNESS_WARN_ASPECT}); the header's voxel spacing "
            f"{airway.report['header_spacing_mm']} may be wrong for the array axes - check it, or pass --spacing"
        )
    mesh = extract_mesh(airway.mask, airway.affine, mesh_config)
    lap("mesh_s")

    trachea = tree.by_id()[tree.root]
    cl_sdf = sdf.sample(tree.all_points())
    inward = inward_normal_fraction(mesh, sdf.sample)
    generations = np.bincount([b.generation for b in tree.branches]).tolist()
    checks = {
        "trachea_aspect": round(aspect, 3),
        "trachea_roundness_ok": bool(np.isfinite(aspect) and aspect <= ROUNDNESS_WARN_ASPECT),
        "trachea_width_mm": round(2.0 * float(np.median(trachea.radius)), 2),
        "trachea_length_mm": round(trachea.length, 2),
        "centerline_inside_fraction": round(float(np.mean(cl_sdf < 0)), 5),
        "centerline_max_sdf_mm": round(float(cl_sdf.max()), 3),
        "mesh_watertight": bool(mesh.is_watertight),
        "mesh_inward_normal_fraction": round(inward, 5),
    }
    for w in warnings:
        log(f"warning: {w}")

    write_ply(mesh, out_dir / "mesh.ply")
    tree.save(out_dir / "centerline.json")
    sdf.save(out_dir / "sdf.npz")
    lap("write_s")
    info = {
        "format": "bronchopt-case/1",
        "source": str(Path(seg_path).resolve()),
        "spacing_mm": airway.report["spacing_mm"],
        "spacing_overridden": airway.report["spacing_overridden"],
        "affine": np.round(airway.affine, 6).tolist(),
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
    fileio.write_json(out_dir / "case.json", info)
    return info
