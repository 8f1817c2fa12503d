"""`bronchopt evaluate` end to end on a small phantom benchmark."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
from bronchopt.case import prepare_case
from bronchopt.cli import main
from bronchopt.dataset.reader import load_dataset
from bronchopt.dataset.writer import make_dataset
from bronchopt.errors import InputError
from bronchopt.eval.harness import CSV_COLUMNS, evaluate
from bronchopt.eval.metrics import rotation_error_rad, translation_error_mm
from bronchopt.geometry.tum import read_tum
from bronchopt.register.base import RegistrationResult, register_method


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("harness")
    phantom = generate_phantom(5, PhantomConfig(generations=3, voxel_size_mm=0.8))
    nifti, _ = write_phantom(phantom, root / "airway.nii.gz")
    prepare_case(nifti, root / "phantom5", log=lambda *a, **k: None)
    make_dataset([root / "phantom5"], root / "bench", mode="benchmark", seed=1, workers=1, progress=False,
                 pairs_per_case=30)
    return root / "bench"


@pytest.fixture(scope="module")
def init_results(bench, tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "init"
    summary = evaluate(bench, "init", out, workers=1, figures=3, progress=False)
    return out, summary


def _read_pairs(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_init_errors_equal_those_from_the_dataset_files(bench, init_results):
    out, _ = init_results
    rows = _read_pairs(out / "pairs.csv")
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    ds = load_dataset(bench)
    pairs = {(p.case, p.pair_id): p for p in ds.pairs()}
    assert len(rows) == len(pairs) == 30
    # Straight from poses.txt and pairs.csv, without the reader.
    case_dir = bench / rows[0]["case"]
    ids, T_gt = read_tum(case_dir / "poses.txt")
    gt = dict(zip((int(i) for i in ids), T_gt))
    for raw, row in zip(_read_pairs(case_dir / "pairs.csv"), sorted(rows, key=lambda r: int(r["pair_id"]))):
        assert int(raw["pair_id"]) == int(row["pair_id"])
        q = np.array([float(raw[k]) for k in ("qx", "qy", "qz", "qw")])
        T_init = pairs[(row["case"], int(row["pair_id"]))].T_init
        np.testing.assert_allclose(T_init[:3, 3], [float(raw[k]) for k in ("tx", "ty", "tz")], atol=1e-6)
        T = gt[int(raw["frame_id"])]
        assert float(row["trans_err_mm"]) == pytest.approx(translation_error_mm(T_init, T), rel=1e-5, abs=1e-6)
        assert float(row["rot_err_rad"]) == pytest.approx(rotation_error_rad(T_init, T), rel=1e-5, abs=1e-6)
        assert float(row["trans_err_mm"]) == pytest.approx(float(row["init_trans_err_mm"]), rel=1e-5)
        assert row["level"] == raw["level"]
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)
    # The estimated poses file holds the initial poses.
    ids, T_est = read_tum(out / "poses" / f"{rows[0]['case']}.txt")
    for i, T in zip(ids, T_est):
        np.testing.assert_allclose(T, pairs[(rows[0]["case"], int(i))].T_init, atol=1e-5)


def test_summary_has_every_level_and_metric(init_results):
    out, summary = init_results
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["method"] == "init" and set(on_disk["levels"]) == {"easy", "medium", "hard", "all"}
    block = on_disk["levels"]["all"]
    assert block["n"] == 30
    for subset in ("all_pairs", "in_lumen_pairs"):
        assert set(block[subset]) == {"trans_err_mm", "rot_err_rad", "ds", "nc", "si", "ms"}
        for stats in block[subset].values():
            assert {"mean", "std", "median"} <= set(stats)
    # init returns the initial pose, which the generator keeps inside the lumen.
    assert block["in_lumen_rate"] == 1.0
    assert block["all_pairs"]["trans_err_mm"]["mean"] == pytest.approx(block["initial"]["trans_err_mm"]["mean"])
    assert sum(on_disk["levels"][k]["n"] for k in ("easy", "medium", "hard")) == 30
    md = (out / "summary.md").read_text()
    assert "Over in-lumen pairs" in md and "| init | Average |" in md
    for name in ("pairs.png", "errors.png"):
        assert (out / "figures" / name).stat().st_size > 10_000


class _Truth:
    """A cheating method (it reads the ground truth) to check the metrics' perfect end."""

    def __init__(self, bench):
        self.ds = load_dataset(bench)

    def register(self, frame, case, T_init, camera):
        T = self.ds.cases[frame.case].poses[frame.frame_id]
        return RegistrationResult(pose=T, trajectory=np.stack([T_init, T]))


