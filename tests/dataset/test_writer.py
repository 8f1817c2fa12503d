"""make_dataset: layout, determinism, resumption after SIGKILL, levels, modes and bad input."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.sampling import LEVELS
from bronchopt.dataset.writer import PAIRS_HEADER, add_make_dataset_parser, make_dataset
from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA
from tests.dataset.conftest import BENCH_SETTINGS, tree_bytes

REPO = Path(__file__).resolve().parents[2]
SMALL = DEFAULT_CAMERA.resized(32, 32)


def test_layout(bench_root, phantom_case):
    meta = json.loads((bench_root / "dataset.json").read_text())
    assert meta["format"] == "bronchopt-dataset/1" and meta["mode"] == "benchmark" and meta["seed"] == 3
    assert meta["generator"]["camera"] == BENCH_SETTINGS["camera"].to_dict()
    assert meta["generator"]["sampling"]["max_trans_mm"] == 5.0
    case = bench_root / phantom_case.name
    assert sorted(p.name for p in bench_root.iterdir()) == ["dataset.json", phantom_case.name]  # no .partial left
    calib = json.loads((case / "calibration.json").read_text())
    assert calib == {**BENCH_SETTINGS["camera"].to_dict(), "depth_scale": 100.0}
    for name in ("mesh.ply", "centerline.json", "sdf.npz", "case.json"):
        assert (case / name).read_bytes() == (phantom_case / name).read_bytes()
    lines = (case / "pairs.csv").read_text().splitlines()
    assert lines[0] == PAIRS_HEADER
    frames = [int(line.split()[0]) for line in (case / "poses.txt").read_text().splitlines()
              if not line.startswith("#")]
    assert len(lines) - 1 == len(frames) == meta["counts"]["total"] > 60
    assert [int(line.split(",")[0]) for line in lines[1:]] == frames  # one pair per frame, pair_id = frame_id
    for f in frames:
        assert (case / "images" / f"{f:06d}.png").is_file() and (case / "depths" / f"{f:06d}.png").is_file()
    assert not (case / "images_init").exists()
    c = meta["cases"][0]
    assert c["counts"] == {lv: sum(line.split(",")[2] == lv for line in lines[1:]) for lv in LEVELS}
    assert sum(c["counts"].values()) == c["pairs"] == c["frames_sampled"] - c["frames_dropped"]
    assert set(c["initial_error"]) <= set(LEVELS)


def test_two_runs_give_identical_bytes_whatever_the_workers(bench_root, phantom_case, tmp_path):
    make_dataset([phantom_case], tmp_path / "again", workers=1, **BENCH_SETTINGS)
    a, b = tree_bytes(bench_root), tree_bytes(tmp_path / "again")
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_resume_after_sigkill_gives_identical_bytes(bench_root, phantom_case, tmp_path):
    out = tmp_path / "killed"
    code = ("from bronchopt.dataset.writer import make_dataset\n"
            "from bronchopt.geometry.camera import DEFAULT_CAMERA\n"
            f"make_dataset([{str(phantom_case)!r}], {str(out)!r}, mode='benchmark', seed=3, "
            "camera=DEFAULT_CAMERA.resized(128, 128), workers=2, progress=False)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, start_new_session=True)
    records = out / ".partial" / phantom_case.name
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if records.is_dir() and len(list(records.glob("*.json"))) >= 8:
            break
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)  # the run, its forkserver and its workers
    proc.wait()
    total = json.loads((bench_root / "dataset.json").read_text())["cases"][0]["frames_sampled"]
    done = len(list(records.glob("*.json")))
    assert not (out / "dataset.json").exists() and 8 <= done < total, "the run was not killed part-way"

    with pytest.raises(InputError, match="not empty"):
        make_dataset([phantom_case], out, workers=2, **BENCH_SETTINGS)
    with pytest.raises(InputError, match="other settings"):
        make_dataset([phantom_case], out, workers=2, resume=True, **{**BENCH_SETTINGS, "seed": 4})
    make_dataset([phantom_case], out, workers=2, resume=True, **BENCH_SETTINGS)
    a, b = tree_bytes(bench_root), tree_bytes(out)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    # Resuming a finished dataset changes nothing.
    make_dataset([phantom_case], out, workers=2, resume=True, **BENCH_SETTINGS)
    assert tree_bytes(out) == a


def test_all_three_levels_with_enough_frames(phantom_case, tmp_path):
    meta = make_dataset([phantom_case], tmp_path / "dense", seed=0, camera=SMALL, step_mm=0.5, progress=False)
    counts = meta["counts"]
    assert counts["total"] > 700
    assert all(counts[lv] > 0 for lv in LEVELS), counts
    # The benchmark box makes hard pairs most common and easy ones rare (about 0.5 % of the box).
    assert counts["hard"] > counts["medium"] > counts["easy"]


def test_balanced_counts_are_equal(phantom_case, tmp_path):
    meta = make_dataset([phantom_case], tmp_path / "bal", seed=1, camera=SMALL, pairs_per_case=30, balanced=True,
                        progress=False)
    assert meta["counts"] == {"easy": 10, "medium": 10, "hard": 10, "total": 30}
    pairs = load_dataset(tmp_path / "bal").pairs()
    assert [p.level for p in pairs[:6]] == ["easy", "medium", "hard"] * 2  # round-robin by frame


def test_pairs_cap_spreads_over_the_centerlines(phantom_case, bench_root, tmp_path):
    make_dataset([phantom_case], tmp_path / "cap", seed=0, camera=SMALL, pairs_per_case=9, progress=False)
    capped = load_dataset(tmp_path / "cap").pairs()
    everything = load_dataset(bench_root).pairs()
    assert len(capped) == 9
    assert len({p.branch_id for p in capped}) >= 5  # not the first 9 poses of the trachea
    assert max(p.branch_id for p in capped) == max(p.branch_id for p in everything)


def test_train_mode_writes_the_initial_views(phantom_case, tmp_path):
    meta = make_dataset([phantom_case], tmp_path / "train", mode="train", seed=0, camera=SMALL, pairs_per_case=12,
                        progress=False)
    assert meta["mode"] == "train" and meta["counts"]["total"] == 12
    sampling = meta["generator"]["sampling"]
    assert sampling["max_trans_mm"] == 10.0 and sampling["max_rot_rad"] == 0.44
    ds = load_dataset(tmp_path / "train")
    case = next(iter(ds.cases.values()))
    for p in case.pairs:
        rgb, depth = case.init_image(p.pair_id), case.init_depth(p.pair_id)
        assert rgb.shape == (32, 32, 3) and depth.shape == (32, 32) and (depth > 0).mean() > 0.99
        # A different view from the ground truth's.
        assert np.abs(depth - case.depth(p.frame_id)).mean() > 0.01


def test_bad_input(phantom_case, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot write"):
        make_dataset([phantom_case], blocker / "ds", camera=SMALL, progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        make_dataset([phantom_case], tmp_path / "full", camera=SMALL, progress=False)
    with pytest.raises(InputError, match="not an interrupted"):
        make_dataset([phantom_case], tmp_path / "full", camera=SMALL, progress=False, resume=True)
    with pytest.raises(InputError, match="not a prepared case"):
        make_dataset([tmp_path], tmp_path / "ds", camera=SMALL, progress=False)
    with pytest.raises(InputError, match="unique"):
        make_dataset([phantom_case, phantom_case], tmp_path / "ds", camera=SMALL, progress=False)
    with pytest.raises(InputError, match="mode"):
        make_dataset([phantom_case], tmp_path / "ds", mode="test", progress=False)
    with pytest.raises(InputError, match="--pairs"):
        make_dataset([phantom_case], tmp_path / "ds", pairs_per_case=0, progress=False)
    with pytest.raises(InputError, match="max-rot-rad"):
        make_dataset([phantom_case], tmp_path / "ds", max_rot_rad=float("nan"), progress=False)
    assert not (tmp_path / "ds").exists()


def test_cli_functions(phantom_case, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="bronchopt")
    add_make_dataset_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["make-dataset", str(phantom_case), "--out", str(tmp_path / "cli"), "--size", "24", "20",
                              "--pairs", "6", "--balanced", "--workers", "1", "--seed", "5"])
    args.func(args)
    assert "6 pairs" in capsys.readouterr().out
    meta = json.loads((tmp_path / "cli" / "dataset.json").read_text())
    assert meta["generator"]["camera"]["width"] == 24 and meta["generator"]["camera"]["height"] == 20
    assert meta["counts"] == {"easy": 2, "medium": 2, "hard": 2, "total": 6} and meta["seed"] == 5
    args = parser.parse_args(["make-dataset", str(phantom_case), "--out", str(tmp_path / "cli2"), "--size", "4", "4"])
    with pytest.raises(InputError, match="at least 8"):
        args.func(args)


def test_a_run_stopped_in_its_pool_removes_the_temporary_files_of_frames_and_records(tmp_path, monkeypatch):
    """A worker killed mid-write leaves `.<name>.<random>.tmp<suffix>` beside a frame's files (the case's
    folder) or beside its record (`.partial/<case>/`); when the pool stops the run, both are removed and
    finished files are kept. (The slow signal test saw a record's left behind once.)"""
    import contextlib

    from bronchopt.dataset import writer

    job = writer._CaseJob(index=0, name="ph3", src=tmp_path / "src", out=tmp_path / "d" / "ph3")
    records = writer._record_dir(job.out)
    assert records == tmp_path / "d" / ".partial" / "ph3"
    left = [job.out / "images" / ".000008.x1.tmp.png", records / ".000008.h8c3og5_.tmp.json"]
    kept = [job.out / "images" / "000007.png", records / "000007.json"]

    @contextlib.contextmanager
    def killed_pool(*args, **kwargs):  # the workers wrote, then the run was stopped
        for p in left + kept:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"x")
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(writer, "quiet_pool", killed_pool)
    tasks = [object(), object()]
    with pytest.raises(KeyboardInterrupt):
        writer._run_tasks(tasks, job, None, 2, bar=None)
    assert not any(p.exists() for p in left) and all(p.is_file() for p in kept)
