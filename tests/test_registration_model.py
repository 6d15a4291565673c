"""Re-registration model: loader validation, the shipped (measured) table, the env's sampler, and a
tiny end-to-end measurement on rendered frames."""

import dataclasses

import numpy as np
import pytest

from karl.config.schema import builtin_path
from karl.errors import ConfigError
from karl.perception import registration_model as rm
from karl.perception.registration_model import (
    DEFAULT_TABLE,
    MEASURED_OBJECTS,
    load_registration_model,
    registration_model_toml,
    wilson_interval,
)


def _table(seeded_k, n, cold_k, cold_n, seeded_lat=(0.05, 0.08, 0.1, 0.2), cold_lat=(0.4, 0.5, 0.7, 0.9)):
    k = np.asarray(seeded_k)
    return {
        "seeded_n": np.full(k.shape, n).tolist(),
        "seeded_k": k.tolist(),
        "seeded_rate": np.round(k / n, 3).tolist(),
        "seeded_rejected": np.zeros(k.shape, int).tolist(),
        "seeded_latency_s": list(seeded_lat),
        "cold_n": cold_n,
        "cold_k": cold_k,
        "cold_rate": round(cold_k / cold_n, 3),
        "cold_rejected": 0,
        "cold_latency_s": list(cold_lat),
    }


def _meas(objects: dict) -> dict:
    """A fake :func:`measure_registration_model` result (2 × 2 bins)."""
    return {
        "objects": objects,
        "default": _table([[9, 6], [5, 2]], 10, 8, 10),
        "seeded_trials": 10,
        "cold_trials": 10,
        "seed": 0,
        "pos_edges_m": [0.0, 0.05, 0.2],
        "rot_edges_deg": [0.0, 20.0, 60.0],
        "seeded_hypotheses": 60,
        "cold_hypotheses": 384,
        "width": 320,
        "height": 240,
        "machine": "test",
        "mujoco_gl": "egl",
        "wall_s": 1.0,
    }


@pytest.fixture
def synthetic(tmp_path):
    p = tmp_path / "rm.toml"
    p.write_text(registration_model_toml(_meas({"mug": _table([[70, 30], [50, 10]], 100, 25, 100)}), "test"))
    load_registration_model.cache_clear()
    yield load_registration_model(p)
    load_registration_model.cache_clear()


# ------------------------------------------------------------------ loader


@pytest.mark.parametrize(
    "edit",
    [
        lambda s: s.replace("version = 1", "version = 2"),
        lambda s: s.replace("[object.default]", "[object.pooled]"),
        lambda s: s.replace("cold_k = 25", "cold_k = 250"),
        lambda s: s.replace("seeded_latency_s = [", "seeded_latency_s = [-1, "),
        lambda s: s.replace("success_pos_m = 0.02", "success_pos_m = 0.02\nbogus_key = 1"),
        lambda s: s.replace("  [70, 30],", "  [70, 30, 5],"),
        lambda s: s.replace("pos_edges_m = [", "pos_edges_m = [0.3, "),
        lambda s: s.replace("seeded_rate = [\n  [0.700", "seeded_rate = [\n  [0.900"),
        lambda s: s.replace("cold_n = 100", "cold_n = \"many\""),
        lambda s: s.replace("[object.mug]", "[object.mug"),  # TOML syntax
    ],
)
def test_loader_rejects_a_malformed_file_in_one_line(tmp_path, edit):
    good = registration_model_toml(_meas({"mug": _table([[70, 30], [50, 10]], 100, 25, 100)}), "test")
    bad = edit(good)
    assert bad != good
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    load_registration_model.cache_clear()
    with pytest.raises(ConfigError) as e:
        load_registration_model(p)
    msg = str(e.value)
    assert "\n" not in msg and "bad.toml" in msg


