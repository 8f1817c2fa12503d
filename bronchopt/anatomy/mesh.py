"""Lumen surface from a binary airway mask: marching cubes, non-shrinking smoothing, decimation.

The surface is oriented so that face normals (winding) and vertex normals point INTO the lumen,
i.e. toward a camera inside the airway. Vertices are in world mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure

from bronchopt.anatomy.io import voxel_to_world


@dataclass(frozen=True)
class MeshConfig:
    """How the lumen surface is extracted.

    Attributes:
        presmooth_sigma_vox: Gaussian blur of the binary mask before marching cubes (voxels); removes
            the voxel staircase while keeping the 0.5 iso-level at the mask boundary.
        taubin_iterations: Taubin (lambda/mu) smoothing passes, which do not shrink the surface.
        max_faces: decimate (quadric) to at most this many triangles; 0 keeps all.
    """

    presmooth_sigma_vox: float = 0.6
    taubin_iterations: int = 10
    max_faces: int = 200_000


def extract_mesh(mask: np.ndarray, affine: np.ndarray, config: MeshConfig = MeshConfig()) -> trimesh.Trimesh:
    """Lumen surface of `mask` (I, J, K) bool in world mm, normals into the lumen.

    The mask must have a background margin on every side so the surface is closed.
    """
    field = mask.astype(np.float32)
    if config.presmooth_sigma_vox > 0:
        field = ndimage.gaussian_filter(field, config.presmooth_sigma_vox)
    verts, faces, _, _ = measure.marching_cubes(field, level=0.5)
    mesh = trimesh.Trimesh(vertices=voxel_to_world(affine, verts), faces=faces, process=True)
    if config.taubin_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=config.taubin_iterations)
    if config.max_faces and len(mesh.faces) > config.max_faces:
        mesh = mesh.simplify_quadric_decimation(face_count=config.max_faces)
    orient_into_lumen(mesh)
    return mesh


def orient_into_lumen(mesh: trimesh.Trimesh) -> None:
    """Flip the winding in place if needed so that normals point into the enclosed volume (the lumen).

    For a closed surface whose normals point inward the signed volume is negative.
    """
    trimesh.repair.fix_winding(mesh)
    if mesh.volume > 0:
        mesh.invert()
    mesh._cache.clear()


def inward_normal_fraction(mesh: trimesh.Trimesh, sdf_fn, eps_mm: float = 0.3) -> float:
    """Share of faces whose normal points into the lumen, judged by the SDF: a step `eps_mm` along the
    normal from the face centre must go more negative than a step against it.

    `sdf_fn` maps world points (N, 3) mm to signed distances (N,) mm, negative inside.
    """
    c = mesh.triangles_center
    n = mesh.face_normals
    return float(np.mean(sdf_fn(c + eps_mm * n) < sdf_fn(c - eps_mm * n)))


def write_ply(mesh: trimesh.Trimesh, path) -> None:
    """Binary PLY with vertex normals (into the lumen), written atomically."""
    from bronchopt.fileio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True))