def test_a_perfect_method_scores_perfectly(bench, tmp_path):
    register_method("truth-for-test", lambda: _Truth(bench))
    summary = evaluate(bench, "truth-for-test", tmp_path / "truth", workers=1, figures=0, progress=False)
    s = summary["levels"]["all"]
    assert s["all_pairs"]["trans_err_mm"]["mean"] < 1e-4
    assert s["all_pairs"]["ds"]["mean"] > 0.999 and s["all_pairs"]["nc"]["mean"] > 0.99
    assert s["all_pairs"]["si"]["mean"] < 1e-5
    assert s["acc_2mm_0.1rad"] == 1.0


def test_in_process_methods_run_on_one_thread_and_the_setting_is_restored(bench, tmp_path):
    import torch

    seen = []

    class Probe(_Truth):
        def register(self, frame, case, T_init, camera):
            seen.append(torch.get_num_threads())
            return super().register(frame, case, T_init, camera)

    register_method("thread-probe-for-test", lambda: Probe(bench))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(bench, "thread-probe-for-test", tmp_path / "probe", workers=1, figures=0, progress=False)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_workers_give_the_same_metrics(bench, init_results, tmp_path):
    out, _ = init_results
    evaluate(bench, "init", tmp_path / "par", workers=2, figures=0, progress=False)
    a, b = _read_pairs(out / "pairs.csv"), _read_pairs(tmp_path / "par" / "pairs.csv")
    assert [{k: v for k, v in r.items() if k != "ms"} for r in a] == \
           [{k: v for k, v in r.items() if k != "ms"} for r in b]


def test_cli_compare_and_errors(bench, init_results, tmp_path, capsys):
    out, _ = init_results
    assert main(["evaluate", "--compare", str(out), str(out), "--out", str(tmp_path / "cmp.md")]) == 0
    assert (tmp_path / "cmp.md").read_text().count("| init | Hard |") == 4  # 2 methods x 2 subsets
    capsys.readouterr()
    assert main(["evaluate", str(bench), "--method", "no-such-method", "--out", str(tmp_path / "x")]) == 2
    assert "Unknown method" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["evaluate", str(tmp_path / "missing"), "--method", "init", "--out", str(tmp_path / "y")]) == 2
    assert main(["evaluate", "--compare", str(tmp_path)]) == 2
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert main(["evaluate", str(bench), "--method", "init", "--out", str(locked / "r")]) == 2
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["evaluate", str(bench), "--method", "init", "--out", str(blocker)]) == 2
    assert main(["evaluate", str(bench), "--method", "init", "--out", str(blocker / "r")]) == 2  # unwritable
    err = capsys.readouterr().err
    assert "Traceback" not in err


