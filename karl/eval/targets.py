"""Check a report folder against its targets (``config/targets.toml``), and explain each miss from the run's own data.

A target is one of four kinds (the file's header gives the fields):

* ``cell``: a rate (% of episodes) of one method in one table row against a floor or a ceiling;
* ``ahead``: a method's success above each other method's, row by row, over several tables;
* ``order``: success rising along a list of methods in every row of a table (the paper's ablation order);
* ``spread``: the std across training seeds of a method's success, at most a number of points.

Status of a target, from the tables' JSON alone (no simulation):

* ``met``;
* ``inside``: missed, but by less than the noise: a cell's 95 % Wilson interval holds the target value, or,
  for ``ahead`` and ``order``, the intervals of every pair that is out of place overlap;
* ``missed``: beyond that;
* ``absent``: the folder holds no table (or seed spread) the target reads.

The *cause* of a miss is read from the same cells: how the failed episodes ended (collision, timeout, tracking
failure, failed grasp), the grasp phase of the collisions, and the objects that hold most of them; for a method
behind another, the outcome where it loses the most.  ``analysis`` names where the project measured a cause at more
depth (docs), which a run's counts cannot show.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from karl.config.schema import load_file
from karl.errors import ConfigError, KarlError

SUPPORTED_VERSION = 1

#: Outcome columns of a cell, in the order a cause names them (they sum to 100 % of the cell's episodes).
FAILURES = ("collision", "timeout", "tracking_failure", "grasp_failure")
METRICS = ("success",) + FAILURES
STATUSES = ("met", "inside", "missed", "absent")

Kind = Literal["cell", "ahead", "order", "spread"]
Metric = Literal["success", "collision", "timeout", "tracking_failure", "grasp_failure"]


@dataclass(frozen=True)
class Target:
    """One target (see ``config/targets.toml`` for what each field means per kind; rates in %)."""

    id: str
    kind: Kind
    source: str
    table: str = ""
    row: str = ""
    method: str = ""
    metric: Metric = "success"
    op: Literal[">=", "<="] = ">="
    value: float | None = None
    methods: tuple[str, ...] = ()
    others: tuple[str, ...] = ()
    tables: tuple[str, ...] = ()
    analysis: str = ""

    def validate(self) -> None:
        need = {"cell": ("table", "row", "method", "value"), "ahead": ("method", "others", "tables"),
                "order": ("table", "methods"), "spread": ("method", "value")}[self.kind]
        missing = [f for f in need if getattr(self, f) in ("", (), None)]
        if missing:
            raise ConfigError(f"target {self.id!r} ({self.kind}) needs {', '.join(missing)}")
        if self.kind == "order" and len(self.methods) < 2:
            raise ConfigError(f"target {self.id!r}: an order needs at least two methods")
        if self.value is not None and not (math.isfinite(self.value) and 0.0 <= self.value <= 100.0):
            raise ConfigError(f"target {self.id!r}: value must be a rate in [0, 100] (got {self.value})")


@dataclass(frozen=True)
class TargetsConfig:
    """``config/targets.toml``: the targets a report is checked against, in the order the report lists them."""

    version: int
    targets: tuple[Target, ...]

    def validate(self) -> None:
        ids = [t.id for t in self.targets]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(f"targets: duplicate id(s) {dup}")


def load_targets(path: str | Path | None = None) -> TargetsConfig:
    """Read and validate a targets file (the built-in ``config/targets.toml`` when ``path`` is None)."""
    return load_file(TargetsConfig, path, "targets", SUPPORTED_VERSION)


# --------------------------------------------------------------------------- reading the folder
def read_tables(out: Path) -> dict[str, dict[str, Any]]:
    """The tables' JSON in a report folder, by file stem (``speed``, ``time-limit``, ...), and ``seeds``."""
    out = Path(out)
    if not out.is_dir():
        raise KarlError(f"{out} is not a report folder (run `karl eval all --out {out}` first)")
    return {p.stem: json.loads(p.read_text()) for p in sorted(out.glob("*.json")) if p.stem != "run"}


