"""PNG plots of the evaluation tables (matplotlib, headless ``Agg`` backend).

Each plot is drawn from a table dict of :func:`karl.eval.experiments.run_experiment`; error bars are
the 95 % Wilson intervals of the cells.  :func:`write_plots` writes whichever plots the given tables
allow:

* ``success_vs_speed.png`` — experiment A: success per object speed, one line per method;
* ``success_within_time.png`` — experiment B: success within each time limit;
* ``success_per_object.png`` — the per-object table: success per object, grouped bars per method;
* ``outcomes_per_method.png`` — stacked outcome shares per method (experiment D's pooled row, else
  the first row of the per-object table, else of A).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

OUTCOME_COLOURS = {"success": "#2e7d32", "timeout": "#f9a825", "collision": "#c62828",
                   "tracking_failure": "#6a1b9a", "grasp_failure": "#546e7a"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _by_method(cells: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for c in cells:
        out.setdefault(c["label"], []).append(c)
    return out


def _err(cells: list[dict[str, Any]]) -> np.ndarray:
    """(2, n) asymmetric error bars from the cells' success intervals (percentage points)."""
    v = np.array([c["success_pct"] for c in cells], float)
    lo = np.array([(c.get("success_ci95") or [None, None])[0] or 0.0 for c in cells], float)
    hi = np.array([(c.get("success_ci95") or [None, None])[1] or 0.0 for c in cells], float)
    return np.clip(np.vstack([v - lo, hi - v]), 0.0, None)


def plot_lines(table: dict[str, Any], path: Path, xlabel: str, title: str) -> Path:
    """Success (%) per row, one line per method, with 95 % intervals and the paper's KARL/EARL dashed."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for label, cells in _by_method(table["rows"]).items():
        x = np.arange(len(cells))
        y = [c["success_pct"] for c in cells]
        line = ax.errorbar(x, y, yerr=_err(cells), marker="o", capsize=3, label=f"{label} (ours)")
        paper = [c.get("paper_success_pct") for c in cells]
        if any(p is not None for p in paper):
            ax.plot(x, [np.nan if p is None else p for p in paper], ls="--", color=line[0].get_color(), alpha=0.6,
                    label=f"{label} (paper)")
        ax.set_xticks(x, [c["row"] for c in cells])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success (% of episodes)")
    ax.set_ylim(0, 102)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_per_object(table: dict[str, Any], path: Path) -> Path:
    """Success (%) per object, grouped bars per method, over every row that reports per object."""
    plt = _plt()
    cells = [c for c in table["rows"] if c.get("per_object")]
    labels = list(dict.fromkeys(c["label"] for c in cells))
    objects: list[str] = []
    for c in cells:
        objects += [o for o in c["per_object"] if o not in objects]
    fig, ax = plt.subplots(figsize=(max(6.4, 0.5 * len(objects) * max(1, len(labels))), 4.2), dpi=110)
    width = 0.8 / max(1, len(labels))
    x = np.arange(len(objects))
    for k, label in enumerate(labels):
        vals = np.full(len(objects), np.nan)
        for c in cells:
            if c["label"] == label:
                for i, o in enumerate(objects):
                    if o in c["per_object"]:
                        vals[i] = c["per_object"][o]["success_pct"]
        ax.bar(x + (k - (len(labels) - 1) / 2) * width, vals, width, label=label)
    ax.set_xticks(x, objects, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("success (% of episodes)")
    ax.set_ylim(0, 102)
    ax.set_title(table["title"], fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_outcomes(cells: list[dict[str, Any]], path: Path, title: str) -> Path:
    """Stacked outcome shares (% of episodes) per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    x = np.arange(len(cells))
    bottom = np.zeros(len(cells))
    for name, colour in OUTCOME_COLOURS.items():
        v = np.array([c.get(f"{name}_pct") or 0.0 for c in cells], float)
        ax.bar(x, v, 0.6, bottom=bottom, color=colour, label=name.replace("_", " "))
        bottom += v
    ax.set_xticks(x, [c["label"] for c in cells], fontsize=8)
    ax.set_ylabel("% of episodes")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_plots(out: Path, tables: dict[str, dict[str, Any]]) -> list[Path]:
    """Every plot the tables allow (module docstring); returns the files written."""
    out = Path(out)
    done: list[Path] = []
    if "speed" in tables:
        done.append(plot_lines(tables["speed"], out / "success_vs_speed.png", "object motion", tables["speed"]["title"]))
    if "time-limit" in tables:
        done.append(plot_lines(tables["time-limit"], out / "success_within_time.png", "time limit",
                               tables["time-limit"]["title"]))
    if "objects" in tables:
        done.append(plot_per_object(tables["objects"], out / "success_per_object.png"))
    source = None
    if "tracking-loss" in tables:
        source = [c for c in tables["tracking-loss"]["rows"] if c["row"] == "overall"], "D: overall"
    elif "objects" in tables:
        first = tables["objects"]["rows"][0]["row"]
        source = [c for c in tables["objects"]["rows"] if c["row"] == first], f"final-stage distribution, {first}"
    elif "speed" in tables:
        first = tables["speed"]["rows"][0]["row"]
        source = [c for c in tables["speed"]["rows"] if c["row"] == first], f"A: {first}"
    if source and source[0]:
        done.append(plot_outcomes(source[0], out / "outcomes_per_method.png", f"Outcomes per method ({source[1]})"))
    return done
