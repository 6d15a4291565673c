"""The paper's simulated experiments A-E (KARL §V) as reproducible tables: ``karl eval <experiment>``.

Everything about an experiment is data in ``config/experiments.toml``: a base evaluation
distribution, the methods (a shipped policy plus its own env overrides) and the rows (env
overrides per row, e.g. a motion pattern or a workspace), with the published success rates
for comparison.  :func:`run_experiment` evaluates every method on every row with
:func:`karl.eval.episodes.run_episodes` and returns the table as a JSON-able dict:

``{"experiment", "title", "seed", "episodes", "physics_check", "rows": [{"row", "method",
"label", "success_pct", "timeout_pct", "collision_pct", "tracking_failure_pct",
"grasp_failure_pct", "total_failure_pct", "median_time_to_grasp_s", "paper_success_pct", ...}]}``

For ``time-limit`` each method runs once with the 35 s limit and each row reports the share of
episodes grasped within ``time_limit_s``.  With ``pooled`` (``tracking-loss``) a last row pools
the episodes of all rows.  Row ``r`` of method ``m`` uses seed ``seed + 1000 r``: every method
meets the same object starts and motions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from karl.config import builtin_path, check_version, read_toml
from karl.errors import ConfigError, UnknownNameError
from karl.task.env import OUTCOME_NAMES, OUTCOME_RUNNING, OUTCOME_SUCCESS, OUTCOME_TIMEOUT
from karl.task.config import EnvConfig, load_env_config

SUPPORTED_VERSION = 1
#: Outcome columns of every table (percent of episodes).
OUTCOME_COLUMNS = tuple(name for code, name in OUTCOME_NAMES.items() if code != OUTCOME_RUNNING)


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    policy: str  # shipped policy name ("karl", "earl") or a path to a policy file
    env: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Row:
    name: str
    env: dict[str, Any]
    episodes: int | None = None  # None: the experiment's episode count


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    methods: tuple[Method, ...]
    rows: tuple[Row, ...]
    episodes: int
    base_env: dict[str, Any]
    paper: dict[str, tuple[float, ...]]
    time_limits: tuple[float, ...] = ()
    pooled: str = ""

    def env_config(self, row: Row, method: Method, base: EnvConfig | None = None) -> EnvConfig:
        """Validated env settings of one cell: env.toml ← [base] ← row ← method."""
        cfg = (base or load_env_config()).replace(**self.base_env).replace(**row.env)
        return cfg.replace(**method.env)


def load_experiments(path: Path | None = None) -> dict[str, Experiment]:
    """All experiments of ``config/experiments.toml`` (or ``path``), validated."""
    p = Path(path) if path else builtin_path("experiments")
    data = read_toml(p)
    check_version(data, SUPPORTED_VERSION, p)
    base = data.get("base", {})
    methods: dict[str, Method] = {}
    for name, m in data.get("methods", {}).items():
        unknown = set(m) - {"label", "policy", "env"}
        if unknown or "policy" not in m:
            raise ConfigError(f"{p}: method {name!r} needs `policy` (and may have label, env); got {sorted(m)}")
        methods[name] = Method(name, str(m.get("label", name)), str(m["policy"]), dict(m.get("env", {})))
    out: dict[str, Experiment] = {}
    for name, e in data.get("experiments", {}).items():
        try:
            ms = tuple(methods[k] for k in e["methods"])
        except KeyError as err:
            raise ConfigError(f"{p}: experiment {name!r} names unknown method {err.args[0]!r} "
                              f"(known: {', '.join(methods)})") from None
        rows = tuple(Row(str(r["name"]), dict(r.get("env", {})), r.get("episodes")) for r in e["rows"])
        if not rows:
            raise ConfigError(f"{p}: experiment {name!r} has no rows")
        limits = tuple(float(t) for t in e.get("time_limits", ()))
        n_cols = len(limits) if limits else len(rows) + (1 if e.get("pooled") else 0)
        paper = {k: tuple(float(x) for x in v) for k, v in e.get("paper", {}).items()}
        for k, v in paper.items():
            if len(v) != n_cols:
                raise ConfigError(f"{p}: experiment {name!r}: paper[{k!r}] has {len(v)} values, expected {n_cols}")
        exp = Experiment(name, str(e.get("title", name)), ms, rows, int(e.get("episodes", base.get("episodes", 1000))),
                         {**base.get("env", {}), **e.get("env", {})}, paper, limits, str(e.get("pooled", "")))
        for row in exp.rows:  # every cell must give a valid env config
            for m in exp.methods:
                exp.env_config(row, m)
        out[name] = exp
    return out


def get_experiment(name: str, path: Path | None = None) -> Experiment:
    exps = load_experiments(path)
    if name not in exps:
        raise UnknownNameError("experiment", name, list(exps))
    return exps[name]


def _rates(outcomes: np.ndarray) -> dict[str, float]:
    rates = {f"{n}_pct": 100.0 * float(np.mean(outcomes == code)) if outcomes.size else float("nan")
             for code, n in OUTCOME_NAMES.items() if code != OUTCOME_RUNNING}
    rates["total_failure_pct"] = 100.0 - rates["success_pct"]
    return rates


def _cell(row: str, method: Method, outcomes: np.ndarray, times: np.ndarray, paper: float | None) -> dict[str, Any]:
    ok = outcomes == OUTCOME_SUCCESS
    return {
        "row": row, "method": method.name, "label": method.label, "episodes": int(outcomes.size),
        **_rates(outcomes),
        "median_time_to_grasp_s": float(np.median(times[ok])) if ok.any() else float("nan"),
        "paper_success_pct": paper,
    }


def run_experiment(
    name: str,
    *,
    episodes: int | None = None,
    seed: int = 0,
    n_envs: int = 128,
    physics_check: bool = False,
    on_progress: Callable[[str, int, int], None] | None = None,
    path: Path | None = None,
) -> dict[str, Any]:
    """Evaluate every method on every row of experiment ``name``; returns the table (module docstring).

    ``episodes`` overrides the per-row episode counts (rows with their own count are scaled by
    the same factor, so pooled rows keep their proportions).  ``on_progress(cell, done, total)``
    is called as episodes finish.
    """
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import policy_controller, run_episodes
    from karl.eval.stage_eval import method_settings

    exp = get_experiment(name, path)
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes must be ≥ 1 (got {episodes})")
    scale = None if episodes is None else episodes / exp.episodes
    counts = {r.name: (r.episodes or exp.episodes) if scale is None
              else max(1, round((r.episodes or exp.episodes) * scale)) for r in exp.rows}
    policies: dict[str, KarlPolicy] = {}
    cells: list[dict[str, Any]] = []
    pooled: dict[str, list[np.ndarray]] = {}
    for m_i, method in enumerate(exp.methods):
        if method.policy not in policies:
            p = Path(method.policy) if method.policy.endswith(".pt") else policy_path(method.policy)
            policies[method.policy] = KarlPolicy.load(p)
        pol = policies[method.policy]
        for r_i, row in enumerate(exp.rows):
            n = counts[row.name]
            cfg = exp.env_config(row, method)
            if "lost_pose_source" in method.env:  # a test-time ablation: keep only the control rate
                cfg = method_settings(cfg, pol.meta).replace(lost_pose_source=method.env["lost_pose_source"])
            else:
                cfg = method_settings(cfg, pol.meta)
            cfg = cfg.replace(physics_check=physics_check)
            label = f"{method.label} · {row.name}"
            res = run_episodes(
                policy_controller(pol), cfg, n, n_envs=n_envs, seed=seed + 1000 * r_i,
                on_progress=(lambda d, t, label=label: on_progress(label, d, t)) if on_progress else None,
            )
            oc, tt = res.outcome_codes, res.times_to_grasp
            paper = exp.paper.get(method.name)
            if exp.time_limits:
                for k, limit in enumerate(exp.time_limits):
                    # grasped after the limit: a timeout under a `limit`-second episode
                    oc_t = np.where((oc == OUTCOME_SUCCESS) & ~(tt <= limit), OUTCOME_TIMEOUT, oc)
                    cell = _cell(f"{limit:g} s", method, oc_t, tt, paper[k] if paper else None)
                    cell["time_limit_s"] = limit
                    cells.append(cell)
            else:
                cells.append(_cell(row.name, method, oc, tt, paper[r_i] if paper else None))
                pooled.setdefault(method.name, []).extend([oc, tt])
        if exp.pooled:
            oc = np.concatenate(pooled[method.name][0::2])
            tt = np.concatenate(pooled[method.name][1::2])
            paper = exp.paper.get(method.name)
            cells.append(_cell(exp.pooled, method, oc, tt, paper[-1] if paper else None))
    return {
        "experiment": exp.name, "title": exp.title, "seed": seed, "n_envs": n_envs,
        "episodes_per_row": counts,
        "physics_check": physics_check, "rows": cells,
    }
