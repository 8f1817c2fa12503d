"""A small prepared phantom and one short simulated sequence of it, shared by the sequence tests."""

from __future__ import annotations

import pytest

from bronchopt.geometry.camera import DEFAULT_CAMERA

# 2 s at 8 fps, 64 x 64: 16 frames, enough for the loop, the metrics (RPE over 1 s) and the video.
SMALL_SEQUENCE = dict(seconds=2.0, fps=8.0, camera=DEFAULT_CAMERA.resized(64, 64))


@pytest.fixture(scope="session")
def seq_case_dir(tmp_path_factory):
    from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
    from bronchopt.case import prepare_case

    root = tmp_path_factory.mktemp("seq_phantom")
    nifti, _ = write_phantom(generate_phantom(4, PhantomConfig(generations=3, voxel_size_mm=0.8)), root / "a.nii.gz")
    prepare_case(nifti, root / "phantom4", log=lambda *a, **k: None)
    return root / "phantom4"


@pytest.fixture(scope="session")
def small_sequence(seq_case_dir, tmp_path_factory):
    from bronchopt.sequence.simulate import SequenceConfig, simulate_sequence

    out = tmp_path_factory.mktemp("seq") / "seq"
    simulate_sequence(seq_case_dir, out, SequenceConfig(seed=1, **SMALL_SEQUENCE), progress=False)
    return out
