"""Hostile datasets and make-dataset inputs (issue 12): one sentence naming the file, exit 2, nothing
half-written; truncation of every dataset file kind at random offsets (fixed seeds)."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from bronchopt.cli import main
from bronchopt.dataset.reader import load_dataset
from bronchopt.errors import InputError
from tests.faults.ds_tiny import ds_build, ds_case_dir, ds_linked_copy, ds_replace


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return ds_build(tmp_path_factory)


def _read_everything(root):
    """Open the dataset and decode every PNG, as an evaluation would."""
    data = load_dataset(root)
    for case in data.cases.values():
        for frame_id in case.poses:
            case.image(frame_id)
            case.depth(frame_id)


# file kind -> path inside the dataset (relative to the case folder unless it starts with "/")
_KINDS = {
    "dataset.json": "/dataset.json",
    "calibration.json": "calibration.json",
    "poses.txt": "poses.txt",
    "pairs.csv": "pairs.csv",
    "image png": "images/*",
    "depth png": "depths/*",
}


@pytest.mark.parametrize("kind", list(_KINDS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_truncation_at_random_offsets_names_the_file(ds, tmp_path, kind, seed):
    root = ds_linked_copy(ds["bench"], tmp_path / "d")
    rel = _KINDS[kind]
    if rel.startswith("/"):
        path = root / rel[1:]
    elif rel.endswith("*"):
        files = sorted((ds_case_dir(root) / rel[:-2]).iterdir())
        path = files[np.random.default_rng(seed).integers(len(files))]
    else:
        path = ds_case_dir(root) / rel
    data = path.read_bytes()
    cut = int(np.random.default_rng([seed, len(data)]).integers(0, len(data)))
    ds_replace(path, data[:cut])
    with pytest.raises(InputError) as e:
        _read_everything(root)
    assert path.name in str(e.value) and "\n" not in str(e.value)


def test_pairs_csv_cut_at_a_line_end_is_incomplete(ds, tmp_path):
    """Before: 5 of 20 pairs scored, exit 0. Now the count is checked against dataset.json."""
    root = ds_linked_copy(ds["bench"], tmp_path / "d")
    path = ds_case_dir(root) / "pairs.csv"
    lines = path.read_text().splitlines(keepends=True)
    ds_replace(path, "".join(lines[:6]).encode())
    with pytest.raises(InputError, match=r"pairs.csv: 5 pairs, but .*dataset.json counts 20"):
        load_dataset(root)


def test_an_image_of_the_wrong_size_is_refused_at_load(ds, tmp_path):
    from bronchopt.images import encode_png

    root = ds_linked_copy(ds["bench"], tmp_path / "d")
    path = sorted((ds_case_dir(root) / "images").iterdir())[3]
    ds_replace(path, encode_png(np.zeros((128, 128, 3), np.uint8)))
    with pytest.raises(InputError, match=r"128 x 128 pixels, calibration.json says 64 x 64"):
        load_dataset(root)
    ds_replace(path, encode_png(np.zeros((64, 64), np.uint16)))  # a depth map where an image belongs
    with pytest.raises(InputError, match="expected an 8-bit RGB PNG"):
        load_dataset(root)


def test_dataset_writes_init_poses_copies_and_the_phantom_flag(ds):
    from bronchopt.geometry.tum import read_tum

    case_dir = ds_case_dir(ds["bench"])
    ids, T = read_tum(case_dir / "init_poses.txt")
    data = load_dataset(ds["bench"])
    pairs = data.cases[case_dir.name].pairs
    assert [int(i) for i in ids] == [p.pair_id for p in pairs]
    np.testing.assert_array_equal(T.numpy(), np.stack([p.T_init for p in pairs]))
    for name in ("mesh.ply", "centerline.json", "sdf.npz", "case.json"):
        assert (case_dir / name).stat().st_ino != (ds["case"] / name).stat().st_ino, f"{name} is a hard link"
        assert (case_dir / name).read_bytes() == (ds["case"] / name).read_bytes()
    entry = data.meta["cases"][0]
    assert entry["phantom"] is True and entry["segmentation"] == str(ds["nifti"].resolve())


def test_a_segmentation_that_is_no_phantom_is_recorded_as_such(ds, tmp_path):
    import shutil

    from bronchopt.dataset.writer import anatomy_source

    case = tmp_path / "case"
    shutil.copytree(ds["case"], case)
    seg = tmp_path / "patient.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.uint8), np.eye(4)), str(seg))
    info = json.loads((case / "case.json").read_text())
    (case / "case.json").write_text(json.dumps({**info, "source": str(seg)}))
    assert anatomy_source(case) == (str(seg), False)
    seg.unlink()
    assert anatomy_source(case) == (str(seg), None)  # moved away: unknown


def test_junk_mesh_leaves_nothing_and_a_plain_rerun_works(ds, tmp_path, capsys):
    import shutil

    case = tmp_path / "ph3"
    shutil.copytree(ds["case"], case)
    good = (case / "mesh.ply").read_bytes()
    (case / "mesh.ply").write_bytes(b"ply\nformat ascii 1.0\njunk junk\n")
    out = tmp_path / "out"
    assert main(["make-dataset", str(case), "--out", str(out), "--size", "32", "32", "--pairs", "3",
                 "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert len([l for l in err.splitlines() if "error:" in l]) == 1 and "mesh.ply" in err and "Traceback" not in err
    assert not out.exists()
    (case / "mesh.ply").write_bytes(good)
    assert main(["make-dataset", str(case), "--out", str(out), "--size", "32", "32", "--pairs", "3",
                 "--workers", "1"]) == 0
    assert (out / "dataset.json").is_file() and not (out / ".partial").exists()


@pytest.mark.parametrize("name, damage", [
    ("sdf.npz", lambda b: b[: len(b) // 2]),
    ("centerline.json", lambda b: b'{"branches": [{"id": 0}]}'),
])
def test_bad_case_files_give_one_sentence_and_leave_nothing(ds, tmp_path, capsys, name, damage):
    import shutil

    case = tmp_path / "ph3"
    shutil.copytree(ds["case"], case)
    (case / name).write_bytes(damage((case / name).read_bytes()))
    out = tmp_path / "out"
    rc = main(["make-dataset", str(case), "--out", str(out), "--size", "32", "32", "--pairs", "3", "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and name in err and "Traceback" not in err
    assert not out.exists()
