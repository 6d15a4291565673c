"""``karl eval all --out DIR``: every table of the paper's experiments, one report.

:func:`run_all` runs the experiments of ``config/experiments.toml`` (A-E and the per-object table),
optionally the seed spread of the trained methods, and writes into ``DIR``:

* ``<experiment>.json`` (the table as :func:`karl.eval.experiments.run_experiment` returns it) and
  ``<experiment>.csv`` (one line per cell: rates with 95 % Wilson intervals, the paper's numbers);
* ``seeds.json`` / ``seeds.csv`` when seed policies are given: the same distribution per training seed,
  with mean ± std across seeds;
* PNG plots (:mod:`karl.eval.plots`): success vs object speed, success within the time limit,
  per-object success, stacked outcome breakdown per method;
* ``report.md``: every table with intervals and the paper's numbers beside ours, the seed spread,
  the plots and the conditions each number was measured under (simulator, perception, arm limits,
  judge, objects, episodes, seed).

Each table is written as soon as it is done, so an interrupted run keeps what it finished;
:func:`write_report` rebuilds ``report.md`` and the plots from the JSON files alone.
"""

from __future__ import annotations

import csv
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError

#: Tables in report order (experiment names of config/experiments.toml).
TABLES = ("speed", "time-limit", "workspace", "tracking-loss", "ablation", "objects")
#: Outcome columns of the CSV files and the report (``<name>_pct``).
COLUMNS = ("success", "timeout", "collision", "tracking_failure", "grasp_failure")
#: The paper reports these (``paper_<name>_pct`` in every cell).
PAPER_COLUMNS = ("success", "timeout", "collision", "tracking_failure")