def test_writer_round_trips(synthetic):
    t = synthetic.object["mug"]
    assert t.seeded_k == ((70, 30), (50, 10)) and t.cold_rate == 0.25
    assert synthetic.names == (DEFAULT_TABLE, "mug")
    assert "| 0–5 cm |" in rm.format_table(synthetic)


# ------------------------------------------------------------------ the shipped table


def test_shipped_table_is_measured_and_monotone():
    text = builtin_path("registration_model").read_text()
    assert "MEASURED, do not edit by hand" in text
    load_registration_model.cache_clear()
    m = load_registration_model()
    assert m.version == 1 and "python -m karl.perception.registration_model --measure" in m.source
    assert set(MEASURED_OBJECTS) | {DEFAULT_TABLE} == set(m.object)
    for name, t in m.object.items():
        k, n = np.asarray(t.seeded_k), np.asarray(t.seeded_n)
        rate = k / n
        # a seed close to the truth re-registers at least as often as the farthest seed
        assert rate[0, 0] >= rate[-1, -1], name
        assert rate[0, 0] >= 0.7, name  # the EKF-mean case the paper relies on (the cup: turned poses)
        assert t.cold_latency_s[1] > t.seeded_latency_s[1], name  # cold costs more than seeded
    d = m.object[DEFAULT_TABLE]
    assert d.seeded_k[0][0] / d.seeded_n[0][0] >= 0.9
    assert np.sum(d.seeded_n) == sum(np.sum(m.object[o].seeded_n) for o in MEASURED_OBJECTS)


# ------------------------------------------------------------------ sampler


def test_sampler_is_deterministic_for_fixed_u(synthetic):
    rng = np.random.default_rng(0)
    N = 512
    obj = synthetic.object_index(["mug"] * N)
    seeded = rng.random(N) < 0.5
    pos, rot, u = rng.uniform(0, 0.3, N), rng.uniform(0, 1.2, N), rng.random(N)
    s1, l1 = synthetic.sample(obj, seeded, pos, rot, u)
    s2, l2 = synthetic.sample(obj, seeded.copy(), pos.copy(), rot.copy(), u.copy())
    assert s1.dtype == bool and l1.dtype == np.float64 and s1.shape == l1.shape == (N,)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(l1, l2)
    s3, _ = synthetic.sample(obj, seeded, pos, rot, rng.random(N))
    assert not np.array_equal(s1, s3)


@pytest.mark.parametrize(
    "seeded,pos,rot_deg,rate",
    [
        (True, 0.01, 5.0, 0.70),
        (True, 0.01, 40.0, 0.30),
        (True, 0.10, 5.0, 0.50),
        (True, 0.10, 40.0, 0.10),
        (True, 0.50, 170.0, 0.10),  # past the last edge: the last (worst) bin
        (True, np.nan, np.nan, 0.10),  # unknown seed error: the worst bin
        (False, 0.01, 5.0, 0.25),  # cold: the seed error does not matter
    ],
)
def test_sampler_returns_the_tabled_rate_in_expectation(synthetic, seeded, pos, rot_deg, rate):
    N = 20000
    u = np.random.default_rng(1).random(N)
    s, lat = synthetic.sample(np.zeros(N, np.int32) + 1, seeded, pos, np.deg2rad(rot_deg), u)
    assert abs(s.mean() - rate) < 0.02
    q = synthetic.object["mug"].seeded_latency_s if seeded else synthetic.object["mug"].cold_latency_s
    assert q[0] <= lat.min() and lat.max() <= q[-1]
    assert abs(np.median(lat) - q[1]) < 0.01 * q[-1]  # median of the draws = stored median
    # latency is drawn independently of the outcome: same median among successes and failures
    assert abs(np.median(lat[s]) - np.median(lat[~s])) < 0.05 * q[-1]


