"""The report's targets (`karl/config/targets.toml`, `karl.eval.targets`, `karl eval targets`): statuses and causes
read from real table JSON on disk."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from karl.errors import ConfigError
from karl.eval.report import summary_markdown, write_report
from karl.eval.stats import wilson_interval
from karl.eval.targets import check_targets, load_targets, tally
from karl_cli.main import app

ROOT = Path(__file__).resolve().parents[1]
PAPER_COUNTS = ROOT / "docs" / "eval" / "paper_counts"


def cell(row: str, method: str, label: str, n: int, *, success: int, collision: int = 0, timeout: int = 0,
         tracking: int = 0, phases: dict | None = None, per_object: dict | None = None) -> dict:
    """A table cell as `karl eval` writes it: outcome rates (%) of n episodes with 95 % Wilson intervals."""
    assert success + collision + timeout + tracking <= n
    grasp = n - success - collision - timeout - tracking
    c = {"row": row, "method": method, "label": label, "episodes": n}
    for key, k in (("success", success), ("collision", collision), ("timeout", timeout),
                   ("tracking_failure", tracking), ("grasp_failure", grasp)):
        c[f"{key}_pct"] = 100.0 * k / n
        c[f"{key}_ci95"] = list(wilson_interval(k, n, percent=True))
    if phases:
        c["collisions_by_phase_pct"] = {p: 100.0 * k / n for p, k in phases.items()}
    if per_object:
        c["per_object"] = {name: {"episodes": m, "success_pct": 100.0 * s / m, "collision_pct": 100.0 * col / m,
                                  "timeout_pct": 0.0, "tracking_failure_pct": 0.0}
                           for name, (m, s, col) in per_object.items()}
    return c


def write_table(folder: Path, stem: str, title: str, rows: list[dict]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stem}.json").write_text(json.dumps({"experiment": stem, "title": title, "seed": 9000,
                                                     "judge": "physics", "conditions": {}, "rows": rows}))


def by_id(results: list[dict]) -> dict[str, dict]:
    return {r["id"]: r for r in results}


def test_builtin_targets_load_with_unique_ids_and_the_paper_floors() -> None:
    cfg = load_targets()
    ids = [t.id for t in cfg.targets]
    assert len(ids) == len(set(ids)) == 19
    t = {t.id: t for t in cfg.targets}
    assert (t["A.9cm"].value, t["A.15cm"].value, t["D.loss"].value, t["E.karl"].value) == (99.1, 67.3, 94.3, 83.5)
    assert t["objects.collision"].op == "<=" and t["objects.collision"].metric == "collision"
    assert t["E.order"].methods == ("earl", "karl_no_ekf", "earl_ekf", "karl")


@pytest.mark.parametrize("body, msg", [
    ('[[targets]]\nid = "x"\nkind = "cell"\nsource = "s"\ntable = "speed"\nmethod = "karl"\nvalue = 90.0\n',
     "needs row"),
    ('[[targets]]\nid = "x"\nkind = "spread"\nsource = "s"\nmethod = "karl"\nvalue = 300.0\n', "rate in [0, 100]"),
    ('[[targets]]\nid = "x"\nkind = "order"\nsource = "s"\ntable = "ablation"\nmethods = ["karl"]\n', "two methods"),
    ('[[targets]]\nid = "x"\nkind = "best"\nsource = "s"\n', "is not one of"),
    ('[[targets]]\nid = "x"\nkind = "spread"\nsource = "s"\nmethod = "karl"\nvalue = 3.0\n'
     '[[targets]]\nid = "x"\nkind = "spread"\nsource = "s"\nmethod = "earl"\nvalue = 3.0\n', "duplicate id"),
])
def test_bad_targets_files_are_refused_naming_the_target(tmp_path: Path, body: str, msg: str) -> None:
    p = tmp_path / "targets.toml"
    p.write_text("version = 1\n" + body)
    with pytest.raises(ConfigError, match=re.escape(msg)):
        load_targets(p)


def test_cell_targets_met_inside_and_missed_with_counted_causes(tmp_path: Path) -> None:
    """A floor met, one missed inside the interval, one missed beyond it; the cause counts the failed episodes by
    outcome and collision phase and names the objects holding at least half of them."""
    out = tmp_path / "rep"
    write_table(out, "speed", "A: object speed (Table I)", [
        cell("3 cm/s", "karl", "KARL", 1000, success=995, collision=5),
        cell("6 cm/s", "karl", "KARL", 1000, success=990, collision=6, timeout=4),
        cell("9 cm/s", "karl", "KARL", 1000, success=960, collision=30, timeout=6, tracking=4,
             phases={"open": 12, "closing": 10, "reopening": 8},
             per_object={"coffee cup": (500, 470, 25), "soda can": (500, 490, 5)}),
        cell("12 cm/s", "karl", "KARL", 1000, success=900, tracking=10),
    ])
    r = by_id(check_targets(out))
    assert r["A.3cm"]["status"] == "met" and r["A.3cm"]["cause"] == ""
    assert r["A.6cm"]["status"] == "inside"  # 99.0 [98.2, 99.5] holds 99.3
    assert r["A.9cm"]["status"] == "missed" and r["A.9cm"]["measured"].startswith("96.0 [")
    assert r["A.9cm"]["cause"] == ("40 failed of 1000: 30 collisions (approach 12, closing 10, reopening 8), "
                                   "6 timeouts, 4 tracking failures; coffee cup 30 of the 40")
    # every row of the table against "no tracking failure": the rows that have them are named, with counts
    tf = r["A.tracking"]
    assert tf["status"] == "missed" and [c["row"] for c in tf["cells"] if c["status"] != "met"] == ["9 cm/s", "12 cm/s"]
    assert "12 cm/s: 10 tracking failures of 1000" in tf["cause"]
    # tables this folder does not hold are reported as not run, never as met
    assert r["B.15s"]["status"] == r["seeds.karl"]["status"] == r["E.order"]["status"] == "absent"
    assert tally(check_targets(out))["absent"] == 19 - 5


def test_ahead_order_and_spread_targets(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    write_table(out, "time-limit", "B: success within a time limit (Table II)", [
        cell("15 s", "karl", "KARL", 1000, success=910, collision=19, timeout=71),
        cell("15 s", "pbvs", "PBVS", 1000, success=952, collision=33, timeout=15),
        cell("15 s", "earl", "EARL", 1000, success=835, timeout=165),
        cell("5 s", "karl", "KARL", 1000, success=454, timeout=546),
        cell("5 s", "pbvs", "PBVS", 1000, success=450, timeout=550),
        cell("5 s", "earl", "EARL", 1000, success=470, timeout=530),
    ])
    ablation = [cell("E", m, lbl, 1000, success=s, collision=1000 - s) for m, lbl, s in
                (("earl", "EARL", 620), ("karl_no_ekf", "No EKF", 774), ("earl_ekf", "Old Cur.", 935),
                 ("karl", "KARL", 925))]
    write_table(out, "ablation", "E: ablation (Table V)", ablation)
    (out / "seeds.json").write_text(json.dumps({"spread": {"karl": {"success_pct": {"mean": 94.8, "std": 3.4, "n": 3}}}}))
    r = by_id(check_targets(out))
    pbvs = r["ahead.pbvs"]  # behind PBVS at 15 s beyond the intervals; ahead at 5 s
    assert pbvs["status"] == "missed" and pbvs["measured"] == "1 of 2 rows"
    assert "B 15 s: KARL 91.0" in pbvs["cause"] and "beyond the intervals" in pbvs["cause"]
    assert "KARL has more timeouts (7.1 against 1.5 %)" in pbvs["cause"]
    earl = r["ahead.earl"]  # behind EARL at 5 s by 1.6 points: inside the intervals
    assert earl["status"] == "inside" and earl["measured"] == "2 of 3 rows"  # ablation row counts too
    order = r["E.order"]  # Old Cur. above KARL, inside the intervals
    assert order["status"] == "inside" and "KARL 92.5" in order["cause"] and "Old Cur. 93.5" in order["cause"]
    assert r["seeds.karl"]["status"] == "missed" and r["seeds.karl"]["measured"] == "94.8 ± 3.4 over 3 seeds"


def test_shipped_report_targets_regression() -> None:
    """The committed tables at the paper's counts: which targets they meet (a change to the tables or the rules shows
    here)."""
    results = by_id(check_targets(PAPER_COUNTS))
    assert tally(list(results.values())) == {"met": 8, "inside": 5, "missed": 6, "absent": 0}
    missed = sorted(k for k, v in results.items() if v["status"] == "missed")
    assert missed == ["A.3cm", "A.6cm", "A.9cm", "A.tracking", "ahead.pbvs", "objects.collision"]
    assert results["objects.collision"]["cause"].startswith("33 collisions of 1000 (approach 13, closing 12, reopening 8)")
    md = (PAPER_COUNTS / "report.md").read_text()
    assert "## Targets" in md and "**8 met**, 5 short but inside the 95 % interval, 6 missed of 19" in md


def test_report_and_readme_block_carry_the_targets(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    write_table(out, "speed", "A: object speed (Table I)",
                [cell("9 cm/s", "karl", "KARL", 100, success=90, collision=10, per_object={"soda can": (100, 90, 10)})])
    md = write_report(out).read_text()
    head = md.split("## Tables")[0]
    assert "## Targets" in head and "| `A.9cm` karl success ≥ 99.1 % in speed / 9 cm/s |" in head
    assert "10 failed of 100: 10 collisions; soda can 10 of the 10" in head
    block = "\n".join(summary_markdown(out, "rep"))
    assert "1 met, 0 short but inside the 95 % interval, 1 missed of 2; [the report](rep/report.md#targets)" in block


def test_cli_targets_json_and_bad_folder(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "targets", str(PAPER_COUNTS), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["counts"]["met"] == 8 and len(data["targets"]) == 19
    res = runner.invoke(app, ["eval", "targets", str(tmp_path / "nowhere")])
    assert res.exit_code == 1 and "is not a report folder" in res.output
    bad = tmp_path / "t.toml"
    bad.write_text("version = 2\n")
    res = runner.invoke(app, ["eval", "targets", str(PAPER_COUNTS), "--targets", str(bad)])
    assert res.exit_code == 1 and "version must be 1" in res.output