def run_all(
    out: Path,
    *,
    tables: tuple[str, ...] = TABLES,
    episodes: int | None = None,
    seed: int = 0,
    n_envs: int = 128,
    judge: str = "physics",
    objects: str | None = "builtin",
    seed_policies: dict[str, list[Path]] | None = None,
    seed_episodes: int | None = None,
    record_failures: Path | None = None,
    max_failures: int = 5,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> Path:
    """Run ``tables`` (and the seed spread), write every file into ``out``; returns ``out/report.md``.

    Args:
        out: report folder (created; existing table files in it are replaced).
        tables: experiment names, a subset of :data:`TABLES` (or any experiment of the config).
        episodes: episodes per row and method (default: the paper's counts, 1000; D's rows scale).
        seed: evaluation seed; every method meets the same episodes.
        n_envs: parallel envs per batch.
        judge: ``physics`` (default) or ``kinematic``.
        objects: objects of the rows that do not name their own (default: the six built-in objects).
        seed_policies: ``{method: [policy files, one per training seed]}`` for the seed spread.
        seed_episodes: episodes per seed policy (default: ``episodes`` or 1000).
        record_failures: folder for videos and event logs of failed episodes (:mod:`karl.eval.failures`).
        max_failures: failed episodes re-simulated per cell and object.
        on_progress: ``(label, done, total)`` as episodes finish.
    """
    from karl.eval.experiments import get_experiment, run_experiment

    out = Path(out)
    for name in tables:  # unknown names fail now, before any episode
        get_experiment(name)
    for method, paths in (seed_policies or {}).items():
        for p in paths:
            if not Path(p).is_file():
                raise KarlError(f"seed policy for {method!r} not found: {p}")
    policies = policy_records(tables, seed_policies)  # also loads (and so checks) every policy now
    out.mkdir(parents=True, exist_ok=True)
    from karl.sim.config import load_robot_config

    stall = load_robot_config().grasp_judge.finger_stall if judge == "physics" else None
    meta = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "seed": seed, "judge": judge,
            **({"finger_stall": stall} if stall else {}), "objects": objects,
            "episodes": episodes, "n_envs": n_envs, **environment(), "policies": policies, "tables": list(tables)}
    _merge_run(out / "run.json", meta)  # conditions that differ from earlier tables in ``out`` fail now
    for name in tables:
        t0 = time.perf_counter()
        stamp = measured_stamp(out)  # the code that runs: its commit when the table starts
        res = run_experiment(name, episodes=episodes, seed=seed, n_envs=n_envs, judge=judge, objects=objects,
                             on_progress=on_progress, record_failures=record_failures, max_failures=max_failures)
        res["wall_s"] = time.perf_counter() - t0
        started = stamp.pop("finished")
        res["measured"] = {**stamp, "started": started, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
        _write_json(out / f"{name}.json", res)
        write_csv(out / f"{name}.csv", res["rows"], name)
        # recorded as each table lands, so a run that stops later still says what its tables were run with
        _write_json(out / "run.json", _merge_run(out / "run.json", {**meta, "tables": [name]}))
    if seed_policies:
        res = seed_spread(seed_policies, episodes=seed_episodes or episodes or 1000, seed=seed, n_envs=n_envs,
                          judge=judge, on_progress=on_progress)
        _write_json(out / "seeds.json", res)
        write_csv(out / "seeds.csv", res["rows"], "seeds")
    _write_json(out / "run.json", _merge_run(out / "run.json", {**meta, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}))
    return write_report(out)


def _merge_run(path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` joined with an earlier ``run.json`` of the same folder (tables run in several commands, e.g.
    in parallel): the earliest start, every policy once, the tables of both; a different seed, judge or
    episode count is refused, since the report would then mix conditions."""
    if not path.is_file():
        return meta
    old = json.loads(path.read_text())
    for key in ("seed", "judge", "finger_stall", "episodes", "objects"):
        if old.get(key) != meta.get(key):
            raise KarlError(f"{path.parent} holds tables run with {key} {old.get(key)!r}, not {meta.get(key)!r}: "
                            f"use another --out folder")
    files = {p["file"]: p for p in old.get("policies", [])}
    files.update({p["file"]: p for p in meta.get("policies", [])})
    return {**meta, "started": min(old.get("started", meta["started"]), meta["started"]),
            "tables": sorted(set(old.get("tables", [])) | set(meta.get("tables", []))),
            "policies": list(files.values())}


def _shown_path(path: str | Path) -> str:
    """A policy file as the report names it: relative to the working folder when inside it (so one file
    given as ``assets/policies/karl.pt`` and by its absolute path is one entry), else absolute."""
    p = Path(path).resolve()
    try:
        return p.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(p)


def policy_records(tables: tuple[str, ...], seed_policies: dict[str, list[Path]] | None = None) -> list[dict[str, Any]]:
    """What each evaluated policy is: file, observation layout, curriculum stage and training steps, and
    its provenance (when and at which commit it was recorded).  Observation layout 1 marks the first
    milestone's policies (trained on the easier task, docs/eval.md)."""
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.experiments import PBVS, get_experiment

    files: dict[str, list[str]] = {}
    for name in tables:
        for m in get_experiment(name).methods:
            if m.policy != PBVS:
                path = _shown_path(Path(m.policy) if m.policy.endswith(".pt") else policy_path(m.policy))
                files.setdefault(path, [])
                if m.name not in files[path]:
                    files[path].append(m.name)
    for method, paths in (seed_policies or {}).items():
        for p in paths:
            files.setdefault(_shown_path(p), []).append(f"{method} (seed spread)")
    from karl.control.policy import CHECKSUM_KEY, read_policy_file

    out = []
    for path, methods in files.items():
        pol = KarlPolicy.load(Path(path))
        sha = read_policy_file(Path(path)).get(CHECKSUM_KEY)
        meta = pol.meta
        prov = meta.get("provenance") or {}
        out.append({"file": path, "methods": methods, "obs_layout": pol.obs_layout,
                    "curriculum": meta.get("curriculum"), "stage": meta.get("stage"), "tail": int(meta.get("tail") or 0),
                    "training_seed": meta.get("seed"),
                    "stage_steps": meta.get("steps"), "recorded_at": prov.get("recorded_at"),
                    "git_commit": prov.get("git_commit"), "git_dirty": prov.get("git_dirty"), "weights_sha256": sha})
    return out


def environment() -> dict[str, str]:
    """Versions of what produced a report: karl, MuJoCo, torch, SB3, Python, the machine."""
    import mujoco
    import stable_baselines3
    import torch

    import karl

    return {"karl": getattr(karl, "__version__", "?"), "mujoco": mujoco.__version__, "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "python": platform.python_version(),
            "machine": f"{platform.machine()}, {_cpu_count()} CPU cores"}


def measured_stamp(out: Path | None = None) -> dict[str, Any]:
    """When and from which code a table was measured (a report folder can hold tables of several runs):
    the time now (``finished``), git commit and whether the tree had uncommitted changes (the report folder
    ``out`` left out: a run rewrites its own tables there), MuJoCo's version.  :func:`run_all` takes it as a
    table starts and renames the time ``started``."""
    import mujoco

    from karl.control.provenance import git_commit, git_dirty

    return {"finished": time.strftime("%Y-%m-%d %H:%M:%S"), "git_commit": git_commit(),
            "git_dirty": git_dirty(ignore=[out] if out is not None else ()),
            "mujoco": mujoco.__version__}


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def seed_spread(
    seed_policies: dict[str, list[Path]],
    *,
    experiment: str = "objects",
    row: int = 0,
    episodes: int = 1000,
    seed: int = 0,
    n_envs: int = 128,
    judge: str = "physics",
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Each training seed's policy on one row of ``experiment`` (default: the final-stage distribution
    over the built-in objects); per method the mean ± std (sample std, ddof 1) of each outcome rate."""
    from dataclasses import replace

    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import EvalResult, run_episodes, summarise
    from karl.eval.experiments import get_experiment, method_controller
    from karl.objects.sets import resolve_objects

    exp = get_experiment(experiment)
    r = exp.rows[row]
    names = resolve_objects(r.objects or "builtin")
    methods = {m.name: m for m in exp.methods}
    rows: list[dict[str, Any]] = []
    spread: dict[str, Any] = {}
    for name, paths in seed_policies.items():
        if name not in methods:
            raise KarlError(f"seed spread: {name!r} is not a method of {experiment!r} ({', '.join(methods)})")
        per_seed = []
        for k, path in enumerate(paths):
            pol = KarlPolicy.load(Path(path))
            method = replace(methods[name], policy=str(path))
            controller, cfg = method_controller(method, pol, exp.env_config(r, method))
            cfg = cfg.replace(judge=judge)
            counts = np.full(len(names), episodes // len(names))
            counts[: episodes % len(names)] += 1
            parts = []
            label = f"{name} seed policy {k}"
            for j, obj in enumerate(names):
                if counts[j]:
                    parts.append(run_episodes(controller, cfg.replace(object=obj), int(counts[j]), n_envs=n_envs,
                                              seed=seed, row=100 * row + j,
                                              on_progress=(lambda d, t, label=label: on_progress(label, d, t))
                                              if on_progress else None))
            s = summarise(EvalResult.concat(parts))
            s.update({"method": name, "label": methods[name].label, "row": f"seed policy {k} ({Path(path).name})",
                      "policy": str(path), "training_seed": pol.meta.get("seed")})
            rows.append(s)
            per_seed.append(s)
        spread[name] = {f"{c}_pct": _mean_std([s[f"{c}_pct"] for s in per_seed]) for c in COLUMNS}
    return {"experiment": "seeds", "title": f"Seed spread: {exp.title}, {r.name}", "seed": seed, "judge": judge,
            "episodes_per_policy": episodes, "objects": names, "rows": rows, "spread": spread}


def _mean_std(values: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], float)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else None, "n": int(v.size)}


def write_csv(path: Path, cells: list[dict[str, Any]], experiment: str) -> None:
    """One line per cell: rates (%) with 95 % interval bounds, time to grasp, the paper's numbers."""
    header = ["experiment", "row", "method", "label", "episodes"]
    for c in COLUMNS:
        header += [f"{c}_pct", f"{c}_ci95_lo", f"{c}_ci95_hi"]
    header += ["median_time_to_grasp_s", "premature_grasp_pct", "peak_tcp_p95_m_s"]
    header += [f"paper_{c}_pct" for c in PAPER_COLUMNS]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for cell in cells:
            line = [experiment, cell.get("row"), cell.get("method"), cell.get("label"), cell.get("episodes")]
            for c in COLUMNS:
                lo, hi = cell.get(f"{c}_ci95") or [None, None]
                line += [_fmt(cell.get(f"{c}_pct")), _fmt(lo), _fmt(hi)]
            line += [_fmt(cell.get("median_time_to_grasp_s")), _fmt(cell.get("premature_grasp_pct")),
                     _fmt((cell.get("peak_tcp_speed_m_s") or {}).get("p95"))]
            line += [_fmt(cell.get(f"paper_{c}_pct")) for c in PAPER_COLUMNS]
            w.writerow(line)
    tmp.replace(path)


def _fmt(v: Any) -> str:
    return "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def _write_json(path: Path, data: Any) -> None:
    from karl.jsonio import write_json_atomic  # strict JSON (NaN → null), atomic

    write_json_atomic(path, data)


# --------------------------------------------------------------------------- report.md
def _pct(cell: dict[str, Any], key: str, ci: bool = False) -> str:
    v = cell.get(f"{key}_pct")
    if v is None:
        return "–"
    lo, hi = cell.get(f"{key}_ci95") or [None, None]
    return f"{v:.1f} [{lo:.1f}, {hi:.1f}]" if ci and lo is not None else f"{v:.1f}"


def _paper(cell: dict[str, Any], key: str) -> str:
    v = cell.get(f"paper_{key}_pct")
    return "–" if v is None else f"{v:.2f}"


def _stall_note(judge: str | None, record: dict[str, Any]) -> str:
    """`` (finger stall: RULE)`` for a physics-judged table or run (:func:`karl.sim.config.recorded_finger_stall`);
    "" for the kinematic judge."""
    from karl.sim.config import recorded_finger_stall

    rule = recorded_finger_stall(judge, record)
    return f" (finger stall: {rule})" if rule else ""


def conditions_line(res: dict[str, Any]) -> str:
    """The conditions a table was measured under, in one sentence."""
    c = res.get("conditions", {})
    objs = c.get("objects") or res.get("objects") or []
    objs_s = ", ".join(objs) if len(objs) <= 6 else f"{len(objs)} objects ({', '.join(objs[:3])}, …)"
    per_row = res.get("episodes_per_row") or {}
    eps = ", ".join(f"{k}: {v}" for k, v in per_row.items()) if per_row else str(res.get("episodes_per_policy", ""))
    stall = _stall_note(res.get("judge", c.get("judge")), c)
    return (f"MuJoCo, {res.get('judge', c.get('judge'))}-judged grasps{stall}; "
            f"perception: {c.get('perception', 'oracle')}; "
            f"arm limits: {c.get('limit_profile', 'cell_safe')}; objects: {objs_s}; episodes per cell: {eps}; "
            f"seed {res.get('seed')}{_measured_note(res)}")


def _measured_when(res: dict[str, Any]) -> str:
    """``<date> at <commit>`` of a table that records when it was measured; "" for tables run before the stamp."""
    m = res.get("measured") or {}
    if not m.get("finished"):
        return ""
    commit = (m.get("git_commit") or "?")[:7] + (" + uncommitted changes" if m.get("git_dirty") else "")
    return f"{m['finished'][:10]} at {commit}"


def _measured_note(res: dict[str, Any]) -> str:
    """``; measured <date> at <commit>`` for a table that records it, else ""."""
    when = _measured_when(res)
    return f"; measured {when}" if when else ""


def table_markdown(res: dict[str, Any]) -> list[str]:
    """A table's cells as markdown: ours with 95 % intervals, the paper's beside them."""
    lines = [f"### {res['title']}", "", conditions_line(res), ""]
    lines += ["| row | method | success % [95 % CI] | paper | timeout | paper | collision | paper | tracking failure "
              "| paper | grasp failure | median time to grasp (s) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in res["rows"]:
        med = c.get("median_time_to_grasp_s")
        lines.append(
            f"| {c['row']} | {c['label']} | {_pct(c, 'success', True)} | {_paper(c, 'success')} "
            f"| {_pct(c, 'timeout')} | {_paper(c, 'timeout')} | {_pct(c, 'collision')} | {_paper(c, 'collision')} "
            f"| {_pct(c, 'tracking_failure')} | {_paper(c, 'tracking_failure')} | {_pct(c, 'grasp_failure')} "
            f"| {'–' if med is None else f'{med:.2f}'} |")
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}  # rows with the same objects share a table
    for c in res["rows"]:
        if c.get("per_object"):
            groups.setdefault(tuple(c["per_object"]), []).append(c)
    for names, cells in groups.items():
        lines += ["", "Per object (success %):", ""]
        lines += ["| row | method | " + " | ".join(names) + " |", "| --- | --- | " + " | ".join("---" for _ in names) + " |"]
        for c in cells:
            vals = [c["per_object"][n].get("success_pct") for n in names]
            lines.append(f"| {c['row']} | {c['label']} | " + " | ".join("–" if v is None else f"{v:.1f}" for v in vals)
                         + " |")
    lines += collisions_markdown(res["rows"])
    return lines + [""]


def collisions_markdown(cells: list[dict[str, Any]]) -> list[str]:
    """What the collisions of each cell touched and in which grasp phase they happened (% of the cell's
    episodes per kind and per phase), for the cells that had collisions and were run with the breakdown
    (tables from before it have none; phases came later than kinds)."""
    from karl.sim.collisions import COLLISION_KINDS
    from karl.task.grasp_event import PHASE_NAMES

    rows = [c for c in cells if c.get("collisions_by_kind_pct")]
    if not rows:
        return []
    kinds = [k for k in COLLISION_KINDS[1:] if any(k in c["collisions_by_kind_pct"] for c in rows)]
    phases = [p for p in PHASE_NAMES if any(p in (c.get("collisions_by_phase_pct") or {}) for c in rows)]
    heads = [k.replace("_", " ") for k in kinds] + [f"in {'approach' if p == 'open' else p}" for p in phases]
    lines = ["", "What the collisions touched (% of the cell's episodes; hand = gripper body, palm and camera, "
             "fingers only off the object; arm = the UR5e's links; static = table and obstacles)"
             + (" and the grasp phase they happened in (approach = gripper open)" if phases else "") + ":", "",
             "| row | method | " + " | ".join(heads) + " |",
             "| --- | --- | " + " | ".join("---" for _ in heads) + " |"]
    for c in rows:
        v, ph = c["collisions_by_kind_pct"], c.get("collisions_by_phase_pct") or {}
        vals = [f"{v.get(k, 0.0):.1f}" for k in kinds] + [f"{ph.get(p, 0.0):.1f}" for p in phases]
        lines.append(f"| {c['row']} | {c['label']} | " + " | ".join(vals) + " |")
    return lines


def format_mean_std(v: dict[str, Any]) -> str:
    """A seed-spread entry (``mean``, ``std`` in percentage points) as "m ± s"; "–" without a mean."""
    if v["mean"] is None:
        return "–"
    return f"{v['mean']:.1f}" + ("" if v["std"] is None else f" ± {v['std']:.1f}")


def seeds_markdown(res: dict[str, Any]) -> list[str]:
    lines = [f"### {res['title']}", "", conditions_line(res), "",
             "| method | policy | success % [95 % CI] | timeout | collision | tracking failure | grasp failure |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for c in res["rows"]:
        lines.append(f"| {c['label']} | {c['row']} | {_pct(c, 'success', True)} | {_pct(c, 'timeout')} "
                     f"| {_pct(c, 'collision')} | {_pct(c, 'tracking_failure')} | {_pct(c, 'grasp_failure')} |")
    lines += ["", "Mean ± std across training seeds (percentage points):", "",
              "| method | seeds | success | timeout | collision | tracking failure |", "| --- | --- | --- | --- | --- | --- |"]
    for m, s in res["spread"].items():
        def ms(k: str) -> str:
            return format_mean_std(s[f"{k}_pct"])
        lines.append(f"| {m} | {s['success_pct']['n']} | {ms('success')} | {ms('timeout')} | {ms('collision')} "
                     f"| {ms('tracking_failure')} |")
    return lines + [""]


def write_report(out: Path) -> Path:
    """``out/report.md`` and the plots, from the JSON files in ``out`` (no simulation)."""
    from karl.eval.plots import write_plots

    out = Path(out)
    from karl.eval.targets import read_tables

    everything = read_tables(out)  # the tables and seeds.json
    tables = {k: v for k, v in everything.items() if k != "seeds"}
    if not tables:
        raise KarlError(f"{out} holds no table JSON (run `karl eval all --out {out}` first)")
    run = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    plots = write_plots(out, tables)
    order = [t for t in TABLES if t in tables] + [t for t in tables if t not in TABLES]
    lines = ["# KARL evaluation report", "",
             "Generated by `karl eval all` from the JSON files in this folder (no hand-edited numbers). "
             "Every rate is a percentage of episodes with its 95 % Wilson interval; \"paper\" columns are the "
             "published numbers of the KARL paper (Isaac Gym, 1000 envs), shown for comparison, not measured here.",
             ""]
    if run:
        stall = _stall_note(run.get("judge"), run)
        lines += [f"Run: seed {run.get('seed')}, judge {run.get('judge')}{stall}, objects {run.get('objects')}, "
                  f"episodes per cell {run.get('episodes') or 'paper counts'}; karl {run.get('karl')}, MuJoCo "
                  f"{run.get('mujoco')}, torch {run.get('torch')}, SB3 {run.get('stable_baselines3')}, Python "
                  f"{run.get('python')}, {run.get('machine')}; started {run.get('started')}, finished "
                  f"{run.get('finished', '–')}.", ""]
        restamped = [t for t in order if _measured_when(tables[t])]
        if restamped and len(restamped) < len(order):
            lines += ["The tables were measured in more than one run: "
                      + ", ".join(f"{t} {_measured_when(tables[t])}" for t in restamped)
                      + f"; the others in the run that started {run.get('started')}.", ""]
    lines += _targets_section(out, everything)
    if run.get("policies"):
        from karl.control.ship import part_label

        lines += ["## Policies", "", "Observation layout 1 marks a first-milestone policy (trained on the easier task "
                  "of docs/eval.md, before the real task); layout 2 policies were trained on the real task.", "",
                  "| file | methods | training seed | obs layout | curriculum, last stage | stage steps | provenance |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in run["policies"]:
            commit = (r.get("git_commit") or "?")[:10] + (" (dirty)" if r.get("git_dirty") else "")
            steps = "–" if r.get("stage_steps") is None else f"{r['stage_steps']:,}"
            stage = part_label(r)
            seed = "–" if r.get("training_seed") is None else r["training_seed"]
            lines.append(f"| `{r['file']}` | {', '.join(r['methods'])} | {seed} | {r['obs_layout']} "
                         f"| {r.get('curriculum')}, {stage} | {steps} | {r.get('recorded_at')} at {commit} |")
        lines.append("")
    lines += methods_markdown(tables[t].get("experiment", t) for t in order)
    if plots:
        lines += ["## Plots", ""] + [f"![{p.stem}]({p.name})" for p in plots] + [""]
    lines += ["## Tables", ""]
    for name in order:
        lines += table_markdown(tables[name])
    if "seeds" in everything:
        lines += ["## Seed spread", ""] + seeds_markdown(everything["seeds"])
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _targets_section(out: Path, tables: dict[str, dict[str, Any]]) -> list[str]:
    """The "Targets" section (``config/targets.toml`` checked against this folder's ``tables``, seeds.json
    included), or nothing when no target reads a table the folder holds."""
    from karl.eval.targets import check_targets, targets_markdown

    results = check_targets(out, tables=tables)
    return targets_markdown(results) if any(r["status"] != "absent" for r in results) else []


def methods_markdown(experiments) -> list[str]:
    """The methods of ``experiments`` with their own env settings (``config/experiments.toml``): which policy
    each runs and, e.g., whether it looks for a lost object with the look-at servo."""
    from karl.eval.experiments import get_experiment, load_experiments

    known = load_experiments()
    seen: dict[str, Any] = {}
    for name in experiments:
        if name in known:
            for m in get_experiment(name).methods:
                seen.setdefault(m.name, m)
    if not seen:
        return []
    lines = ["## Methods", "", "Each method's policy and its own env settings (`karl/config/experiments.toml`); "
             "`lost_control = look_at`: the scripted look-at servo has the arm while the pose is lost (docs/task.md).",
             "", "| method | label | policy | own settings |", "| --- | --- | --- | --- |"]
    for m in seen.values():
        own = ", ".join(f"{k} = {v}" for k, v in m.env.items()) or "–"
        lines.append(f"| `{m.name}` | {m.label} | `{m.policy}` | {own} |")
    return lines + [""]


# --------------------------------------------------------------------------- README block
README_BEGIN = "<!-- karl eval all: begin (generated by scripts/readme_report.py; do not edit) -->"
README_END = "<!-- karl eval all: end -->"


def summary_markdown(out: Path, link: str) -> list[str]:
    """A compact view of a report for the README: success [95 % CI] per table row and method, the paper's
    KARL / EARL beside it, the conditions, and the plots (``link``: the report folder relative to the README)."""
    out = Path(out)
    run = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    stall = _stall_note(run.get("judge"), run)
    lines = [f"From [`{link}/report.md`]({link}/report.md) (`karl eval all --out {link} --episodes "
             f"{run.get('episodes') or 'paper counts'} --seed {run.get('seed')}`): MuJoCo, {run.get('judge')}-judged "
             f"grasps{stall}, cell-safe arm limits, oracle perception with calibrated noise and the measured "
             f"re-registration model, objects {run.get('objects')} (the per-object table names its own), "
             f"{run.get('episodes') or 'the paper’s'} episodes per cell, every method on the same episodes; "
             f"success % [95 % CI] (paper: KARL / EARL).", "",
             "| table | row | KARL | EARL | PBVS | paper KARL / EARL |", "| --- | --- | --- | --- | --- | --- |"]
    for name in TABLES:
        p = out / f"{name}.json"
        if not p.is_file():
            continue
        res = json.loads(p.read_text())
        rows: dict[str, dict[str, dict[str, Any]]] = {}
        for c in res["rows"]:
            rows.setdefault(c["row"], {})[c["method"]] = c
        for row, cells in rows.items():
            def s(m: str) -> str:
                return _pct(cells[m], "success", True) if m in cells else "–"

            paper = [cells[m].get("paper_success_pct") for m in ("karl", "earl") if m in cells]
            paper_s = " / ".join("–" if v is None else f"{v:.1f}" for v in paper) if any(
                v is not None for v in paper) else "–"
            lines.append(f"| {res['title'].split(':')[0]} | {row} | {s('karl')} | {s('earl')} | {s('pbvs')} | {paper_s} |")
    if (out / "seeds.json").is_file():
        spread = json.loads((out / "seeds.json").read_text())["spread"]

        def ms(m: str) -> str:
            v = spread.get(m, {}).get("success_pct")
            return "–" if not v or v["mean"] is None else f"{format_mean_std(v)} ({v['n']} seeds)"

        lines.append(f"| seed spread | final-stage distribution, built-in objects: mean ± std over training seeds "
                     f"| {ms('karl')} | {ms('earl')} | – | – |")
    from karl.eval.targets import check_targets, tally

    results = check_targets(out)
    if any(r["status"] != "absent" for r in results):
        n = tally(results)
        lines += ["", f"Targets (`karl/config/targets.toml`: the paper's numbers as floors, and the project's own): "
                      f"{n['met']} met, {n['inside']} short but inside the 95 % interval, {n['missed']} missed of "
                      f"{len(results) - n['absent']}; [the report]({link}/report.md#targets) gives each with its cause."]
    shipped = [f"`{Path(p['file']).name}` training seed {p['training_seed']}" for p in run.get("policies", [])
               if p.get("training_seed") is not None
               and any(not m.endswith("(seed spread)") for m in p.get("methods", []))]
    if shipped:
        lines += ["", "Policies evaluated: " + ", ".join(shipped) + "."]
    lines.append("")
    lines += [f"![{p.stem}]({link}/{p.name})" for p in sorted(out.glob("*.png"))]
    return lines


def update_readme(readme: Path, out: Path, link: str) -> None:
    """Replace the README's generated block (between :data:`README_BEGIN` and :data:`README_END`)."""
    text = Path(readme).read_text()
    if README_BEGIN not in text or README_END not in text:
        raise KarlError(f"{readme} has no generated report block ({README_BEGIN!r} … {README_END!r})")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    Path(readme).write_text(head + README_BEGIN + "\n" + "\n".join(summary_markdown(out, link)) + "\n" + README_END + tail)
