"""import-sequence: tracker synchronisation (SLERP), tracker files, a PyAV video round trip, bad files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from bronchopt.cli import main
from bronchopt.errors import InputError
from bronchopt.sequence.importer import import_sequence, interpolate_poses, read_tracker
from bronchopt.sequence.io import VideoWriter, read_sequence, read_video, write_timed_tum


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_slerp_on_hand_built_timestamps():
    T = np.stack([_pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, np.pi / 2], [2, 0, 4])])
    out = interpolate_poses(np.array([10.0, 12.0]), T, np.array([10.0, 10.5, 11.0, 12.0]))
    assert np.allclose(out[0], T[0]) and np.allclose(out[3], T[1])
    assert np.allclose(out[2][:3, 3], [1, 0, 2])
    assert np.allclose(Rotation.from_matrix(out[1][:3, :3]).as_rotvec(), [0, 0, np.pi / 8])
    assert np.allclose(Rotation.from_matrix(out[2][:3, :3]).as_rotvec(), [0, 0, np.pi / 4])
    with pytest.raises(ValueError):
        interpolate_poses(np.array([10.0, 12.0]), T, np.array([12.5]))


def test_tracker_csv_quaternion_euler_and_tum_agree(tmp_path):
    T = np.stack([_pose([0.1, -0.2, 0.3], [1, 2, 3]), _pose([0.0, 0.4, -0.1], [4, 5, 6])])
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    e = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz", degrees=True)
    (tmp_path / "q.csv").write_text("time,x,y,z,qx,qy,qz,qw\n" + "".join(
        f"{t},{p[0]},{p[1]},{p[2]},{a[0]},{a[1]},{a[2]},{a[3]}\n" for t, p, a in zip((0.0, 0.5), T[:, :3, 3], q)))
    (tmp_path / "e.csv").write_text("# degrees\nt,tx,ty,tz,rx_deg,ry_deg,rz_deg\n" + "".join(
        f"{t},{p[0]},{p[1]},{p[2]},{a[0]},{a[1]},{a[2]}\n" for t, p, a in zip((0.0, 0.5), T[:, :3, 3], e)))
    write_timed_tum(tmp_path / "t.txt", np.array([0.0, 0.5]), T, "test")
    for name in ("q.csv", "e.csv", "t.txt"):
        t, got = read_tracker(tmp_path / name)
        assert np.allclose(t, [0.0, 0.5]) and np.allclose(got, T, atol=1e-6), name


@pytest.mark.parametrize("text", [
    "t,tx,ty,tz\n0,1,2,3\n1,1,2,3\n",                       # no rotation columns
    "t,tx,ty,tz,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,1,x,3,0,0,0,1\n",  # not a number
    "t,tx,ty,tz,qx,qy,qz,qw\n1,1,2,3,0,0,0,1\n0,1,2,3,0,0,0,1\n",  # time going backwards
    "t,tx,ty,tz,qx,qy,qz,qw\n0,1,2,3,0,0,0,0\n1,1,2,3,0,0,0,1\n",  # zero quaternion
    "t,tx,ty,tz,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n",                   # one sample
])
def test_bad_tracker_csv(tmp_path, text):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(InputError):
        read_tracker(tmp_path / "bad.csv")


def test_bad_tracker_tum_and_missing(tmp_path):
    (tmp_path / "bad.txt").write_text("0 1 2 3 0 0 0 1\nabc 1 2 3 0 0 0 1\n")
    with pytest.raises(InputError):
        read_tracker(tmp_path / "bad.txt")
    with pytest.raises(InputError):
        read_tracker(tmp_path / "missing.txt")


def _inputs(tmp_path, n=12, w=64, h=48, fps=12.0, fov=None):
    frames = [np.full((h, w, 3), 20 * k % 255, np.uint8) for k in range(n)]
    for k, f in enumerate(frames):
        f[:, : 4 + k] = 200
    cal = {"width": w, "height": h, "fx": 40.0, "fy": 40.0, "cx": w / 2 - 0.5, "cy": h / 2 - 0.5}
    if fov:
        cal["fov_radius_px"] = fov
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    t = np.array([-0.1, n / fps + 0.1])
    write_timed_tum(tmp_path / "trk.txt", t, np.stack([_pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, 0.2], [5, 0, 0])]), "x")
    return frames


def test_video_round_trip(tmp_path, seq_case_dir):
    frames = _inputs(tmp_path)
    with VideoWriter(tmp_path / "v.mp4", fps=12.0) as w:
        for f in frames:
            w.write(f)
    decoded, times = read_video(tmp_path / "v.mp4")
    assert len(decoded) == 12 and decoded[0].shape == (48, 64, 3)
    assert np.allclose(times, np.arange(12) / 12.0, atol=1e-3)
    meta = import_sequence(tmp_path / "v.mp4", tmp_path / "cal.json", tmp_path / "trk.txt", tmp_path / "seq",
                           case_dir=seq_case_dir, progress=False)
    seq = read_sequence(tmp_path / "seq")
    assert meta["frames"] == len(seq) == 12 and seq.gt is None
    assert seq.rgb(11).shape == (48, 64, 3) and (seq.camera.width, seq.camera.height) == (64, 48)
    assert abs(meta["fps"] - 12.0) < 0.01
    # the tracker is interpolated at the frame times: x runs linearly from 0 to 5 mm over [-0.1, 1.1] s
    assert np.allclose(seq.tracker[:, 0, 3], 5 * (np.arange(12) / 12 + 0.1) / (1.2), atol=1e-4)


def test_frame_folder_with_fov_mask_and_resize(tmp_path, seq_case_dir):
    frames = _inputs(tmp_path, n=5, w=60, h=40, fps=5.0, fov=15.0)
    (tmp_path / "imgs").mkdir()
    for k, f in enumerate(frames):
        Image.fromarray(f).save(tmp_path / "imgs" / f"img{k:03d}.png")
    import_sequence(tmp_path / "imgs", tmp_path / "cal.json", tmp_path / "trk.txt", tmp_path / "seq",
                    case_dir=seq_case_dir, size=(62, 62), fps=5.0, progress=False)
    seq = read_sequence(tmp_path / "seq")
    assert len(seq) == 5 and (seq.camera.width, seq.camera.height) == (62, 62)
    assert seq.fov_radius_px == pytest.approx(15.0 * 62 / 32)  # the 32 px crop around the circle, resized
    assert seq.rgb(0)[0, 0].max() == 0  # outside the circular field of view
    assert np.allclose(seq.times, np.arange(5) / 5.0)


def test_bad_video_and_size_mismatch_exit_2(tmp_path, seq_case_dir, capsys):
    _inputs(tmp_path)
    (tmp_path / "bad.mp4").write_bytes(b"\x00not a video at all" * 10)
    args = ["--calibration", str(tmp_path / "cal.json"), "--tracker", str(tmp_path / "trk.txt"),
            "--case", str(seq_case_dir)]
    assert main(["import-sequence", str(tmp_path / "bad.mp4"), *args, "--out", str(tmp_path / "s1")]) == 2
    assert "not a readable video" in capsys.readouterr().err
    with VideoWriter(tmp_path / "small.mp4", fps=10) as w:
        w.write(np.zeros((32, 32, 3), np.uint8))
    assert main(["import-sequence", str(tmp_path / "small.mp4"), *args, "--out", str(tmp_path / "s2")]) == 2
    assert "calibration is for 64x48" in capsys.readouterr().err
    (tmp_path / "cal.json").write_text("{not json")
    assert main(["import-sequence", str(tmp_path / "small.mp4"), *args, "--out", str(tmp_path / "s3")]) == 2
    assert not any((tmp_path / s).exists() for s in ("s1", "s2", "s3"))
