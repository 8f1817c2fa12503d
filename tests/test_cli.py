"""The command line: bad input gives one sentence on stderr, exit code 2, and no output files."""

import subprocess
import sys

import numpy as np

from tests.conftest import write_nifti


def run(*args):
    return subprocess.run([sys.executable, "-m", "bronchopt.cli", *map(str, args)], capture_output=True, text=True)


def test_prepare_missing_file(tmp_path):
    r = run("prepare", tmp_path / "none.nii.gz", "--out", tmp_path / "case")
    assert r.returncode == 2
    assert "no such file" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "case").exists()


def test_prepare_empty_mask_leaves_nothing(tmp_path):
    write_nifti(tmp_path / "empty.nii.gz", np.zeros((10, 10, 10), np.uint8))
    r = run("prepare", tmp_path / "empty.nii.gz", "--out", tmp_path / "case")
    assert r.returncode == 2 and "empty" in r.stderr
    assert not (tmp_path / "case").exists()


def test_prepare_unwritable_output(tmp_path):
    from tests.conftest import y_tube_mask

    mask, affine = y_tube_mask(1.0)
    write_nifti(tmp_path / "y.nii.gz", mask.astype(np.uint8), affine)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = run("prepare", tmp_path / "y.nii.gz", "--out", blocker / "case")
    assert r.returncode == 2 and "cannot write" in r.stderr and "Traceback" not in r.stderr