def _cells(res: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for c in res.get("rows", []):
        rows.setdefault(c["row"], {})[c["method"]] = c
    return rows


def _short(res: dict[str, Any], fallback: str) -> str:
    """A table's short name for a cause: "A", ..., "E"; the per-object table by its file name."""
    head = str(res.get("title", "")).split(":")[0]
    return head if ":" in str(res.get("title", "")) and len(head) <= 2 else fallback


def _count(cell: dict[str, Any], key: str) -> int:
    """Episodes of a cell behind a percentage (``<key>_pct`` of ``episodes``)."""
    return int(round(cell.get(f"{key}_pct", 0.0) * cell.get("episodes", 0) / 100.0))


def _fmt_cell(cell: dict[str, Any], metric: str = "success") -> str:
    v, ci = cell.get(f"{metric}_pct"), cell.get(f"{metric}_ci95")
    if v is None:
        return "–"
    return f"{v:.1f}" + (f" [{ci[0]:.1f}, {ci[1]:.1f}]" if ci and ci[0] is not None else "")


def _overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    (alo, ahi), (blo, bhi) = a["success_ci95"], b["success_ci95"]
    return alo <= bhi and blo <= ahi


# --------------------------------------------------------------------------- causes
def _objects_holding(cell: dict[str, Any], key: str, total: int) -> str:
    """The objects that hold most of a cell's ``key`` episodes (``key`` = "failure" for all failures)."""
    per = cell.get("per_object") or {}
    counts = []
    for name, o in per.items():
        n = o.get("episodes", 0)
        pct = 100.0 - o.get("success_pct", 100.0) if key == "failure" else o.get(f"{key}_pct", 0.0)
        counts.append((int(round(pct * n / 100.0)), name))
    counts = sorted((c for c in counts if c[0] > 0), reverse=True)
    if not counts or total <= 0:
        return ""
    top, held = [], 0
    for k, name in counts:  # the fewest objects that hold at least half of them, at most three
        top.append(f"{name} {k}")
        held += k
        if held * 2 >= total or len(top) == 3:
            break
    return f"{' and '.join(top) if len(top) <= 2 else ', '.join(top)} of the {total}"


def _collision_phases(cell: dict[str, Any]) -> str:
    ph = cell.get("collisions_by_phase_pct") or {}
    n = cell.get("episodes", 0)
    parts = [f"{'approach' if p == 'open' else p} {int(round(v * n / 100.0))}" for p, v in ph.items() if v > 0]
    return f" ({', '.join(parts)})" if parts else ""


def failure_cause(cell: dict[str, Any], metric: str = "success") -> str:
    """How a cell's failed episodes ended, in counts, and which objects hold most of them.

    ``metric`` "success" explains every failure; a failure column (e.g. "collision") explains that one."""
    n = cell.get("episodes", 0)
    if metric == "success":
        total = n - _count(cell, "success")
        if total <= 0:
            return "no failed episode"
        parts = []
        for k in FAILURES:
            c = _count(cell, k)
            if c:
                name = k.replace("_", " ") + ("s" if c != 1 else "")
                parts.append(f"{c} {name}" + (_collision_phases(cell) if k == "collision" else ""))
        where = _objects_holding(cell, "failure", total)
        return f"{total} failed of {n}: " + ", ".join(parts) + (f"; {where}" if where else "")
    total = _count(cell, metric)
    name = metric.replace("_", " ")
    if total <= 0:
        return f"no {name}"
    where = _objects_holding(cell, metric, total)
    return (f"{total} {name}{'s' if total != 1 else ''} of {n}" + (_collision_phases(cell) if metric == "collision" else "")
            + (f"; {where}" if where else ""))


def behind_cause(a: dict[str, Any], b: dict[str, Any]) -> str:
    """Where method ``a`` loses most against ``b`` in one row: the failure outcome with the largest excess."""
    diffs = [(a.get(f"{k}_pct", 0.0) - b.get(f"{k}_pct", 0.0), k) for k in FAILURES]
    d, k = max(diffs)
    if d <= 0:
        return ""
    return f"{a['label']} has more {k.replace('_', ' ')}s ({a[f'{k}_pct']:.1f} against {b[f'{k}_pct']:.1f} %)"


# --------------------------------------------------------------------------- checking
def _result(t: Target, status: str, target: str, measured: str, cause: str = "", cells: list | None = None) -> dict:
    return {"id": t.id, "kind": t.kind, "status": status, "target": target, "measured": measured,
            "cause": cause if status in ("inside", "missed") else "", "source": t.source, "analysis": t.analysis,
            "cells": cells or []}


def _check_cell(t: Target, tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    metric = t.metric.replace("_", " ")
    want = f"{t.method} {metric} {t.op.replace('>=', '≥').replace('<=', '≤')} {t.value:g} % in {t.table} / {t.row}"
    res = tables.get(t.table)
    rows = _cells(res) if res else {}
    picked = [(r, m[t.method]) for r, m in rows.items() if t.method in m and (t.row == "*" or r == t.row)]
    if not picked:
        return _result(t, "absent", want, "–")
    out, worst = [], "met"
    for row, c in picked:
        v, ci = c[f"{t.metric}_pct"], c.get(f"{t.metric}_ci95") or (None, None)
        ok = v >= t.value - 1e-9 if t.op == ">=" else v <= t.value + 1e-9
        inside = ci[0] is not None and ci[0] - 1e-9 <= t.value <= ci[1] + 1e-9
        status = "met" if ok else ("inside" if inside else "missed")
        worst = max(worst, status, key=STATUSES.index)
        out.append({"table": t.table, "row": row, "method": t.method, "value": v,
                    "ci95": list(ci), "status": status,
                    "cause": "" if ok else failure_cause(c, t.metric)})
    if t.row == "*":
        measured = "; ".join(f"{o['row']} {o['value']:.1f}" for o in out)
        cause = "; ".join(f"{o['row']}: {o['cause']}" for o in out if o["cause"])
    else:
        measured, cause = _fmt_cell(picked[0][1], t.metric), out[0]["cause"]
    return _result(t, worst, want, measured, cause, out)


def _pair(a: dict[str, Any], b: dict[str, Any], where: str) -> dict[str, Any]:
    """One out-of-place pair: ``a`` should be above ``b`` and is not."""
    inside = _overlap(a, b)
    return {"where": where, "above": b["method"], "below": a["method"], "values": [a["success_pct"], b["success_pct"]],
            "status": "inside" if inside else "missed",
            "text": f"{where}: {a['label']} {_fmt_cell(a)} against {b['label']} {_fmt_cell(b)}"
                    f" ({'inside' if inside else 'beyond'} the intervals)",
            "cause": behind_cause(a, b)}


def _verdict(t: Target, want: str, pairs: list[dict[str, Any]], compared: int) -> dict[str, Any]:
    if not compared:
        return _result(t, "absent", want, "–")
    status = "met" if not pairs else ("inside" if all(p["status"] == "inside" for p in pairs) else "missed")
    measured = f"{compared - len(pairs)} of {compared} rows" if t.kind == "ahead" else (
        "in order in every row" if not pairs else f"{len(pairs)} pair(s) out of order")
    beyond = [p for p in pairs if p["status"] == "missed"] or pairs
    cause = "; ".join(p["text"] + (f", {p['cause']}" if p["cause"] else "") for p in beyond)
    if len(beyond) < len(pairs):
        cause += f"; behind inside the intervals in {len(pairs) - len(beyond)} more"
    return _result(t, status, want, measured, cause, pairs)


def _check_ahead(t: Target, tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    want = f"{t.method} ahead of {', '.join(t.others)} in every row of {', '.join(t.tables)}"
    pairs, compared = [], 0
    for name in t.tables:
        res = tables.get(name)
        if not res:
            continue
        for row, m in _cells(res).items():
            for other in t.others:
                if t.method in m and other in m:
                    compared += 1
                    if not m[t.method]["success_pct"] > m[other]["success_pct"]:
                        pairs.append(_pair(m[t.method], m[other], f"{_short(res, name)} {row}"))
    return _verdict(t, want, pairs, compared)


def _check_order(t: Target, tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    want = f"success rising along {' < '.join(t.methods)} in {t.table}"
    res = tables.get(t.table)
    pairs, compared = [], 0
    for row, m in (_cells(res) if res else {}).items():
        if not all(x in m for x in t.methods):
            continue
        compared += 1
        for lo, hi in zip(t.methods, t.methods[1:]):
            if not m[hi]["success_pct"] > m[lo]["success_pct"]:
                pairs.append(_pair(m[hi], m[lo], f"{_short(res, t.table)} {row}"))
    return _verdict(t, want, pairs, compared)


def _check_spread(t: Target, tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    want = f"std of {t.method}'s success across training seeds ≤ {t.value:g} points"
    s = (tables.get("seeds") or {}).get("spread", {}).get(t.method, {}).get("success_pct")
    if not s or s.get("std") is None:
        return _result(t, "absent", want, "–")
    status = "met" if s["std"] <= t.value + 1e-9 else "missed"
    measured = f"{s['mean']:.1f} ± {s['std']:.1f} over {s['n']} seeds"
    return _result(t, status, want, measured, f"std {s['std']:.1f} over {s['n']} seeds")


def check_targets(out: str | Path, targets: TargetsConfig | None = None,
                  tables: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Every target against the tables in report folder ``out`` (or ``tables``, as :func:`read_tables` gives
    them, when the caller has read them already): one JSON-ready dict per target, in file order (``id``, ``kind``,
    ``status``, ``target``, ``measured``, ``cause``, ``source``, ``analysis``, ``cells``)."""
    cfg = targets or load_targets()
    if tables is None:
        tables = read_tables(Path(out))
    check = {"cell": _check_cell, "ahead": _check_ahead, "order": _check_order, "spread": _check_spread}
    return [check[t.kind](t, tables) for t in cfg.targets]


def tally(results: list[dict[str, Any]]) -> dict[str, int]:
    """How many targets have each status."""
    return {s: sum(r["status"] == s for r in results) for s in STATUSES}


STATUS_TEXT = {"met": "met", "inside": "short, inside the 95 % interval", "missed": "**missed**", "absent": "not run"}


def targets_markdown(results: list[dict[str, Any]]) -> list[str]:
    """The report's "Targets" section: one line per target with its status and, for a miss, its cause."""
    n = tally(results)
    lines = ["## Targets", "",
             f"Checked against `karl/config/targets.toml` (the KARL paper's numbers as floors, and the project's own): "
             f"**{n['met']} met**, {n['inside']} short but inside the 95 % interval, {n['missed']} missed"
             + (f", {n['absent']} not run here" if n["absent"] else "")
             + " of " + str(len(results)) + ". A cause is counted from this run's episodes (how the failed episodes "
             "ended, the collisions' grasp phase, the objects holding most of them); the last column points at the "
             "deeper analysis.", "",
             "| target | source | measured | status | cause (this run) | analysis |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        cells = [f"`{r['id']}` {r['target']}", r["source"], r["measured"], STATUS_TEXT[r["status"]],
                 r["cause"] or "–", r["analysis"] if r["cause"] and r["analysis"] else "–"]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return lines + [""]
