import hashlib
import math

import numpy as np
import pytest

from bronchopt.provenance import code_version, provenance, sha256_file
from bronchopt.register.base import RegistrationResult, check_result


def test_sha256_and_provenance_block(tmp_path):
    w = tmp_path / "w.pt"
    w.write_bytes(b"weights")
    d = tmp_path / "dataset.json"
    d.write_text("{}")
    assert sha256_file(w) == hashlib.sha256(b"weights").hexdigest()
    p = provenance({"k": 1}, [w], d)
    assert p["config"] == {"k": 1}
    assert p["weights"] == {str(w): hashlib.sha256(b"weights").hexdigest()}
    assert p["dataset"]["sha256"] == hashlib.sha256(b"{}").hexdigest()
    assert p["code"]["bronchopt"] == code_version()["bronchopt"]


def test_check_result_keeps_and_validates_confidence():
    pose = np.eye(4)
    out = check_result(RegistrationResult(pose=pose, trajectory=pose[None], confidence=0.25), "m")
    assert out.confidence == 0.25
    assert math.isnan(check_result(RegistrationResult(pose=pose, trajectory=pose[None]), "m").confidence)
    with pytest.raises(ValueError, match="confidence"):
        check_result(RegistrationResult(pose=pose, trajectory=pose[None], confidence=1.5), "m")