def test_bad_dataset_files_fail_cleanly(bench, tmp_path, capsys):
    """A corrupt PNG, a NaN pairs row or a missing case file: one sentence, exit 2, no results."""
    import shutil

    def broken(name, damage):
        copy = tmp_path / name
        shutil.copytree(bench, copy, copy_function=shutil.copy)
        case_dir = next(p for p in copy.iterdir() if p.is_dir())
        damage(case_dir)
        return copy

    def corrupt_png(case_dir):
        first = sorted((case_dir / "images").iterdir())[0]
        first.write_bytes(b"\x89PNG\r\n\x1a\n garbage")

    def nan_row(case_dir):
        lines = (case_dir / "pairs.csv").read_text().splitlines()
        fields = lines[1].split(",")
        fields[6] = "nan"
        lines[1] = ",".join(fields)
        (case_dir / "pairs.csv").write_text("\n".join(lines) + "\n")

    for name, damage, words in (("png", corrupt_png, ".png"), ("nan", nan_row, "pairs.csv"),
                                ("mesh", lambda c: (c / "mesh.ply").unlink(), "mesh.ply")):
        data = broken(name, damage)
        out = tmp_path / f"out_{name}"
        assert main(["evaluate", str(data), "--method", "init", "--out", str(out), "--workers", "1"]) == 2
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if "error:" in line]
        assert len(errors) == 1 and errors[0].startswith("bronchopt evaluate: error:") and words in errors[0]
        assert "Traceback" not in err
        assert not (out / "summary.json").exists() and not (out / "pairs.csv").exists()


# --- failures, resume, replacement, confidence, blank frames, provenance and rerun ------------------

class _Flaky:
    """`init`, except on the pairs in `fail` (raises), with a confidence that grows with the pair id
    and a score that is the pair id in thousandths (infinite on every seventh)."""

    fail: set = set()
    interrupt_at: int | None = None

    def register(self, frame, case, T_init, camera):
        if frame.frame_id == _Flaky.interrupt_at:
            raise KeyboardInterrupt
        if frame.frame_id in _Flaky.fail:
            raise RuntimeError("no convergence\nsecond line")
        score = float("inf") if frame.frame_id % 7 == 0 else frame.frame_id / 1000
        return RegistrationResult(pose=T_init, trajectory=T_init[None], confidence=(frame.frame_id % 10) / 10,
                                  score=score)


# Named by import path, so that pool workers find it too.
FLAKY = "tests.eval.test_harness:_Flaky"


def _rows_without_ms(path):
    return [{k: v for k, v in r.items() if k != "ms"} for r in _read_pairs(path)]


def test_a_failing_pair_is_recorded_and_the_run_finishes(bench, tmp_path, capsys):
    from bronchopt.dataset.sampling import spread_evenly

    pair_ids = [p.pair_id for p in spread_evenly(load_dataset(bench).pairs(), 20)]
    _Flaky.fail = {pair_ids[7]}
    try:
        out = tmp_path / "flaky"
        assert main(["evaluate", str(bench), "--method", FLAKY, "--out", str(out), "--workers", "1",
                     "--pairs", "20", "--figures", "0"]) == 0
        err = capsys.readouterr().err
        warning = [line for line in err.splitlines() if "warning" in line]
        assert len(warning) == 1 and "failed on 1 of 20 pair" in warning[0] and "Traceback" not in err
        rows = _read_pairs(out / "pairs.csv")
        assert len(rows) == 20
        failed = [r for r in rows if r["status"] == "failed"]
        assert len(failed) == 1 and sum(r["status"] == "ok" for r in rows) == 19
        assert failed[0]["error"] == "RuntimeError: no convergence"
        assert failed[0]["trans_err_mm"] == failed[0]["init_trans_err_mm"]  # scored at the initial pose
        summary = json.loads((out / "summary.json").read_text())
        assert summary["levels"]["all"]["failed"] == 1 and summary["levels"]["all"]["n"] == 20
        assert sum(summary["levels"][lv]["failed"] for lv in ("easy", "medium", "hard")) == 1
        assert "| failed |" in (out / "summary.md").read_text()
        # --strict: the same run is an error, exit 3.
        assert main(["evaluate", str(bench), "--method", FLAKY, "--out", str(out), "--workers", "1",
                     "--pairs", "20", "--figures", "0", "--strict"]) == 3
        assert "error: the method failed on 1 of 20" in capsys.readouterr().err
    finally:
        _Flaky.fail = set()


