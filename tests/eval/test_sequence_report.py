"""The overlay video's legend (tracker and corrected contour colours)."""

from __future__ import annotations

import numpy as np

from bronchopt.eval.sequence_report import _GREEN, _RED, draw_legend, overlay_frame


def test_legend_names_both_contour_colours_in_the_corner():
    img = np.full((200, 200, 3), 120, np.uint8)
    out = draw_legend(img)
    changed = (out != img).any(axis=2)
    rows, cols = np.nonzero(changed)
    assert rows.max() < 40 and cols.max() < 100  # a small box in the top-left corner
    for colour in (_RED, _GREEN):
        assert (out.reshape(-1, 3) == colour).all(axis=1).sum() >= 10
    small = np.full((64, 64, 3), 120, np.uint8)
    assert np.array_equal(draw_legend(small), small)  # too small a frame: no legend


def test_overlay_frame_carries_the_legend():
    rgb = np.full((150, 150, 3), 100, np.uint8)
    yy, xx = np.mgrid[:150, :150]
    d = 5.0 + 0.1 * np.hypot(yy - 75, xx - 75)
    frame = overlay_frame(rgb, d, d * 1.1, d)
    assert frame.shape == (150, 300, 3)
    assert (frame[:40, :100] == _RED).all(axis=2).sum() >= 10
