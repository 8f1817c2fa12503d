"""Hostile input to `bronchopt prepare` / `phantom` (issue 12): every row ends with exit 2 and one
sentence on stderr (no traceback) and leaves nothing half-written; every file kind read back from a
case is validated, truncated at random offsets (fixed seeds)."""

from __future__ import annotations

import gzip
import json
import struct
import subprocess
import sys
import textwrap

import nibabel as nib
import numpy as np
import pytest

from bronchopt.anatomy.io import load_airway
from bronchopt.anatomy.mesh import load_mesh
from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.anatomy.tree import AirwayTree
from bronchopt.case import OWN_FILES, load_case, load_case_info
from bronchopt.cli import main
from bronchopt.errors import InputError
from tests.conftest import REPO, write_nifti
from tests.faults.conftest import tube


def cli(capsys, *argv) -> tuple[int, str]:
    """Run the CLI in process: (exit code, stderr). An exception other than InputError fails the test."""
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def one_sentence(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _float_map(tmp_path):
    rng = np.random.default_rng(0)
    m = tube()
    data = np.where(m, rng.uniform(0.6, 1.0, m.shape), rng.uniform(0.0, 0.4, m.shape)).astype(np.float32)
    return write_nifti(tmp_path / "prob.nii.gz", data, np.eye(4))


def _bad_affine(tmp_path, value):
    """The tube with the first entry of the sform's x row set to `value` (patched in the header bytes:
    nibabel would recompute a NaN affine on save)."""
    img = nib.Nifti1Image(tube().astype(np.uint8), np.eye(4))
    img.set_sform(np.eye(4), code=1)
    img.set_qform(np.eye(4), code=0)
    raw = bytearray(img.header.binaryblock + b"\0" * 4 + np.asarray(img.dataobj).tobytes(order="F"))
    struct.pack_into("<f", raw, 280, value)  # srow_x[0]
    p = tmp_path / "aff.nii.gz"
    p.write_bytes(gzip.compress(bytes(raw), compresslevel=1))
    return p


ROWS = [  # (id, make input -> path, extra args, words the sentence must contain)
    ("spacing-50", lambda t, p: p, ["--spacing", "50", "50", "50"], "outside the accepted 0.05-5.0 mm"),
    ("spacing-5-trachea-too-wide", lambda t, p: p, ["--spacing", "5", "5", "5"], "mm wide, outside the human 8-35 mm"),
    ("spacing-nan", lambda t, p: p, ["--spacing", "1", "nan", "1"], "outside the accepted"),
    ("float-probability-map", lambda t, p: _float_map(t), [], "--threshold T"),
    ("nan-affine", lambda t, p: _bad_affine(t, np.nan), [], "NaN or infinite"),
    ("singular-affine", lambda t, p: _bad_affine(t, 0.0), [], "singular"),
    ("absent-label", lambda t, p: write_nifti(t / "lab.nii.gz", tube().astype(np.uint8) * 2, np.eye(4)),
     ["--label", "1", "2", "9"], "label(s) 1, 9 asked for"),
    ("label-and-threshold", lambda t, p: p, ["--label", "1", "--threshold", "0.5"], "exclude each other"),
    ("ct-not-mask", lambda t, p: write_nifti(
        t / "ct.nii.gz", np.random.default_rng(1).integers(-1000, 400, (40, 40, 40)).astype(np.int16), np.eye(4)),
     [], "distinct values"),
    ("folder-as-input", lambda t, p: t, [], "is a folder"),
]


@pytest.mark.parametrize("make, extra, words", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_prepare_row_is_one_sentence_and_writes_nothing(tmp_path, capsys, prep_tube, make, extra, words):
    seg = make(tmp_path, prep_tube)
    out = tmp_path / "case"
    rc, err = cli(capsys, "prepare", seg, "--out", out, *extra)
    assert rc == 2
    assert words in one_sentence(err)
    assert not out.exists()


def test_float_map_with_threshold_prepares(tmp_path, capsys):
    rc, err = cli(capsys, "prepare", _float_map(tmp_path), "--out", tmp_path / "case", "--threshold", "0.5")
    assert rc == 0, err
    info = json.loads((tmp_path / "case" / "case.json").read_text())
    assert info["loading"]["threshold"] == 0.5 and info["loading"]["dropped_components"] == 0


def test_non_empty_out_refused_then_overwrite_replaces_only_own_files(tmp_path, capsys, prep_tube):
    out = tmp_path / "case"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc, err = cli(capsys, "prepare", prep_tube, "--out", out)
    assert rc == 2 and "--overwrite" in one_sentence(err)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    # With --overwrite: the case appears, a stale own file of an earlier --spacing run goes, the user's stays.
    (out / "airway.nii.gz").write_bytes(b"stale")
    (out / "mesh.ply").write_bytes(b"stale")
    rc, err = cli(capsys, "prepare", prep_tube, "--out", out, "--overwrite")
    assert rc == 0, err
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "airway.nii.gz").exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(["notes.txt", "mesh.ply", "centerline.json", "sdf.npz",
                                                            "case.json"])
    load_case(out)
    assert set(json.loads((out / "case.json").read_text())["files"]) <= set(OWN_FILES)


def test_failed_overwrite_keeps_the_previous_case(tmp_path, capsys, prep_case, prep_tube):
    import shutil

    out = tmp_path / "case"
    shutil.copytree(prep_case, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    rc, err = cli(capsys, "prepare", prep_tube, "--out", out, "--overwrite", "--spacing", "5", "5", "5")
    assert rc == 2 and "mm wide" in one_sentence(err)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_phantom_out_is_a_folder(tmp_path, capsys):
    rc, err = cli(capsys, "phantom", "--out", tmp_path)
    assert rc == 2 and "must be a .nii or .nii.gz" in one_sentence(err)
    (tmp_path / "x.nii.gz").mkdir()
    rc, err = cli(capsys, "phantom", "--out", tmp_path / "x.nii.gz")
    assert rc == 2 and "is a folder" in one_sentence(err)
    assert [p.name for p in tmp_path.iterdir()] == ["x.nii.gz"] and not any((tmp_path / "x.nii.gz").iterdir())


@pytest.mark.parametrize("args, words", [(["--voxel-size", "0.01"], "0.05-5.0 mm"), (["--generations", "40"], "1 to 12")])
def test_phantom_bad_settings(tmp_path, capsys, args, words):
    rc, err = cli(capsys, "phantom", "--out", tmp_path / "p.nii.gz", *args)
    assert rc == 2 and words in one_sentence(err)
    assert not any(tmp_path.iterdir())


# ----------------------------------------------------------------------------------------------
# memory: hostile inputs under a 4 GB address-space limit, in a child process

_CHILD = textwrap.dedent("""
    import contextlib, io, json, resource, sys
    resource.setrlimit(resource.RLIMIT_AS, (4 * 2**30, 4 * 2**30))
    from bronchopt.cli import main
    out = []
    for argv in json.loads(sys.argv[1]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            rc = main(argv)
        out.append([rc, err.getvalue()])
    print(json.dumps(out))
""")


def _oversized_header(path):
    """A 14-byte-per-voxel-free lie: the header declares 2048^3 float64 voxels, the file holds none."""
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((2048, 2048, 2048))
    hdr.set_data_dtype(np.float64)
    with gzip.open(path, "wb") as f:
        f.write(hdr.binaryblock + b"\0" * 4)
    return path


def _grid_bomb(path, depth: int = 256):
    """A 6-connected staircase from corner to corner of a 512 x 512 x `depth` volume: its bounding box
    (plus margin) exceeds the working grid for depth >= 250."""
    data = np.zeros((512, 512, depth), np.uint8)
    end = np.array([511, 511, depth - 1])
    p = np.zeros(3, int)
    steps = int(end.sum())
    for n in range(1, steps + 1):  # step along the axis that lags furthest behind the straight line
        k = int(np.argmax(end * n / steps - p))
        p[k] += 1
        data[tuple(p)] = 1
    data[0, 0, 0] = 1
    write_nifti(path, data, np.eye(4))
    return path


def _gzip_bomb(path):
    """A valid header for 256^3 uint8 (16 MiB of zeros: an empty mask) followed by 4 GiB more zeros in
    further gzip members (4 MB on disk): the reader must stop at what the header declares."""
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((256, 256, 256))
    hdr.set_data_dtype(np.uint8)
    member = gzip.compress(hdr.binaryblock + b"\0" * 4 + b"\0" * (256**3), compresslevel=1)
    tail = gzip.compress(b"\0" * (1 << 24), compresslevel=9)
    path.write_bytes(member + tail * 256)
    return path


def test_hostile_inputs_stay_under_4_gb(tmp_path, prep_tube):
    mask = tube()
    big = np.zeros((80, 80, 160), np.uint8)
    big[10:70, 20:60, 25:135] = mask
    write_nifti(tmp_path / "m80.nii.gz", big, np.eye(4))
    runs = [
        ["prepare", str(tmp_path / "m80.nii.gz"), "--out", str(tmp_path / "a"), "--spacing", "50", "50", "50"],
        ["prepare", str(tmp_path / "m80.nii.gz"), "--out", str(tmp_path / "b"), "--spacing", "5", "5", "5"],
        ["prepare", str(_oversized_header(tmp_path / "huge.nii.gz")), "--out", str(tmp_path / "c")],
        ["prepare", str(_grid_bomb(tmp_path / "stair.nii.gz")), "--out", str(tmp_path / "d")],
        ["prepare", str(_gzip_bomb(tmp_path / "bomb.nii.gz")), "--out", str(tmp_path / "e")],
    ]
    r = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(runs)], capture_output=True, text=True, cwd=REPO,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    results = json.loads(r.stdout.strip().splitlines()[-1])
    words = ["outside the accepted", "mm wide", "above the bound", "grid", "empty"]
    for (rc, err), w, argv in zip(results, words, runs):
        assert rc == 2 and w in one_sentence(err), (argv, err)
    assert not any((tmp_path / d).exists() for d in "abcde")


# ----------------------------------------------------------------------------------------------
# every file read: truncated at random offsets (fixed seeds), and junk


def _cuts(n: int, seed: int, k: int = 6) -> list[int]:
    rng = np.random.default_rng(seed)
    return sorted({0, 1, n - 2, *rng.integers(2, n - 2, k).tolist()})


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii"])
def test_truncated_nifti(tmp_path, prep_tube, suffix):
    raw = gzip.decompress(prep_tube.read_bytes()) if suffix == ".nii" else prep_tube.read_bytes()
    for cut in _cuts(len(raw), seed=12):
        p = tmp_path / f"cut{cut}{suffix}"
        p.write_bytes(raw[:cut])
        with pytest.raises(InputError) as e:
            load_airway(p)
        assert str(p) in str(e.value) and ("truncated" in str(e.value) or "not a NIfTI" in str(e.value)
                                           or "corrupt" in str(e.value)), (cut, e.value)


def test_corrupt_gzip_nifti(tmp_path, prep_tube):
    raw = bytearray(prep_tube.read_bytes())
    rng = np.random.default_rng(7)
    for k in range(4):
        bad = bytearray(raw)
        at = int(rng.integers(20, len(raw) - 20))
        bad[at:at + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        p = tmp_path / f"flip{k}.nii.gz"
        p.write_bytes(bytes(bad))
        try:
            load_airway(p)  # a flip inside the data may still decode (gzip's CRC then fails) ...
        except InputError as e:
            assert str(p) in str(e)


READERS = {
    "mesh.ply": load_mesh,
    "centerline.json": AirwayTree.load,
    "sdf.npz": SDFGrid.load,
    "case.json": load_case_info,
}


@pytest.mark.parametrize("name", list(READERS))
def test_truncated_case_files(tmp_path, prep_case, name):
    raw = (prep_case / name).read_bytes()
    for cut in _cuts(len(raw), seed=len(name)):
        p = tmp_path / name
        p.write_bytes(raw[:cut])
        with pytest.raises(InputError) as e:
            READERS[name](p)
        assert str(p) in str(e.value), (cut, e.value)
    p.write_bytes(b"\x00junk" * 50)
    with pytest.raises(InputError, match=str(p)):
        READERS[name](p)


def test_load_case_names_the_bad_file(tmp_path, prep_case):
    import shutil

    for name in READERS:
        case = tmp_path / name.replace(".", "_")
        shutil.copytree(prep_case, case)
        (case / name).write_bytes((case / name).read_bytes()[:200])
        with pytest.raises(InputError, match=str(case / name)):
            load_case(case)


@pytest.mark.parametrize("tree, words", [
    ({"branches": []}, "'root'"),
    ({"root": 0, "branches": []}, "no branches"),
    ({"root": 0, "branches": [{"id": 0}]}, "lacks one of"),
    ({"root": 0, "branches": [{"id": 0, "parent": None, "generation": 0, "points": [[0, 0, 0]],
                               "radius": [1, 2]}]}, "1 points but 2 radii"),
    ({"root": 0, "branches": [{"id": 0, "parent": None, "generation": 0, "points": [[0, 0, "x"]],
                               "radius": [1]}]}, "not numbers"),
    ({"root": 0, "branches": [{"id": 0, "parent": None, "generation": 0, "points": [[0, 0, float("nan")]],
                               "radius": [1]}]}, "NaN"),
    ({"root": 0, "branches": [{"id": 0, "parent": 1, "generation": 0, "points": [[0, 0, 0]], "radius": [1]},
                              {"id": 1, "parent": 0, "generation": 1, "points": [[0, 0, 0]], "radius": [1]}]},
     "root 0 is not"),
    ({"root": 0, "branches": [{"id": 0, "parent": None, "generation": 0, "points": [[0, 0, 0]], "radius": [1]},
                              {"id": 1, "parent": 7, "generation": 1, "points": [[0, 0, 0]], "radius": [1]}]},
     "parent 7 does not exist"),
])
def test_malformed_centerline(tmp_path, tree, words):
    p = tmp_path / "centerline.json"
    p.write_text(json.dumps(tree))
    with pytest.raises(InputError) as e:
        AirwayTree.load(p)
    assert str(p) in str(e.value) and words in str(e.value)
