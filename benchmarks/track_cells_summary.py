"""Tracking selection cells pooled per variant (issue 10, session 11's rule).

    .venv/bin/python benchmarks/track_cells_summary.py --prior FILE [FILE ...] --fusion FILE [FILE ...]
        [--alias NAME=VARIANT ...]

`--prior`: raw results of `bench_track_prior.py` (rows `| sequence / variant[ / depth noise …] | tracker
ATE | ATE RMSE / mean | max | …`); `--fusion`: stdout of `bench_track_fusion.py` (one line per sequence and
variant; only its `--net shipped` rows count); `--alias NAME=VARIANT`: the `bench_track_prior` variant name that a `bench_track_fusion`
variant string stands for (`base` is `default`). Per variant, over the cells it has: the number of
cells, how many are not below the tracker's ATE RMSE, the mean ATE RMSE, the mean over the clean cells
(no depth noise) and the worst frame. Printed as a Markdown table; a variant missing a cell is marked.
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict


def prior_rows(path: str):
    for line in open(path):
        if not line.startswith("| ") or line.startswith("| sequence") or line.startswith("|---"):
            continue
        cols = [c.strip() for c in line.strip().strip("|").split("|")]
        parts = [p.strip() for p in cols[0].split(" / ")]
        seq, variant, cond = parts[0], parts[1], " / ".join(parts[2:]) or "clean"
        yield variant, f"{seq} | {cond}", float(cols[1]), float(cols[2].split("/")[0]), float(cols[3]), cond == "clean"


def fusion_rows(path: str, alias: dict[str, str]):
    pat = re.compile(r"^(\S+) net shipped ramp (\S+) \| (.*?) \| ATE ([\d.]+) \(tracker ([\d.]+)\) max ([\d.]+)")
    for line in open(path):
        m = pat.match(line)  # the shipped estimator's rows only
        if m:
            seq, ramp, variant, ate, trk, mx = m.groups()
            yield alias.get(variant, variant), f"{seq} | ramp {ramp}", float(trk), float(ate), float(mx), float(ramp) == 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", nargs="*", default=[])
    ap.add_argument("--fusion", nargs="*", default=[])
    ap.add_argument("--alias", nargs="*", default=[])
    args = ap.parse_args()
    alias = {"base": "default", **dict(a.split("=", 1)[::-1] for a in args.alias)}
    cells: dict[str, dict[str, tuple]] = defaultdict(dict)
    for f in args.prior:
        for v, cell, trk, ate, mx, clean in prior_rows(f):
            cells[v][cell] = (trk, ate, mx, clean)
    for f in args.fusion:
        for v, cell, trk, ate, mx, clean in fusion_rows(f, alias):
            cells[v][cell] = (trk, ate, mx, clean)
    every = set().union(*(c.keys() for c in cells.values())) if cells else set()
    print("| variant | cells | not below the tracker | mean ATE RMSE mm | clean cells mean | worst frame mm |")
    print("|---|---|---|---|---|---|")
    for v, c in sorted(cells.items(), key=lambda kv: sum(x[1] for x in kv[1].values()) / len(kv[1])):
        vals = list(c.values())
        clean = [x[1] for x in vals if x[3]]
        missing = "" if set(c) == every else f" (missing {len(every - set(c))})"
        print(f"| {v} | {len(vals)}{missing} | {sum(x[1] >= x[0] for x in vals)} | {sum(x[1] for x in vals) / len(vals):.3f} | "
              f"{sum(clean) / max(len(clean), 1):.3f} | {max(x[2] for x in vals):.2f} |")


if __name__ == "__main__":
    main()
