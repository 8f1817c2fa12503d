"""Hostile methods, datasets and signals for `evaluate` and `make-dataset` (issue 12): a bad pair is
recorded and the run finishes; a bad file is one sentence and exit 2; SIGINT/SIGTERM give one line, no
worker tracebacks, no partial results except the --resume state."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bronchopt.cli import main
from bronchopt.dataset.sampling import spread_evenly
from bronchopt.register.base import RegistrationResult
from tests.faults.ds_tiny import DS_PAIRS, ds_build, ds_case_dir, ds_linked_copy, ds_replace

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return ds_build(tmp_path_factory)


def _bad_results(T_init):
    nan = T_init.copy()
    nan[0, 3] = np.nan
    scaled = T_init.copy()
    scaled[:3, :3] *= 1.5
    return {
        "raises": None,
        "none": "none",
        "nan pose": RegistrationResult(pose=nan, trajectory=T_init[None]),
        "inf pose": RegistrationResult(pose=np.full((4, 4), np.inf), trajectory=T_init[None]),
        "3x3 pose": RegistrationResult(pose=np.eye(3), trajectory=T_init[None]),
        "not rigid": RegistrationResult(pose=scaled, trajectory=T_init[None]),
        "confidence 2": RegistrationResult(pose=T_init, trajectory=T_init[None], confidence=2.0),
    }


class BadOnOne:
    """`init`, except on one frame where it misbehaves as `BadOnOne.kind` says."""

    kind = "raises"
    bad_frame = -1

    def register(self, frame, case, T_init, camera):
        if frame.frame_id != BadOnOne.bad_frame:
            return RegistrationResult(pose=T_init, trajectory=T_init[None])
        if BadOnOne.kind == "raises":
            raise ZeroDivisionError("boom")
        bad = _bad_results(T_init)[BadOnOne.kind]
        return None if bad == "none" else bad


class Slow:
    """`init`, slowly: `delay` s per pair, so that a signal lands mid-run."""

    delay = 0.3

    def register(self, frame, case, T_init, camera):
        time.sleep(Slow.delay)
        return RegistrationResult(pose=T_init, trajectory=T_init[None])


@pytest.mark.parametrize("kind", ["raises", "none", "nan pose", "inf pose", "3x3 pose", "not rigid", "confidence 2"])
def test_a_method_failing_on_1_of_20_pairs(ds, tmp_path, capsys, kind):
    from bronchopt.dataset.reader import load_dataset

    pairs = load_dataset(ds["bench"]).pairs()
    assert len(pairs) == DS_PAIRS
    BadOnOne.kind, BadOnOne.bad_frame = kind, pairs[11].frame_id
    out = tmp_path / "r"
    rc = main(["evaluate", str(ds["bench"]), "--method", "tests.faults.test_evaluate_faults:BadOnOne", "--out",
               str(out), "--workers", "1", "--figures", "0"])
    err = capsys.readouterr().err
    assert rc == 0 and "Traceback" not in err
    assert [l for l in err.splitlines() if "warning" in l][0].count("failed on 1 of 20 pair") == 1
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    assert [r["status"] for r in rows].count("ok") == 19
    (bad,) = [r for r in rows if r["status"] == "failed"]
    assert int(bad["pair_id"]) == pairs[11].pair_id and bad["error"] and "\n" not in bad["error"]
    assert bad["trans_err_mm"] == bad["init_trans_err_mm"]
    assert json.loads((out / "summary.json").read_text())["levels"]["all"]["failed"] == 1


def test_strict_turns_a_failure_into_exit_3(ds, tmp_path, capsys):
    from bronchopt.dataset.reader import load_dataset

    BadOnOne.kind, BadOnOne.bad_frame = "raises", load_dataset(ds["bench"]).pairs()[0].frame_id
    assert main(["evaluate", str(ds["bench"]), "--method", "tests.faults.test_evaluate_faults:BadOnOne", "--out",
                 str(tmp_path / "r"), "--workers", "1", "--figures", "0", "--strict"]) == 3
    assert "error: the method failed on 1 of 20" in capsys.readouterr().err


@pytest.mark.parametrize("damage, words", [
    ("truncated pairs.csv", "pairs.csv"),
    ("400x400 image", "calibration.json says 64 x 64"),
    ("corrupt png data", "corrupt or unreadable PNG"),  # found only when decoded, during the run
])
def test_bad_dataset_files_give_exit_2_and_no_results(ds, tmp_path, capsys, damage, words):
    from bronchopt.images import encode_png

    root = ds_linked_copy(ds["bench"], tmp_path / "d")
    case = ds_case_dir(root)
    if damage == "truncated pairs.csv":
        data = (case / "pairs.csv").read_bytes()
        ds_replace(case / "pairs.csv", data[: len(data) // 4])
    elif damage == "400x400 image":
        ds_replace(sorted((case / "images").iterdir())[5], encode_png(np.zeros((400, 400, 3), np.uint8)))
    else:
        first = sorted((case / "images").iterdir())[0]
        data = bytearray(first.read_bytes())
        data[60:-20] = bytes(len(data) - 80)  # zlib stream zeroed; signature, IHDR and IEND intact
        ds_replace(first, bytes(data))
    out = tmp_path / "r"
    assert main(["evaluate", str(root), "--method", "init", "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if "error:" in l]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in err
    assert not out.exists()


def test_rerun_with_figures_0_leaves_no_stale_figures(ds, tmp_path):
    out = tmp_path / "r"
    assert main(["evaluate", str(ds["bench"]), "--method", "init", "--out", str(out), "--workers", "1",
                 "--figures", "1", "--pairs", "3"]) == 0
    assert (out / "figures" / "errors.png").is_file()
    assert main(["evaluate", str(ds["bench"]), "--method", "init", "--out", str(out), "--workers", "1",
                 "--figures", "0", "--pairs", "3"]) == 0
    assert not (out / "figures").exists()


# --- signals ---------------------------------------------------------------------------------------

def _restore_sigint() -> None:
    # a shell starts a background job with SIGINT ignored, and the child would inherit that: the
    # command must meet SIGINT as an interactive Ctrl-C does, however the test run was started
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args):
    # A session of its own, so that SIGINT can go to its whole process group as Ctrl-C does.
    return subprocess.Popen([sys.executable, "-m", "bronchopt.cli", *map(str, args)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_restore_sigint)


def _wait_for(predicate, proc, timeout=90.0):
    t0 = time.monotonic()
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, "the run never got going"
        time.sleep(0.05)


def _stop(proc, sig):
    """SIGINT as Ctrl-C sends it (to the process group: workers too); SIGTERM as `kill PID` (the command)."""
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=90)
    word, rc = ("interrupted", 130) if sig == signal.SIGINT else ("terminated", 143)
    assert proc.returncode == rc, err
    lines = [l for l in err.splitlines() if word in l]
    assert len(lines) == 1 and "rerun with --resume" in lines[0], err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err


# One signal per command keeps these fast; both commands share `cli.main`'s handling of both signals.
@pytest.mark.slow
def test_evaluate_interrupted_by_ctrl_c_then_resumed(ds, tmp_path):
    out = tmp_path / "r"
    method = "tests.faults.test_evaluate_faults:Slow"
    proc = _start(["evaluate", ds["bench"], "--method", method, "--out", out, "--workers", "2", "--figures", "0"])
    state = out / ".partial" / "pairs.jsonl"
    _wait_for(lambda: state.is_file() and len(state.read_text().splitlines()) >= 2, proc)
    _stop(proc, signal.SIGINT)
    assert not (out / "summary.json").exists() and not (out / "pairs.csv").exists()
    assert not list(out.rglob(".*.tmp*"))
    assert 2 <= len(state.read_text().splitlines()) < DS_PAIRS
    Slow.delay = 0.0
    try:
        assert main(["evaluate", str(ds["bench"]), "--method", method, "--out", str(out), "--workers", "1",
                     "--figures", "0", "--resume"]) == 0
    finally:
        Slow.delay = 0.3
    assert len(list(csv.DictReader(open(out / "pairs.csv")))) == DS_PAIRS and not (out / ".partial").exists()


@pytest.mark.slow
def test_make_dataset_terminated_mid_run(ds, tmp_path):
    out = tmp_path / "d"
    proc = _start(["make-dataset", ds["case"], "--out", out, "--size", "64", "64", "--workers", "2", "--seed", "9"])
    _wait_for(lambda: len(list((out / ".partial").glob("*/*.json"))) >= 2, proc)
    _stop(proc, signal.SIGTERM)
    assert not (out / "dataset.json").exists() and not list(out.rglob(".*.tmp*"))
