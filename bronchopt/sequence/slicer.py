"""Trajectories as 3D Slicer markups curves (`.mrk.json`, markups schema v1.0.3), which a clinician opens in
Slicer beside the CT (drag the file onto the window).

The case's world frame is the NIfTI world frame, which is RAS (right, anterior, superior; mm), so the
camera centres go out unchanged with `"coordinateSystem": "RAS"` (Slicer converts to LPS itself where it
must). One control point per kept frame, labelled with its time in seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bronchopt import fileio

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
          "markups-schema-v1.0.3.json#")


def markups_curve(positions_ras: np.ndarray, times: np.ndarray, name: str,
                  color: tuple[float, float, float] = (0.2, 0.9, 0.3), max_points: int = 300) -> dict:
    """The markups JSON of one open curve through `positions_ras (N, 3)` mm at `times (N,)` s, thinned
    evenly to at most `max_points` control points (the first and last always kept)."""
    p = np.asarray(positions_ras, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(p) != len(t) or len(p) == 0:
        raise ValueError(f"got {len(p)} positions and {len(t)} times")
    keep = np.unique(np.round(np.linspace(0, len(p) - 1, min(len(p), max_points))).astype(int))
    points = [{"id": str(i + 1), "label": f"t={t[k]:.3f}s", "position": [round(float(v), 4) for v in p[k]],
               "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}
              for i, k in enumerate(keep)]
    return {"@schema": SCHEMA, "markups": [{
        "type": "Curve", "coordinateSystem": "RAS", "coordinateUnits": "mm", "locked": True,
        "labelFormat": "%N-%d", "name": name, "controlPoints": points,
        "display": {"visibility": True, "color": list(color), "selectedColor": list(color),
                    "pointLabelsVisibility": False, "glyphScale": 1.0, "lineThickness": 0.3}}]}


def write_markups_curve(path: str | Path, positions_ras: np.ndarray, times: np.ndarray, name: str,
                        color: tuple[float, float, float] = (0.2, 0.9, 0.3)) -> None:
    fileio.write_json(path, markups_curve(positions_ras, times, name, color))
