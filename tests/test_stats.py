"""Wilson intervals, NaN-safe percentiles and JSON-safe tables."""

import json
import math

import numpy as np
import pytest

from karl.eval.stats import json_safe, percentiles, wilson_interval


@pytest.mark.parametrize(
    "k,n,lo,hi",
    [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (10, 10, 0.7225, 1.0), (1, 1, 0.2065, 1.0),
     (80, 100, 0.7112, 0.8666)],
)
def test_wilson_interval_known_values(k, n, lo, hi):
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)
    assert wilson_interval(k, n, percent=True) == pytest.approx((100 * lo, 100 * hi), abs=1e-2)


def test_wilson_interval_is_vectorised_and_none_without_episodes():
    k, n = np.array([0, 5, 0, 80]), np.array([10, 10, 0, 100])
    lo, hi = wilson_interval(k, n)
    assert lo.shape == hi.shape == (4,)
    assert np.allclose(lo[[0, 1, 3]], [0.0, 0.2366, 0.7112], atol=1e-4)
    assert np.isnan(lo[2]) and np.isnan(hi[2])
    assert wilson_interval(0, 0) == (None, None)
    assert json.loads(json.dumps(json_safe({"lo": lo, "hi": hi})))["lo"][2] is None
    # narrower with more episodes, always around p̂
    lo, hi = wilson_interval(np.array([5, 50, 500]), np.array([10, 100, 1000]))
    assert np.all(np.diff(hi - lo) < 0) and np.all((lo < 0.5) & (hi > 0.5))
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_percentiles_ignore_nan_and_inf():
    x = np.array([1.0, np.nan, 3.0, np.inf, 2.0, -np.inf])
    assert percentiles(x, (50, 100)) == (2.0, 3.0)
    assert percentiles([np.nan, np.nan], (50, 95, 100)) == (None, None, None)
    assert percentiles(np.arange(101.0)) == (50.0, 95.0, 100.0)


def test_json_safe_replaces_non_finite_floats_everywhere():
    obj = {
        "a": float("nan"),
        "b": [1.0, float("inf"), {"c": np.float32("nan"), "d": np.int64(3)}],
        "e": (np.array([1.0, np.nan]), -math.inf),
        "f": "NaN",
        "g": True,
        "h": None,
    }
    out = json_safe(obj)
    assert out == {"a": None, "b": [1.0, None, {"c": None, "d": 3}], "e": [[1.0, None], None], "f": "NaN",
                   "g": True, "h": None}
    text = json.dumps(out, allow_nan=False)  # raises if any NaN is left
    assert "NaN" not in text.replace('"NaN"', "")
    assert isinstance(out["b"][2]["d"], int)
