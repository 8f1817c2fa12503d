"""The demo's fly-through on a small phantom: poses inside the lumen, looking distally, one sheet."""

from __future__ import annotations

import numpy as np
from PIL import Image

from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
from bronchopt.case import load_case, prepare_case
from bronchopt.demo import flythrough_poses, render_contact_sheet


def test_flythrough_contact_sheet(tmp_path):
    phantom = generate_phantom(3, PhantomConfig(generations=3, voxel_size_mm=0.8))
    nifti, _ = write_phantom(phantom, tmp_path / "airway.nii.gz")
    prepare_case(nifti, tmp_path / "case", log=lambda *a, **k: None)
    case = load_case(tmp_path / "case")

    views = flythrough_poses(case.tree, n_views=6)
    T = np.stack([v[0] for v in views])
    assert (case.sdf.sample(T[:, :3, 3]) < 0).all()  # every camera centre inside the lumen
    # Successive views move forward along the path, and each looks along its direction of travel.
    steps = np.diff(T[:, :3, 3], axis=0)
    assert (np.einsum("ij,ij->i", steps, T[:-1, :3, 2]) > 0).all()
    assert [v[1].generation for v in views] == sorted(v[1].generation for v in views)

    poses = render_contact_sheet(tmp_path / "case", tmp_path / "sheet.png", n_views=6)
    assert len(poses) == 6
    sheet = np.asarray(Image.open(tmp_path / "sheet.png").convert("RGB"))
    assert sheet.shape[1] > sheet.shape[0] > 300
    assert sheet.std() > 20  # not a blank canvas
