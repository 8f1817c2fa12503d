"""InfoNCE and the retrieval metric on hand-built embeddings."""

from __future__ import annotations

import math

import pytest
import torch

from bronchopt.losses.infonce import info_nce, retrieval_accuracy


def test_info_nce_hand_values():
    eye = torch.eye(6)
    assert info_nce(eye, 3.0 * eye, temperature=0.01).item() < 1e-6  # matched and orthogonal
    same = torch.ones(6, 4)
    assert info_nce(same, same, temperature=0.1).item() == pytest.approx(math.log(6), rel=1e-6)
    # two orthogonal pairs at T = 1: -log(e / (e + 1)) for each row
    assert info_nce(torch.eye(2), torch.eye(2), 1.0).item() == pytest.approx(math.log(1 + math.exp(-1)), rel=1e-6)
    swapped = torch.eye(6)[[1, 0, 2, 3, 4, 5]]
    assert info_nce(eye, swapped, 0.01) > 10  # a wrong match costs ~ (1 - 0) / T
    assert retrieval_accuracy(eye, swapped) == pytest.approx(4 / 6)
    assert retrieval_accuracy(eye, eye) == 1.0
