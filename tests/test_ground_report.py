"""Verdict statistics on synthetic paired trials with a known answer; strict JSON of the headlines."""
import json

import numpy as np
import pandas as pd
import pytest

from dhc_study.crazyflie import ground_report as report


def _pairs(gain_fn, n_trials=8, noise=0.2e-3, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for c in (1.0, 2.0, 3.0):
        for v in (0.4, 0.8, 1.2):
            for t in range(n_trials):
                base = 5e-3 + rng.normal(0, noise)
                g = gain_fn(c, v)
                rows.append(dict(controller="pid", clearance_r=c, speed=v, trial=t, base=base,
                                 dhc=base - g + rng.normal(0, noise)))
    df = pd.DataFrame(rows)
    df["complete"] = True
    df["gain"] = df.base - df.dhc
    df["log_ratio"] = np.log(df.base / df.dhc)
    return df


def _by(out):
    return {(r["claim"], r["form"]): r for r in out}


def test_a_constant_gain_supports_claim_1_only():
    out = _by(report.claim_tests(_pairs(lambda c, v: 1e-3, seed=1), n_boot=300, n_perm=300))
    assert out[("1", "abs")]["verdict"] == "supported"
    assert out[("1", "abs")]["estimate"] == pytest.approx(1.0, abs=0.15)        # mm
    assert out[("1", "abs")]["ci_low"] < 1.0 < out[("1", "abs")]["ci_high"]
    assert out[("1", "ratio")]["verdict"] == "supported" and out[("1", "ratio")]["estimate"] > 1
    assert out[("2a", "abs")]["verdict"] == "not resolved" and out[("2b", "abs")]["verdict"] == "not resolved"


def test_trends_in_speed_and_clearance_are_detected_with_their_sign():
    up_speed = _by(report.claim_tests(_pairs(lambda c, v: 2e-3 * v), n_boot=300, n_perm=300))
    assert up_speed[("2b", "abs")]["verdict"] == "supported" and up_speed[("2b", "abs")]["p"] < 0.01
    assert up_speed[("2b", "abs")]["estimate"] == pytest.approx(2.0, abs=0.3)   # mm per m/s
    down_speed = _by(report.claim_tests(_pairs(lambda c, v: 2e-3 * (1.6 - v)), n_boot=300, n_perm=300))
    assert down_speed[("2b", "abs")]["verdict"] == "contradicted"
    low_clear = _by(report.claim_tests(_pairs(lambda c, v: 1e-3 * (4 - c)), n_boot=300, n_perm=300))
    assert low_clear[("2a", "abs")]["verdict"] == "supported"
    assert low_clear[("2a", "ratio")]["estimate"] < 0


def test_no_effect_is_not_resolved_and_dhc_worse_is_contradicted():
    null = _by(report.claim_tests(_pairs(lambda c, v: 0.0, seed=3), n_boot=300, n_perm=300))
    assert null[("1", "abs")]["verdict"] == "not resolved" and null[("1", "abs")]["p"] > 0.05
    worse = _by(report.claim_tests(_pairs(lambda c, v: -1e-3), n_boot=300, n_perm=300))
    assert worse[("1", "abs")]["verdict"] == "contradicted" and worse[("1", "ratio")]["verdict"] == "contradicted"


def test_too_few_pairs_is_recorded_not_raised():
    out = report.claim_tests(_pairs(lambda c, v: 0.0).iloc[:2])
    assert all(r["verdict"] == "not tested" and r["estimate"] is None for r in out)


def test_jsonable_gives_strict_json():
    obj = {"a": float("nan"), "b": [np.float64(np.inf), np.int64(3)], "c": {"d": np.bool_(True)}}
    s = json.dumps(report.jsonable(obj), allow_nan=False)
    assert json.loads(s) == {"a": None, "b": [None, 3], "c": {"d": True}}


def test_a_resample_with_one_speed_has_no_slope_and_the_ci_ignores_rounding():
    """A bootstrap resample whose speeds are all equal has no slope (NaN), even though the centred sum of
    squares of three equal floats is rounding noise rather than 0 (the old ``den > 0`` test divided by it);
    so the slope CIs move by no more than the data when the gains change in their last digits."""
    x = np.full(3, 1.4)
    assert (x - x.mean()).any(), "the premise: centring equal floats leaves rounding noise"
    assert np.isnan(report._slope(x, np.array([1.0, 2.0, 3.0])))
    assert np.isnan(report._slopes(np.array([[1.4, 1.4, 1.4], [0.8, 1.4, 1.4]]), np.array([1.0, 2.0, 3.0]))[0])
    # One clearance, speeds (1.4, 1.4, 0.8): 8 of 27 resamples hold only 1.4 m/s.
    base = np.array([5e-3, 6e-3, 4e-3])
    pairs = pd.DataFrame(dict(controller="pid", clearance_r=1.0, speed=[1.4, 1.4, 0.8], trial=[0, 1, 2],
                              base=base, dhc=base - [1.1e-3, 1.3e-3, 0.7e-3], complete=True))
    pairs["gain"] = pairs.base - pairs.dhc
    pairs["log_ratio"] = np.log(pairs.base / pairs.dhc)
    nudged = pairs.assign(gain=pairs["gain"] * (1 + 1e-12), log_ratio=pairs["log_ratio"] * (1 + 1e-12))
    a, b = _by(report.claim_tests(pairs, 400, 100)), _by(report.claim_tests(nudged, 400, 100))
    for key in a:
        for q in ("ci_low", "ci_high"):
            if a[key][q] is not None:
                assert b[key][q] == pytest.approx(a[key][q], rel=1e-9, abs=1e-9), (key, q)
