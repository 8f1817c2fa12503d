"""Lumen surface from a binary airway mask: marching cubes, non-shrinking smoothing, decimation.

The surface is oriented so that face normals (winding) and vertex normals point INTO the lumen,
i.e. toward a camera inside the airway. Vertices are in world mm: the frame of the source NIfTI's
affine, which NIfTI defines as RAS+ (+x = Right, +y = Anterior, +z = Superior). The PLY header says so with the line `comment SPACE=RAS`, the tag
3D Slicer (>= 4.11) looks for in a PLY's comments; without it Slicer assumes LPS and shows the mesh
mirrored in x and y against the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure

from bronchopt.anatomy.io import voxel_to_world
from bronchopt.errors import InputError

PLY_SPACE_COMMENT = b"comment SPACE=RAS"
"""The header line 3D Slicer reads for a PLY's coordinate system (vtkMRMLModelStorageNode: a comment
containing `SPACE=RAS` or `SPACE=LPS`)."""
MAX_MESH_FACES = 20_000_000
"""A `mesh.ply` declaring more faces than this is refused before it is read."""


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
    """Binary PLY with vertex normals (into the lumen) and the `comment SPACE=RAS` header line, atomically."""
    from bronchopt.fileio import atomic_path

    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
    first = data.index(b"\n", data.index(b"format")) + 1
    data = data[:first] + PLY_SPACE_COMMENT + b"\n" + data[first:]
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _ply_header(path, head: bytes) -> dict:
    """Element counts and comments of a PLY header; an `InputError` naming `path` if it is not one."""
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY mesh (no 'ply ... end_header' header).")
    counts, comments = {}, []
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if len(words) >= 3 and words[0] == "element":
            try:
                counts[words[1]] = int(words[2])
            except ValueError:
                raise InputError(f"{path}: corrupt PLY header (element line {line!r}).") from None
        elif words[:1] == ["comment"]:
            comments.append(line[len("comment"):].strip())
    return {"counts": counts, "comments": comments}


def load_mesh(path) -> trimesh.Trimesh:
    """Read a case's `mesh.ply` (world mm), checked: a PLY header, at most `MAX_MESH_FACES`, exactly the
    vertices and triangles the header declares (a truncated file fails), finite vertices, face indices
    in range.

    Raises:
        InputError: one sentence naming the file and what is wrong with it.
    """
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file.")
    try:
        with open(path, "rb") as f:
            head = f.read(8192)
    except OSError as e:
        raise InputError(f"{path}: cannot read it ({e.strerror or e}).") from None
    header = _ply_header(path, head)
    n_v, n_f = header["counts"].get("vertex", 0), header["counts"].get("face", 0)
    if n_v < 4 or n_f < 4:
        raise InputError(f"{path}: the mesh is empty ({n_v} vertices, {n_f} faces).")
    if n_f > MAX_MESH_FACES or n_v > 3 * MAX_MESH_FACES:
        raise InputError(f"{path}: the mesh declares {n_f} faces, above the bound of {MAX_MESH_FACES}.")
    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for a corrupt file
        raise InputError(f"{path}: cannot read the mesh ({type(e).__name__}: {e}).") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) != n_v or len(mesh.faces) != n_f:
        got = (len(mesh.vertices), len(mesh.faces)) if isinstance(mesh, trimesh.Trimesh) else (0, 0)
        raise InputError(f"{path}: the mesh is truncated or corrupt ({got[0]} vertices and {got[1]} triangles "
                         f"read of the {n_v} and {n_f} its header declares).")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{path}: the mesh has NaN or infinite vertex coordinates.")
    if mesh.faces.min() < 0 or mesh.faces.max() >= n_v:
        raise InputError(f"{path}: the mesh has face indices outside its {n_v} vertices.")
    return mesh


def ply_space(path) -> str | None:
    """The coordinate system a PLY's header comments declare ("RAS" or "LPS", as 3D Slicer reads them), or None."""
    with open(path, "rb") as f:
        head = f.read(8192)
    for c in _ply_header(path, head)["comments"]:
        for space in ("RAS", "LPS"):
            if f"SPACE={space}" in c:
                return space
    return None
