"""Summaries of evaluated pairs: `summary.json` (DESIGN §6 reporting) and tables like the paper's Table 2.

`summary.json`:

    {"method", "dataset", "blank",
     "levels": {"easy" | "medium" | "hard" | "all": {
         "n", "failed", "in_lumen_rate", "acc_2mm_0.1rad", "acc_5mm_0.2rad", "worse_rate", "precise_rate",
         "all_pairs":      {metric: {"mean", "std", "median", "n"}},
         "in_lumen_pairs": {metric: {...}},
         "initial": {"trans_err_mm": {...}, "rot_err_rad": {...}},
         "confidence": {"mean", "std", "median", "n"}}},
     "options", "run", "provenance"}        (the last three added by `harness.evaluate`)

with metrics `trans_err_mm, rot_err_rad, ds, nc, si, ms`. Accuracy rates count every pair of the level
(a pair whose estimate left the lumen counts as inaccurate). `failed` counts the pairs whose method
failed; they are in `n` and in every statistic at their initial pose. `worse_rate` is the share of pairs
made worse than the initial pose, `precise_rate` the share within 1 mm and 0.05 rad (DESIGN §6,
`metrics.worse_than_initial` / `metrics.precise`). `std` is the population std; undefined values (NaN,
e.g. DS of an empty view, the confidence of a method that does not judge itself) are left out of each
statistic and `n` says how many were used.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Protocol, Sequence

from bronchopt.dataset.sampling import LEVELS
from bronchopt.errors import InputError
import numpy as np

from bronchopt.eval.metrics import accuracy_rates, precise, summarize, worse_than_initial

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
    confidence: float
    status: str


def _stats(results: Sequence[_Scored]) -> dict:
    return {m: summarize([getattr(r, m) for r in results]) for m in METRICS}


def level_summary(results: Sequence[_Scored]) -> dict:
    """The summary block of one level (or of all pairs)."""
    inside = [r for r in results if r.in_lumen]
    n = len(results)
    rates = accuracy_rates([r.trans_err_mm for r in results], [r.rot_err_rad for r in results]) if n else \
        {"acc_2mm_0.1rad": math.nan, "acc_5mm_0.2rad": math.nan}
    t, r = np.array([x.trans_err_mm for x in results]), np.array([x.rot_err_rad for x in results])
    t0, r0 = np.array([x.init_trans_err_mm for x in results]), np.array([x.init_rot_err_rad for x in results])
    return {
        "n": n,
        "failed": sum(x.status == "failed" for x in results),
        "in_lumen_rate": len(inside) / n if n else math.nan,
        **rates,
        "worse_rate": float(np.mean(worse_than_initial(t, r, t0, r0))) if n else math.nan,
        "precise_rate": float(np.mean(precise(t, r))) if n else math.nan,
        "all_pairs": _stats(results),
        "in_lumen_pairs": _stats(inside),
        "initial": {
            "trans_err_mm": summarize([r.init_trans_err_mm for r in results]),
            "rot_err_rad": summarize([r.init_rot_err_rad for r in results]),
        },
        "confidence": summarize([r.confidence for r in results]),
    }


def build_summary(results: Iterable[_Scored], method: str, dataset: str, blank: bool = False) -> dict:
    results = list(results)
    levels = {lvl: level_summary([r for r in results if r.level == lvl]) for lvl in LEVELS}
    levels["all"] = level_summary(results)
    return {"method": method, "dataset": dataset, "blank": bool(blank), "levels": levels}


def _fmt(s: dict, digits: int) -> str:
    if s["n"] == 0 or math.isnan(s["mean"]):
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f} ({s['median']:.{digits}f})"


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.1f}"


_COLUMNS = (("trans_err_mm", "trans. err (mm)", 2), ("rot_err_rad", "rot. err (rad)", 3), ("ds", "DS", 3),
            ("nc", "NC", 3), ("si", "SI", 3), ("ms", "ms/pair", 1))
_LEVEL_NAMES = {"easy": "Easy", "medium": "Medium", "hard": "Hard", "all": "Average"}


def _label(summary: dict) -> str:
    """The method's name, marked when it ran on blank frames."""
    return summary["method"] + (" (blank)" if summary.get("blank") else "")


def _rates(b: dict) -> list[str]:
    """Worse-than-initial %, precise % and failed pairs of a level block (older summaries lack them)."""
    failed = b.get("failed")
    return [_pct(b.get("worse_rate", math.nan)), _pct(b.get("precise_rate", math.nan)),
            "–" if failed is None else str(failed)]


def _table(summaries: Sequence[dict], subset: str) -> list[str]:
    head = ["method", "level", "n", "initial trans (mm)", "initial rot (rad)",
            *[c[1] for c in _COLUMNS], "in-lumen %", "<2 mm & <0.1 rad %", "<5 mm & <0.2 rad %",
            "worse than initial %", "≤1 mm & ≤0.05 rad %", "failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for summary in summaries:
        for lvl in LEVEL_KEYS:
            b = summary["levels"][lvl]
            stats = b[subset]
            cells = [_label(summary), _LEVEL_NAMES[lvl], str(stats["trans_err_mm"]["n"]),
                     _fmt(b["initial"]["trans_err_mm"], 2), _fmt(b["initial"]["rot_err_rad"], 3),
                     *[_fmt(stats[key], d) for key, _, d in _COLUMNS],
                     _pct(b["in_lumen_rate"]), _pct(b["acc_2mm_0.1rad"]), _pct(b["acc_5mm_0.2rad"]), *_rates(b)]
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
              "count every pair of the level; so do worse than initial (final error above the initial one by "
              "> 1 mm or > 0.05 rad) and ≤1 mm & ≤0.05 rad (precise). Failed: pairs whose method raised or "
              "returned a bad pose, scored at their initial pose. Rates are over all pairs in both tables. "
              "Paper's initial errors: "
              + ", ".join(f"{_LEVEL_NAMES[k]} {t} mm / {r} rad" for k, (t, r) in PAPER_INITIAL.items()) + ".", ""]
    return "\n".join(lines)


def summary_markdown(summary: dict) -> str:
    blank = " (blank frames: uniform grey, no image evidence)" if summary.get("blank") else ""
    return comparison_markdown([summary], title=f"{summary['method']} on {summary['dataset']}{blank}")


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
            "in-lumen", "<2mm/.1", "<5mm/.2", "worse", "precise", "failed")
    rows = [head]
    for summary in summaries:
        for lvl in LEVEL_KEYS:
            b = summary["levels"][lvl]
            a = b["all_pairs"]

            def m(stats: dict, d: int, spread: bool = False) -> str:
                if stats["n"] == 0 or math.isnan(stats["mean"]):
                    return "–"
                return f"{stats['mean']:.{d}f}" + (f"±{stats['std']:.{d}f}" if spread else "")

            rows.append((_label(summary), _LEVEL_NAMES[lvl], str(b["n"]), m(b["initial"]["trans_err_mm"], 2),
                         m(b["initial"]["rot_err_rad"], 3), m(a["trans_err_mm"], 2, True), m(a["rot_err_rad"], 3, True),
                         m(a["ds"], 3), m(a["nc"], 3), m(a["si"], 3), m(a["ms"], 1), _pct(b["in_lumen_rate"]),
                         _pct(b["acc_2mm_0.1rad"]), _pct(b["acc_5mm_0.2rad"]), *_rates(b)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)
