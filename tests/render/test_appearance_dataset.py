"""`make-dataset --appearance`: randomised looks in a dataset, deterministic, default unchanged."""

from pathlib import Path

import numpy as np
import pytest

from bronchopt.errors import InputError
from bronchopt.geometry.camera import DEFAULT_CAMERA
from bronchopt.images import read_rgb_array

SETTINGS = dict(mode="train", seed=5, camera=DEFAULT_CAMERA.resized(64, 64), progress=False, pairs_per_case=6)


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> Path:
    from bronchopt.anatomy.phantom import PhantomConfig, generate_phantom, write_phantom
    from bronchopt.case import prepare_case

    root = tmp_path_factory.mktemp("look_phantom")
    nifti, _ = write_phantom(generate_phantom(1, PhantomConfig(generations=2, voxel_size_mm=0.8)), root / "p.nii.gz")
    prepare_case(nifti, root / "p2", log=lambda _: None)
    return root / "p2"


def _images(root: Path, folder: str = "images") -> dict[str, np.ndarray]:
    return {p.name: read_rgb_array(p) for p in sorted((root / "p2" / folder).glob("*.png"))}


def test_randomized_dataset_is_deterministic_and_differs_from_the_default(case, tmp_path):
    from bronchopt.dataset.writer import make_dataset

    default = make_dataset([case], tmp_path / "d", workers=1, **SETTINGS)
    a = make_dataset([case], tmp_path / "a", workers=1, look="randomized", **SETTINGS)
    b = make_dataset([case], tmp_path / "b", workers=2, look="randomized", **SETTINGS)
    assert "look" not in default["generator"] and a["generator"]["look"] == "randomized"
    ia, ib, idef = _images(tmp_path / "a"), _images(tmp_path / "b"), _images(tmp_path / "d")
    assert ia.keys() == idef.keys() and len(ia) >= 4
    assert all(np.array_equal(ia[k], ib[k]) for k in ia)  # any number of workers, the same bytes
    assert all(not np.array_equal(ia[k], idef[k]) for k in ia)
    # The same poses and pairs: a look changes only the pictures.
    for name in ("poses.txt", "pairs.csv"):
        assert (tmp_path / "a" / "p2" / name).read_text() == (tmp_path / "d" / "p2" / name).read_text()
    # Frames draw different looks: their chromaticity (mean colour over its sum) spreads far more than
    # under the one default look, where only the geometry changes between frames.
    def spread(imgs):
        means = np.array([im.reshape(-1, 3).mean(0) + 1e-3 for im in imgs.values()])
        return (means / means.sum(1, keepdims=True)).std(0).mean()

    assert spread(ia) > 2.0 * spread(idef)


def test_bad_appearance_or_style_is_one_sentence(case, tmp_path):
    from bronchopt.dataset.writer import make_dataset

    with pytest.raises(InputError, match="Unknown appearance"):
        make_dataset([case], tmp_path / "x", look="shiny", **SETTINGS)
    with pytest.raises(InputError):
        make_dataset([case], tmp_path / "y", style=tmp_path / "missing.pt", **SETTINGS)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_style_translates_every_frame(case, tmp_path):
    import torch

    from bronchopt.dataset.writer import make_dataset
    from bronchopt.models.cyclegan import GeneratorConfig, ResnetGenerator, save_generator

    torch.manual_seed(0)
    save_generator(ResnetGenerator(GeneratorConfig(ngf=4, blocks=1)), tmp_path / "g.pt", meta={"size": 32})
    settings = {**SETTINGS, "mode": "benchmark", "pairs_per_case": 3}
    plain = make_dataset([case], tmp_path / "plain", workers=1, **settings)
    styled = make_dataset([case], tmp_path / "styled", workers=1, style=tmp_path / "g.pt", **settings)
    assert "style" not in plain["generator"] and styled["generator"]["style"] == str(tmp_path / "g.pt")
    a, b = _images(tmp_path / "plain"), _images(tmp_path / "styled")
    assert a.keys() == b.keys() and all(not np.array_equal(a[k], b[k]) for k in a)