def test_sampler_matches_the_shipped_rates():
    load_registration_model.cache_clear()
    m = load_registration_model()
    N = 20000
    u = np.random.default_rng(2).random(N)
    pe, re = np.asarray(m.pos_edges_m), np.deg2rad(m.rot_edges_deg)
    for name in ("coffee cup", "toy duck", DEFAULT_TABLE):
        t = m.object[name]
        for i in range(len(pe) - 1):
            for j in range(len(re) - 1):
                mid_p, mid_r = 0.5 * (pe[i] + pe[i + 1]), 0.5 * (re[j] + re[j + 1])
                s, _ = m.sample([name] * N, True, mid_p, mid_r, u)
                assert abs(s.mean() - t.seeded_k[i][j] / t.seeded_n[i][j]) < 0.02
                assert m.seeded_rate_at(name, mid_p, mid_r) == t.seeded_k[i][j] / t.seeded_n[i][j]


def test_unknown_object_falls_back_to_default(synthetic):
    N = 1000
    rng = np.random.default_rng(3)
    seeded, pos, rot, u = rng.random(N) < 0.5, rng.uniform(0, 0.3, N), rng.uniform(0, 1, N), rng.random(N)
    a = synthetic.sample(["banana"] * N, seeded, pos, rot, u)
    b = synthetic.sample(np.full(N, synthetic.names.index(DEFAULT_TABLE)), seeded, pos, rot, u)
    c = synthetic.sample(["mug"] * N, seeded, pos, rot, u)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])
    assert synthetic.table("banana") is synthetic.object[DEFAULT_TABLE]
    # one object for all envs: a name, an index, or a broadcast view
    for one in ("mug", 1, np.broadcast_to(synthetic.object_index("mug"), (N,))):
        d = synthetic.sample(one, seeded, pos, rot, u)
        np.testing.assert_array_equal(d[0], c[0])
        np.testing.assert_array_equal(d[1], c[1])


def test_sampler_rejects_bad_input(synthetic):
    with pytest.raises(ValueError, match="u must lie"):
        synthetic.sample([1, 1], True, 0.0, 0.0, np.array([0.5, 1.5]))
    with pytest.raises(ValueError, match="out of range"):
        synthetic.sample(np.array([7]), True, 0.0, 0.0, np.array([0.5]))
    with pytest.raises(ValueError, match=r"\(N,\)"):
        synthetic.sample([1, 1], np.array([True, False, True]), 0.0, 0.0, np.array([0.5, 0.5]))


def test_wilson_interval():
    lo, hi = wilson_interval(12, 24)
    assert lo < 0.5 < hi and hi - lo < 0.45
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


# ------------------------------------------------------------------ a tiny real measurement


def test_tiny_measurement_end_to_end(tmp_path):
    from karl.perception.config import load_perception_config

    cfg = load_perception_config()
    small = dataclasses.replace(
        cfg.registration, cold_hypotheses=24, cold_upright_yaws=4, cold_axis_sweep=2, seeded_hypotheses=8
    )
    meas = rm.measure_registration_model(
        ["cylinder"], 2, 0, cold_trials=1, pos_edges_m=(0.0, 0.05, 0.2), rot_edges_deg=(0.0, 30.0),
        cfg=dataclasses.replace(cfg, registration=small),
    )
    assert len(meas["trials"]) == 2 * 2 + 1
    t = meas["objects"]["cylinder"]
    assert t["seeded_n"] == [[2], [2]] and t["cold_n"] == 1
    for r in np.ravel(t["seeded_rate"]).tolist() + [t["cold_rate"]]:
        assert 0.0 <= r <= 1.0
    assert all(x > 0 for x in t["seeded_latency_s"] + t["cold_latency_s"])
    p = rm.write_registration_model(meas, "pytest", tmp_path / "rm.toml")
    m = load_registration_model(p)
    s, lat = m.sample(["cylinder", "other"], [True, False], [0.01, 0.0], [0.1, 0.0], np.array([0.2, 0.7]))
    assert s.shape == lat.shape == (2,) and np.all(lat > 0)
    load_registration_model.cache_clear()
