"""Summaries of evaluated pairs: `summary.json` (DESIGN §6 reporting) and tables like the paper's Table 2.

`summary.json`:

    {"method", "dataset",
     "levels": {"easy" | "medium" | "hard" | "all": {
         "n", "in_lumen_rate", "acc_2mm_0.1rad", "acc_5mm_0.2rad",
         "all_pairs":      {metric: {"mean", "std", "median", "n"}},
         "in_lumen_pairs": {metric: {...}},
         "initial": {"trans_err_mm": {...}, "rot_err_rad": {...}}}}}

with metrics `trans_err_mm, rot_err_rad, ds, nc, si, ms`. Accuracy rates count every pair of the level
(a pair whose estimate left the lumen counts as inaccurate). `std` is the population std; undefined
values (NaN, e.g. DS of an empty view) are left out of each statistic and `n` says how many were used.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Protocol, Sequence

from bronchopt.dataset.sampling import LEVELS
from bronchopt.errors import InputError
from bronchopt.eval.metrics import accuracy_rates, summarize

METRICS = ("trans_err_mm", "rot_err_rad", "ds", "nc", "si", "ms")
LEVEL_KEYS = (*LEVELS, "all")
# The paper's initial errors (Table 2, "Initial") for each level, mm and rad.
PAPER_INITIAL = {"easy": (1.94, 0.14), "medium": (4.29, 0.34), "hard": (6.96, 0.49)}


class _Scored(Protocol):
    level: str
    in_lumen: bool
    trans_err_mm: float
    rot_err_rad: float
    init_trans_err_mm: float
    init_rot_err_rad: float


def _stats(results: Sequence[_Scored]) -> dict:
    return {m: summarize([getattr(r, m) for r in results]) for m in METRICS}


def level_summary(results: Sequence[_Scored]) -> dict:
    """The summary block of one level (or of all pairs)."""
    inside = [r for r in results if r.in_lumen]
    n = len(results)
    rates = accuracy_rates([r.trans_err_mm for r in results], [r.rot_err_rad for r in results]) if n else \
        {"acc_2mm_0.1rad": math.nan, "acc_5mm_0.2rad": math.nan}
    return {
        "n": n,
        "in_lumen_rate": len(inside) / n if n else math.nan,
        **rates,
        "all_pairs": _stats(results),
        "in_lumen_pairs": _stats(inside),
        "initial": {
            "trans_err_mm": summarize([r.init_trans_err_mm for r in results]),
            "rot_err_rad": summarize([r.init_rot_err_rad for r in results]),
        },
    }


def build_summary(results: Iterable[_Scored], method: str, dataset: str) -> dict:
    results = list(results)
    levels = {lvl: level_summary([r for r in results if r.level == lvl]) for lvl in LEVELS}
    levels["all"] = level_summary(results)
    return {"method": method, "dataset": dataset, "levels": levels}


def _fmt(s: dict, digits: int) -> str:
    if s["n"] == 0 or math.isnan(s["mean"]):
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f} ({s['median']:.{digits}f})"


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.1f}"


_COLUMNS = (("trans_err_mm", "trans. err (mm)", 2), ("rot_err_rad", "rot. err (rad)", 3), ("ds", "DS", 3),
            ("nc", "NC", 3), ("si", "SI", 3), ("ms", "ms/pair", 1))
_LEVEL_NAMES = {"easy": "Easy", "medium": "Medium", "hard": "Hard", "all": "Average"}


def _table(summaries: Sequence[dict], subset: str) -> list[str]:
    head = ["method", "level", "n", "initial trans (mm)", "initial rot (rad)",
            *[c[1] for c in _COLUMNS], "in-lumen %", "<2 mm & <0.1 rad %", "<5 mm & <0.2 rad %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for summary in summaries:
        for lvl in LEVEL_KEYS:
            b = summary["levels"][lvl]
            stats = b[subset]
            cells = [summary["method"], _LEVEL_NAMES[lvl], str(stats["trans_err_mm"]["n"]),
                     _fmt(b["initial"]["trans_err_mm"], 2), _fmt(b["initial"]["rot_err_rad"], 3),
                     *[_fmt(stats[key], d) for key, _, d in _COLUMNS],
                     _pct(b["in_lumen_rate"]), _pct(b["acc_2mm_0.1rad"]), _pct(b["acc_5mm_0.2rad"])]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def comparison_markdown(summaries: Sequence[dict], title: str | None = None) -> str:
    """Methods side by side, per level and on average, over all pairs and over in-lumen pairs.

    Cells are `mean ± std (median)`; rates are over all pairs of the level; the initial errors are
    those of the pairs each row covers.
    """
    datasets = sorted({s["dataset"] for s in summaries})
    lines = [f"# {title or ', '.join(s['method'] for s in summaries)}", "",
             f"Dataset: {', '.join(datasets)}", ""]
    if len(datasets) > 1:
        lines += ["**Warning: these results come from different datasets; rows are not comparable.**", ""]
    lines += ["## Over all pairs", "", *_table(summaries, "all_pairs"), "",
              "## Over in-lumen pairs (the paper's convention)", "", *_table(summaries, "in_lumen_pairs"), "",
              "Cells: mean ± std (median). In-lumen: SDF at the estimated camera centre < 0. Accuracy rates "
              "count every pair of the level. Paper's initial errors: "
              + ", ".join(f"{_LEVEL_NAMES[k]} {t} mm / {r} rad" for k, (t, r) in PAPER_INITIAL.items()) + ".", ""]
    return "\n".join(lines)


def summary_markdown(summary: dict) -> str:
    return comparison_markdown([summary], title=f"{summary['method']} on {summary['dataset']}")


def load_summary(results_dir) -> dict:
    """Read `summary.json` from a results folder; InputError naming it when missing or malformed."""
    path = Path(results_dir) / "summary.json"
    try:
        summary = json.loads(path.read_text())
        summary["levels"]["all"]["all_pairs"]["trans_err_mm"]["mean"]
    except FileNotFoundError:
        raise InputError(f"{path}: no such file; give a folder written by `bronchopt evaluate`.") from None
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{path}: not a bronchopt summary ({e}).") from None
    return summary



def text_table(summaries: Sequence[dict]) -> str:
    """A compact terminal table over all pairs: means (± std for the pose errors), rates in %."""
    head = ("method", "level", "n", "init mm", "init rad", "trans mm", "rot rad", "DS", "NC", "SI", "ms",
            "in-lumen", "<2mm/.1", "<5mm/.2")
    rows = [head]
    for summary in summaries:
        for lvl in LEVEL_KEYS:
            b = summary["levels"][lvl]
            a = b["all_pairs"]

            def m(stats: dict, d: int, spread: bool = False) -> str:
                if stats["n"] == 0 or math.isnan(stats["mean"]):
                    return "–"
                return f"{stats['mean']:.{d}f}" + (f"±{stats['std']:.{d}f}" if spread else "")

            rows.append((summary["method"], _LEVEL_NAMES[lvl], str(b["n"]), m(b["initial"]["trans_err_mm"], 2),
                         m(b["initial"]["rot_err_rad"], 3), m(a["trans_err_mm"], 2, True), m(a["rot_err_rad"], 3, True),
                         m(a["ds"], 3), m(a["nc"], 3), m(a["si"], 3), m(a["ms"], 1), _pct(b["in_lumen_rate"]),
                         _pct(b["acc_2mm_0.1rad"]), _pct(b["acc_5mm_0.2rad"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)
