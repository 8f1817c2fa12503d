"""A trained CycleGAN generator as a look: translate rendered frames towards real video.

`bronchopt translate RUN/generator.pt IN_DIR OUT_DIR` translates a folder of PNG frames;
`make-dataset --style RUN/generator.pt` translates every frame it renders (`StyledShader`).

The generator runs at the size it was trained at (`meta["size"]`, e.g. 128 px). A frame of another
size is resized to it, translated, and the change is resized back and added to the frame:
`out = x + up(G(down(x)) - down(x))`, so the rendered detail finer than the training size is kept and
only what the generator changes is interpolated.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from bronchopt.errors import InputError
from bronchopt.images import read_rgb_array, resize_rgb, rgb_to_tensor, write_rgb_png
from bronchopt.models.cyclegan import ResnetGenerator, from_gan, load_generator, to_gan


def load_style(path: str | Path) -> tuple[ResnetGenerator, int]:
    """(generator, its training size in px) from a `bronchopt train cyclegan` checkpoint; InputError if bad."""
    generator, payload = load_generator(path)
    size = int(payload.get("meta", {}).get("size", 128))
    return generator, size


@torch.no_grad()
def translate(generator: ResnetGenerator, rgb: torch.Tensor, size: int) -> torch.Tensor:
    """Translate `(B, 3, H, W)` [0, 1] frames with the generator run at `size` px; returns the same shape."""
    H, W = rgb.shape[-2:]
    if (H, W) == (size, size):
        return from_gan(generator(to_gan(rgb)))
    small = resize_rgb(rgb, size)
    change = from_gan(generator(to_gan(small))) - small
    return (rgb + resize_rgb(change, (H, W))).clamp(0.0, 1.0)


class StyledShader:
    """A frame shader followed by the generator: `StyledShader(shader, path)(hits, T, camera, ...)`."""

    def __init__(self, shader, path: str | Path) -> None:
        self.shader = shader
        self.generator, self.size = load_style(path)

    def __call__(self, hits, T_world_cam, camera, seed: int = 0, look_seed: int | None = None) -> torch.Tensor:
        """(B, 3, H, W) float32 in [0, 1]: the shader's image, translated."""
        return translate(self.generator, self.shader(hits, T_world_cam, camera, seed=seed, look_seed=look_seed),
                         self.size)


def translate_folder(checkpoint: str | Path, in_dir: str | Path, out_dir: str | Path) -> int:
    """Translate every `*.png` in `in_dir` into `out_dir` (same names); returns the number of frames.

    Raises:
        InputError: a bad checkpoint, no such folder or no PNG in it, an output inside the input, an
            unreadable frame.
    """
    from bronchopt import fileio

    in_dir, out_dir = Path(in_dir), Path(out_dir)
    generator, size = load_style(checkpoint)
    if not in_dir.is_dir():
        raise InputError(f"{in_dir}: no such folder of frames.")
    paths = sorted(in_dir.glob("*.png"))
    if not paths:
        raise InputError(f"{in_dir}: holds no PNG frames.")
    if out_dir.resolve() == in_dir.resolve():
        raise InputError(f"{out_dir}: the output folder must differ from the input folder.")
    frames = [read_rgb_array(p) for p in paths]  # read all first: a bad frame leaves no output
    fileio.ensure_writable_dir(out_dir)
    for path, frame in zip(paths, frames):
        write_rgb_png(out_dir / path.name, translate(generator, rgb_to_tensor(frame)[None], size)[0])
    return len(paths)


def add_translate_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bronchopt translate` on an argparse subparsers object."""
    p = subparsers.add_parser("translate", help="translate a folder of frames with a CycleGAN generator "
                              "(bronchopt train cyclegan)")
    p.add_argument("generator", type=Path, help="RUN/generator.pt")
    p.add_argument("in_dir", type=Path, metavar="IN_DIR", help="folder of PNG frames (e.g. a dataset case's images/)")
    p.add_argument("out_dir", type=Path, metavar="OUT_DIR", help="folder to write the translated frames to")
    p.set_defaults(func=_run_translate)
    return p


def _run_translate(args: argparse.Namespace) -> None:
    n = translate_folder(args.generator, args.in_dir, args.out_dir)
    print(f"translated {n} frame(s) -> {args.out_dir}")

