"""The paper's simulated experiments A-E (KARL §V) as reproducible tables: ``karl eval <experiment>``.

Everything about an experiment is data in ``config/experiments.toml``: a base evaluation
distribution, the methods (a shipped policy plus its own env overrides) and the rows (env
overrides per row, e.g. a motion pattern or a workspace), with the published success rates
for comparison.  :func:`run_experiment` evaluates every method on every row with
:func:`karl.eval.episodes.run_episodes` and returns the table as a JSON-able dict:

``{"experiment", "title", "seed", "episodes_per_row", "judge", "conditions", "rows": [{"row",
"method", "label", "episodes", "success_pct", "success_ci95", "timeout_pct", "timeout_ci95",
"collision_pct", "tracking_failure_pct", "grasp_failure_pct", "total_failure_pct",
"median_time_to_grasp_s", "premature_grasp_pct", "peak_tcp_speed_m_s": {"p50", "p95", "max"},
"paper_success_pct", "paper_timeout_pct", "paper_collision_pct", "paper_tracking_failure_pct",
"per_object"?: {...}}]}`` — every rate with its 95 % Wilson interval; ``paper_*`` is ``None`` where the
paper gives no number.  A method whose policy is ``"pbvs"`` is the classical PBVS controller
(:mod:`karl.control.pbvs`), not a trained policy.

For ``time-limit`` each method runs once with the 35 s limit and each row reports the share of
episodes grasped within ``time_limit_s``.  With ``pooled`` (``tracking-loss``) a last row pools
the episodes of all rows.  Every episode is keyed by ``(seed, row, episode number)``, so every
method meets the same starts, motions, losses and noise, whatever its control rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from karl.config import builtin_path, check_version, read_toml
from karl.errors import ConfigError, UnknownNameError
from karl.task.outcomes import OUTCOME_NAMES, OUTCOME_RUNNING, OUTCOME_SUCCESS, OUTCOME_TIMEOUT
from karl.task.config import EnvConfig, load_env_config

SUPPORTED_VERSION = 1
#: Outcomes besides success that the paper tabulates (``paper_<name>`` tables in experiments.toml).
PAPER_OTHER = ("timeout", "collision", "tracking_failure")
#: The policy name of the classical baseline (no policy file).
PBVS = "pbvs"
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
    objects: str | None = None  # None: the caller's objects (a set or names, karl.objects.sets)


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
    #: the paper's other outcomes: {"timeout" | "collision" | "tracking_failure": {method: values}}
    paper_other: dict[str, dict[str, tuple[float, ...]]] = field(default_factory=dict)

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
        rows = tuple(Row(str(r["name"]), dict(r.get("env", {})), r.get("episodes"), r.get("objects"))
                     for r in e["rows"])
        if not rows:
            raise ConfigError(f"{p}: experiment {name!r} has no rows")
        limits = tuple(float(t) for t in e.get("time_limits", ()))
        n_cols = len(limits) if limits else len(rows) + (1 if e.get("pooled") else 0)
        paper = {k: tuple(float(x) for x in v) for k, v in e.get("paper", {}).items()}
        for k, v in paper.items():
            if len(v) != n_cols:
                raise ConfigError(f"{p}: experiment {name!r}: paper[{k!r}] has {len(v)} values, expected {n_cols}")
        other: dict[str, dict[str, tuple[float, ...]]] = {}
        for metric in PAPER_OTHER:
            table = {k: tuple(float(x) for x in v) for k, v in e.get(f"paper_{metric}", {}).items()}
            for k, v in table.items():  # time-limit tables give the other outcomes once (35 s)
                if len(v) not in ({n_cols, 1} if limits else {n_cols}):
                    raise ConfigError(f"{p}: experiment {name!r}: paper_{metric}[{k!r}] has {len(v)} values, "
                                      f"expected {n_cols}")
            other[metric] = table
        exp = Experiment(name, str(e.get("title", name)), ms, rows, int(e.get("episodes", base.get("episodes", 1000))),
                         {**base.get("env", {}), **e.get("env", {})}, paper, limits, str(e.get("pooled", "")), other)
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


def _paper_value(table: dict[str, tuple[float, ...]], method: str, col: int) -> float | None:
    values = table.get(method)
    if not values:
        return None
    if len(values) == 1 and col > 0:  # given once (time-limit tables: at 35 s, column 0)
        return None
    return values[col]


def _cell(exp: Experiment, col: int, row: str, method: Method, res,
          per_object: dict[str, Any] | None = None) -> dict[str, Any]:
    from karl.eval.episodes import summarise

    cell = {"row": row, "method": method.name, "label": method.label, **summarise(res),
            "paper_success_pct": _paper_value(exp.paper, method.name, col)}
    for metric in PAPER_OTHER:
        cell[f"paper_{metric}_pct"] = _paper_value(exp.paper_other.get(metric, {}), method.name, col)
    if per_object:
        cell["per_object"] = per_object
    return cell


def method_controller(method: Method, policy, cfg: EnvConfig) -> tuple[Callable, EnvConfig]:
    """The controller of ``method`` and the cell's env settings with the method's own.

    A trained policy keeps what belongs to the method it was trained with (its control rate, pose
    source while lost, … :func:`karl.eval.stage_eval.method_settings`); the method's own overrides of
    those keys (the test-time variants of experiment E) come last.  PBVS has no training: its
    settings are the method's overrides alone.
    """
    from karl.eval.episodes import policy_controller
    from karl.eval.stage_eval import METHOD_KEYS, method_settings

    if method.policy == PBVS:
        from karl.control.pbvs import PBVSController

        pbvs = PBVSController()
        return (lambda sim, obs: pbvs.act(sim)), cfg
    cfg = method_settings(cfg, policy.meta, policy.obs_layout)
    cfg = cfg.replace(**{k: method.env[k] for k in METHOD_KEYS if k in method.env})
    return policy_controller(policy), cfg


def _object_summary(res) -> dict[str, Any]:
    from karl.eval.episodes import summarise

    s = summarise(res)
    keep = ("episodes", "success_pct", "success_ci95", "timeout_pct", "collision_pct", "tracking_failure_pct",
            "median_time_to_grasp_s")
    return {k: s[k] for k in keep}


def run_experiment(
    name: str,
    *,
    episodes: int | None = None,
    seed: int = 0,
    n_envs: int = 128,
    judge: str = "physics",
    objects: str | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
    path: Path | None = None,
    record_failures: Path | None = None,
    max_failures: int = 5,
) -> dict[str, Any]:
    """Evaluate every method on every row of experiment ``name``; returns the table (module docstring).

    ``episodes`` overrides the per-row episode counts (rows with their own count are scaled by
    the same factor, so pooled rows keep their proportions).  ``judge`` is the grasp judge
    (``physics`` by default, ``kinematic`` the training judge).  ``objects`` (a name or a set:
    ``builtin``, ``heldout``, ``all`` …) splits each cell's episodes evenly over those objects and
    reports them per object and pooled; by default the env's object.  Episode ``k`` of row ``r`` and
    object ``j`` is keyed by ``(seed, 100 r + j, k)``: every method meets the same episodes.
    ``on_progress(cell, done, total)`` is called as episodes finish.  With ``record_failures`` (a
    folder) the first ``max_failures`` failed episodes of every cell and object are re-simulated alone
    with video and an event log (:mod:`karl.eval.failures`) into ``record_failures/<experiment>/``.
    """
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import EvalResult, run_episodes
    from karl.objects.sets import resolve_objects

    exp = get_experiment(name, path)
    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes must be ≥ 1 (got {episodes})")
    if n_envs < 1:
        raise ConfigError(f"--envs must be ≥ 1 (got {n_envs})")
    scale = None if episodes is None else episodes / exp.episodes
    counts = {r.name: (r.episodes or exp.episodes) if scale is None
              else max(1, round((r.episodes or exp.episodes) * scale)) for r in exp.rows}
    default_names = resolve_objects(objects) if objects else [load_env_config().replace(**exp.base_env).object]
    row_names = {r.name: resolve_objects(r.objects) if r.objects else default_names for r in exp.rows}
    policies: dict[str, KarlPolicy] = {}
    for method in exp.methods:  # load every policy before any long work
        if method.policy != PBVS and method.policy not in policies:
            p = Path(method.policy) if method.policy.endswith(".pt") else policy_path(method.policy)
            policies[method.policy] = KarlPolicy.load(p)
    cells: list[dict[str, Any]] = []
    conditions: dict[str, Any] = {}
    all_names: list[str] = []
    for method in exp.methods:
        pol = policies.get(method.policy)
        pooled: list[EvalResult] = []
        pooled_obj: dict[str, list[EvalResult]] = {}
        for r_i, row in enumerate(exp.rows):
            n = counts[row.name]
            names = row_names[row.name]
            controller, cfg = method_controller(method, pol, exp.env_config(row, method))
            cfg = cfg.replace(judge=judge)
            label = f"{method.label} · {row.name}"
            per_obj = np.full(len(names), n // len(names))
            per_obj[: n % len(names)] += 1
            parts: list[EvalResult] = []
            done_before = 0
            for j, obj_name in enumerate(names):
                if per_obj[j] == 0:
                    continue
                res = run_episodes(
                    controller, cfg.replace(object=obj_name), int(per_obj[j]), n_envs=n_envs,
                    seed=seed, row=100 * r_i + j,
                    on_progress=(lambda d, t, label=label, b=done_before: on_progress(label, b + d, n))
                    if on_progress else None,
                )
                done_before += int(per_obj[j])
                parts.append(res)
                if record_failures is not None:
                    from karl.eval.failures import failed_episodes, record_cell_failures

                    record_cell_failures(
                        Path(record_failures) / exp.name, f"{method.name} {row.name} {obj_name}", controller,
                        cfg.replace(object=obj_name), failed_episodes(res.outcome_codes, max_failures),
                        seed=seed, row=100 * r_i + j,
                    )
                pooled_obj.setdefault(obj_name, []).append(res)
            res = EvalResult.concat(parts)
            all_names += [nm for nm in names if nm not in all_names]
            conditions = {**res.conditions, "objects": all_names}
            conditions.pop("object", None)
            by_obj = {nm: _object_summary(p) for nm, p in zip(names, parts)} if len(names) > 1 else None
            if exp.time_limits:
                for k, limit in enumerate(exp.time_limits):
                    # grasped after the limit: a timeout under a `limit`-second episode
                    oc = res.outcome_codes
                    oc_t = np.where((oc == OUTCOME_SUCCESS) & ~(res.times_to_grasp <= limit), OUTCOME_TIMEOUT, oc)
                    res_t = EvalResult(**{**res.__dict__, "outcome_codes": oc_t})
                    cell = _cell(exp, k, f"{limit:g} s", method, res_t)
                    cell["time_limit_s"] = limit
                    cells.append(cell)
            else:
                cells.append(_cell(exp, r_i, row.name, method, res, by_obj))
                pooled.append(res)
        if exp.pooled:
            by_obj = ({nm: _object_summary(EvalResult.concat(v)) for nm, v in pooled_obj.items()}
                      if len(pooled_obj) > 1 else None)
            cells.append(_cell(exp, len(exp.rows), exp.pooled, method, EvalResult.concat(pooled), by_obj))
    return {
        "experiment": exp.name, "title": exp.title, "seed": seed, "n_envs": n_envs,
        "episodes_per_row": counts, "judge": judge, "conditions": conditions, "rows": cells,
    }
