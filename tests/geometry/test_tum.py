import numpy as np
import pytest
import torch

from bronchopt.errors import InputError
from bronchopt.geometry.se3 import matrix_to_quat, se3_exp
from bronchopt.geometry.tum import read_tum, write_tum

F64 = torch.float64


def random_poses(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    v = 300.0 * torch.randn(n, 3, generator=g, dtype=F64)
    omega = 2.0 * torch.randn(n, 3, generator=g, dtype=F64)
    return se3_exp(torch.cat([v, omega], dim=-1))


def test_round_trip_is_exact_to_1e6(tmp_path):
    T = random_poses(50)
    ids = [f"{i:06d}" for i in range(25)] + list(range(25, 50))
    path = tmp_path / "sub" / "poses.txt"
    write_tum(path, ids, T, comment="ground truth\ncase ATM_001")
    read_ids, T_back = read_tum(path)
    assert read_ids == [str(i) for i in ids]
    assert T_back.dtype == F64 and T_back.shape == (50, 4, 4)
    torch.testing.assert_close(T_back, T, atol=1e-6, rtol=0)
    assert list(path.parent.iterdir()) == [path]  # atomic write leaves no temporary file behind


def test_written_lines_follow_tum_layout(tmp_path):
    T = random_poses(3, seed=1)
    path = tmp_path / "poses.txt"
    write_tum(path, ["a", "b", "c"], T.numpy(), comment="two\nlines")
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# two", "# lines"]
    assert all(line.startswith("#") for line in lines[:3])
    rows = [line.split() for line in lines[3:]]
    assert [r[0] for r in rows] == ["a", "b", "c"]
    values = torch.tensor([[float(x) for x in r[1:]] for r in rows], dtype=F64)
    torch.testing.assert_close(values[:, :3], T[:, :3, 3], atol=1e-6, rtol=0)
    torch.testing.assert_close(values[:, 3:], matrix_to_quat(T[:, :3, :3]), atol=1e-9, rtol=0)
    assert (values[:, 6] >= 0).all()


def test_reads_foreign_file_with_comments_blanks_and_unnormalised_quaternions(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "\n"
        "1305031102.175304 1.5 -2 3e1 0 0 2 2\n"  # 90 deg about z, scaled by 2*sqrt(2)
        "   \n"
        "7 0 0 0 0 0 0 -1\n"  # -q is the identity too
    )
    ids, T = read_tum(path)
    assert ids == ["1305031102.175304", "7"]
    expected_R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    torch.testing.assert_close(T[0, :3, :3], expected_R, atol=1e-15, rtol=0)
    torch.testing.assert_close(T[0, :3, 3], torch.tensor([1.5, -2.0, 30.0], dtype=F64))
    torch.testing.assert_close(T[1], torch.eye(4, dtype=F64))


def test_empty_file_gives_no_poses(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("# nothing yet\n")
    ids, T = read_tum(path)
    assert ids == [] and T.shape == (0, 4, 4)


@pytest.mark.parametrize(
    "bad_line, words",
    [
        ("3 0 0 0 0 0 1", "7 fields"),
        ("3 0 0 0 0 0 0 1 9", "9 fields"),
        ("3 0 0 x 0 0 0 1", "not a number"),
        ("3 0 nan 0 0 0 0 1", "NaN or infinite"),
        ("3 0 0 0 0 0 0 inf", "NaN or infinite"),
        ("3 0 0 0 0 0 0 0", "zero quaternion"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path, bad_line, words):
    path = tmp_path / "poses.txt"
    path.write_text(f"# header\n1 0 0 0 0 0 0 1\n\n{bad_line}\n")
    with pytest.raises(InputError) as info:
        read_tum(path)
    message = str(info.value)
    assert "line 4" in message and str(path) in message and words in message


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_tum(tmp_path / "missing.txt")


def test_write_rejects_bad_arguments(tmp_path):
    T = random_poses(2)
    with pytest.raises(ValueError, match="2 poses"):
        write_tum(tmp_path / "p.txt", ["a"], T)
    with pytest.raises(ValueError, match="whitespace"):
        write_tum(tmp_path / "p.txt", ["a b", "c"], T)
    with pytest.raises(ValueError, match="shape"):
        write_tum(tmp_path / "p.txt", ["a", "b"], np.zeros((2, 3, 4)))
    assert not (tmp_path / "p.txt").exists()
