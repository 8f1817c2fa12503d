"""Pooled errors of several `evaluate` results folders (e.g. two seeds of a selection set): mean
translation / rotation error, share made worse than the initial pose and share precise, over all pairs.

    .venv/bin/python benchmarks/pooled_summary.py LABEL=RES_DIR[,RES_DIR...] ...

Each RES_DIR's `summary.json` counts its pairs (`levels.all.n`), so the pooled figures weigh every pair
alike. Printed as a Markdown table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def pooled(dirs: list[Path]) -> dict[str, float]:
    n = trans = rot = worse = precise = 0.0
    for d in dirs:
        a = json.loads((d / "summary.json").read_text())["levels"]["all"]
        k = a["n"]
        n += k
        trans += k * a["all_pairs"]["trans_err_mm"]["mean"]
        rot += k * a["all_pairs"]["rot_err_rad"]["mean"]
        worse += k * a["worse_rate"]
        precise += k * a["precise_rate"]
    return {"n": n, "trans": trans / n, "rot": rot / n, "worse": worse / n, "precise": precise / n}


def main() -> None:
    print("| results | pairs | trans mm / rot rad | worse % | precise % |\n|---|---|---|---|---|")
    for spec in sys.argv[1:]:
        label, dirs = spec.split("=", 1)
        p = pooled([Path(d) for d in dirs.split(",")])
        print(f"| {label} | {p['n']:.0f} | {p['trans']:.3f} / {p['rot']:.4f} | {100 * p['worse']:.1f} | "
              f"{100 * p['precise']:.1f} |")


if __name__ == "__main__":
    main()