def test_resume_after_an_interruption_equals_a_straight_run(bench, tmp_path):
    straight = tmp_path / "straight"
    from bronchopt.dataset.sampling import spread_evenly

    evaluate(bench, FLAKY, straight, workers=1, figures=0, progress=False, max_pairs=16)
    pair_ids = [p.pair_id for p in spread_evenly(load_dataset(bench).pairs(), 16)]
    out = tmp_path / "resumed"
    _Flaky.interrupt_at = pair_ids[5]
    try:
        with pytest.raises(KeyboardInterrupt):
            evaluate(bench, FLAKY, out, workers=1, figures=0, progress=False, max_pairs=16)
    finally:
        _Flaky.interrupt_at = None
    assert not (out / "summary.json").exists() and not (out / "pairs.csv").exists()
    assert len((out / ".partial" / "pairs.jsonl").read_text().splitlines()) == 5
    # Another method or other options do not resume this run.
    with pytest.raises(InputError, match="another method"):  # the settings of the run are checked
        evaluate(bench, "init", out, workers=1, figures=0, progress=False, resume=True, max_pairs=16)
    with open(out / ".partial" / "pairs.jsonl", "a") as f:
        f.write('{"case": "cut sho')  # a line cut by a kill is dropped
    summary = evaluate(bench, FLAKY, out, workers=2, figures=0, progress=False, resume=True, max_pairs=16)
    assert _rows_without_ms(out / "pairs.csv") == _rows_without_ms(straight / "pairs.csv")
    assert (out / "poses").is_dir() and not (out / ".partial").exists()
    a, b = json.loads((straight / "summary.json").read_text()), summary
    assert a["levels"]["all"]["all_pairs"]["trans_err_mm"] == b["levels"]["all"]["all_pairs"]["trans_err_mm"]
    assert a["levels"]["all"]["confidence"] == b["levels"]["all"]["confidence"]
    # A finished run with the same settings is left as it is.
    before = (out / "summary.json").read_bytes()
    again = evaluate(bench, FLAKY, out, workers=1, figures=0, progress=False, resume=True, max_pairs=16)
    assert json.dumps(again) == json.dumps(summary)  # (NaN-safe equality)
    assert (out / "summary.json").read_bytes() == before


def test_rerun_into_a_results_folder_replaces_it_and_other_folders_are_refused(bench, tmp_path):
    out = tmp_path / "r"
    evaluate(bench, FLAKY, out, workers=1, figures=2, progress=False, max_pairs=6)
    assert (out / "figures" / "pairs.png").is_file() and (out / "figures" / "confidence.png").is_file()
    (out / "poses" / "stale-case.txt").write_text("# left by hand\n")
    evaluate(bench, "init", out, workers=1, figures=0, progress=False, max_pairs=6)
    assert not (out / "figures").exists() and not (out / "poses" / "stale-case.txt").exists()
    assert json.loads((out / "summary.json").read_text())["method"] == "init"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my own file")
    with pytest.raises(InputError, match="holds no `bronchopt evaluate` results"):
        evaluate(bench, "init", mine, workers=1, figures=0, progress=False)
    assert (mine / "notes.txt").read_text() == "my own file" and len(list(mine.iterdir())) == 1


def test_confidence_and_score_columns_worse_and_precise_rates(bench, tmp_path):
    out = tmp_path / "conf"
    summary = evaluate(bench, FLAKY, out, workers=1, figures=1, progress=False)
    rows = _read_pairs(out / "pairs.csv")
    assert [float(r["confidence"]) for r in rows] == [(int(r["pair_id"]) % 10) / 10 for r in rows]
    # the method's score of its estimate, infinite ones included (the frame id is the pair id here)
    assert [float(r["score"]) for r in rows] == [float("inf") if int(r["pair_id"]) % 7 == 0
                                                 else int(r["pair_id"]) / 1000 for r in rows]
    assert (out / "figures" / "confidence.png").stat().st_size > 10_000
    b = summary["levels"]["all"]
    # The initial pose returned unchanged: never worse; precise exactly where the initial pose already is.
    assert b["worse_rate"] == 0.0
    init_t = np.array([float(r["init_trans_err_mm"]) for r in rows])
    init_r = np.array([float(r["init_rot_err_rad"]) for r in rows])
    assert b["precise_rate"] == pytest.approx(np.mean((init_t <= 1.0) & (init_r <= 0.05)))
    assert b["confidence"]["n"] == 30
    md = (out / "summary.md").read_text()
    assert "worse than initial %" in md and "≤1 mm & ≤0.05 rad %" in md
    # init does not judge itself: NaN confidence, no confidence figure.
    out2 = tmp_path / "init"
    evaluate(bench, "init", out2, workers=1, figures=1, progress=False, max_pairs=3)
    assert all(r["confidence"] == "nan" and r["score"] == "nan" for r in _read_pairs(out2 / "pairs.csv"))
    assert not (out2 / "figures" / "confidence.png").exists()


def test_blank_frames_reach_the_method_as_uniform_grey(bench, tmp_path):
    seen = []

    class Probe:
        def register(self, frame, case, T_init, camera):
            seen.append((frame.rgb.shape, np.unique(frame.rgb).tolist()))
            return RegistrationResult(pose=T_init, trajectory=T_init[None])

    register_method("blank-probe-for-test", Probe)
    out = tmp_path / "blank"
    summary = evaluate(bench, "blank-probe-for-test", out, workers=1, figures=0, progress=False, max_pairs=4,
                       blank=True)
    ds = load_dataset(bench)
    cam = next(iter(ds.cases.values())).camera
    assert seen == [((cam.height, cam.width, 3), [128])] * 4
    assert json.loads((out / "summary.json").read_text())["blank"] is True and summary["blank"] is True
    assert "blank frames" in (out / "summary.md").read_text().splitlines()[0]


@pytest.mark.parametrize("method", ["init", "diffrend-best"])
def test_provenance_and_rerun_give_the_same_numbers(bench, tmp_path, capsys, method):
    first = tmp_path / "first"
    evaluate(bench, method, first, workers=1, figures=0, progress=False, max_pairs=3)
    summary = json.loads((first / "summary.json").read_text())
    prov = summary["provenance"]
    assert summary["method"] == method and summary["options"]["pairs"] == 3
    assert prov["dataset"]["path"].endswith("dataset.json") and len(prov["dataset"]["sha256"]) == 64
    assert prov["code"]["bronchopt"] and "torch" in prov["code"]
    assert "config" in prov and isinstance(prov["weights"], dict)
    for sha in prov["weights"].values():
        assert len(sha) == 64
    again = tmp_path / "again"
    assert main(["evaluate", "--rerun", str(first), "--out", str(again), "--workers", "1"]) == 0
    capsys.readouterr()
    assert _rows_without_ms(again / "pairs.csv") == _rows_without_ms(first / "pairs.csv")
    assert main(["evaluate", "--rerun", str(first), "--out", str(first)]) == 2
    assert "must differ" in capsys.readouterr().err


def test_provenance_records_the_methods_config_and_weight_hashes(bench, tmp_path):
    from bronchopt.provenance import sha256_file

    weights = tmp_path / "w.pt"
    weights.write_bytes(b"not really weights")

    class Described(_Truth):
        def describe(self):
            return {"config": {"size": 64, "path": tmp_path}, "weights": [weights]}

    register_method("described-for-test", lambda: Described(bench))
    summary = evaluate(bench, "described-for-test", tmp_path / "r", workers=1, figures=0, progress=False,
                       max_pairs=2)
    prov = json.loads((tmp_path / "r" / "summary.json").read_text())["provenance"]
    assert prov == summary["provenance"]
    assert prov["config"] == {"size": 64, "path": str(tmp_path)}
    assert prov["weights"] == {str(weights): sha256_file(weights)}
