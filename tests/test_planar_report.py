"""Statistics and report helpers of the planar study: CIs that cover, paired tests, strict output."""
import json

import numpy as np
import pandas as pd
import pytest

from dhc_study.planar import report
from dhc_study.planar.study import COLUMNS


def test_bootstrap_ci_of_the_median_covers_a_known_median():
    # Log-normal samples with median exactly 1: the 95 % CI must cover it in about 95 % of samples.
    cover = 0
    n_rep = 200
    for s in range(n_rep):
        v = np.exp(np.random.default_rng(s).standard_normal(101))
        lo, hi = report.bootstrap_median_ci(v, n_boot=500, seed=s)
        assert lo <= np.median(v) <= hi
        cover += lo <= 1.0 <= hi
    assert 0.88 <= cover / n_rep <= 0.995


def test_spread_and_ci_are_different_things():
    v = np.random.default_rng(0).standard_normal(2000)
    lo, hi = report.bootstrap_median_ci(v)
    s_lo, s_hi = report.spread(v)
    assert hi - lo < 0.2 < s_hi - s_lo
    assert s_lo == pytest.approx(-1.96, abs=0.15) and s_hi == pytest.approx(1.96, abs=0.15)
    assert np.isnan(report.bootstrap_median_ci([np.nan])[0]) and np.isnan(report.spread([])[0])


def test_wilson_interval_and_sign_test():
    lo, hi = report.wilson_ci(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2                      # 16.1 % for 0/20
    lo, hi = report.wilson_ci(50, 100)
    assert lo == pytest.approx(0.404, abs=2e-3) and hi == pytest.approx(0.596, abs=2e-3)
    assert np.isnan(report.wilson_ci(0, 0)[0])
    assert report.sign_test(10, 0) == pytest.approx(2 * 0.5 ** 10)
    assert report.sign_test(5, 5) == pytest.approx(1.0)
    assert np.isnan(report.sign_test(0, 0))


def _table(errors: dict, stable: dict | None = None, case="c1"):
    rows = []
    for ctrl, e in errors.items():
        st = np.ones(len(e), bool) if stable is None or ctrl not in stable else np.asarray(stable[ctrl])
        for i, v in enumerate(e):
            rows.append(dict(case=case, sigma=0.2, trial=i, seed=0, controller=ctrl, m=0.03, Ixx=1.43e-5,
                             stable=bool(st[i]), settling_time=2.0 if st[i] else np.nan, effort=1.0 if st[i] else np.nan,
                             sse_y=0.0 if st[i] else np.nan, sse_z=v if st[i] else np.nan,
                             overshoot=0.0 if st[i] else np.nan, end_error_m=v if st[i] else 1.0,
                             diverged=not st[i], plausible=i % 2 == 0,
                             dhc_started=False, dhc_active=False, n_nonfinite=0))
    return pd.DataFrame(rows)[COLUMNS]


def test_paired_comparison_counts_display_threshold_ties_and_unstable_trials():
    tr = _table({"A": [1e-11, 1e-3, 1e-3, 0.5, 0.2], "B": [1e-10, 1e-2, 1e-4, 0.1, 0.2]},
                stable={"B": [True, True, True, False, True]})
    r = report.paired_comparison(tr, "A", "B", "c1")
    # trial 0: both below the display threshold (tie); 1: A better; 2: A worse; 3: B unstable (A better); 4: equal (tie)
    assert (r["n_better"], r["n_worse"], r["n_tie"], r["n"]) == (2, 1, 2, 5)
    assert r["ci_lo"] <= r["share_better"] <= r["ci_hi"]
    w = report.paired_comparison(tr, "A", "B", "c1", metric="within")
    # within 1 cm: A trials 0,1,2; B trials 0,2 (1 is 1e-2, not < 1e-2; 3 unstable)
    assert (w["n_better"], w["n_worse"]) == (1, 0)
    pl = report.paired_table(tr, "A", plausible_only=True)
    assert pl["n"].tolist() == [3]
    # Both stable: trial 3 (B unstable) leaves the comparison.
    bs = report.paired_comparison(tr, "A", "B", "c1", metric="within", both_stable=True)
    assert (bs["n"], bs["n_better"], bs["n_worse"]) == (4, 1, 0)
    assert report.paired_table(tr, "A", metric="within", both_stable=True)["n"].tolist() == [4]


def test_verdict_rests_on_the_within_tolerance_tests_and_states_the_plausible_draws():
    def pw(nb, nw, n):
        return dict(n=n, n_better=nb, n_worse=nw, share_better=nb / n, ci_lo=0.0, ci_hi=1.0,
                    p_sign=report.sign_test(nb, nw))
    row = dict(within_tol=0.5, within_tol_ci=[0.4, 0.6], fraction_unstable=0.1, fraction_diverged=0.1,
               median_sse_y=1e-12, median_settling_time=2.0)
    head = dict(cases={"c2": 0.6}, n_trials=100, tol_m=0.01, strongest={"c2": "offset-free MPC"},
                strongest_plausible={"c2": "offset-free MPC"},
                c2={"MPC": row, "DHC-ss": row, "offset-free MPC": row, "DHC-paper": dict(dhc_started=0.0, dhc_active=0.0),
                    "n_plausible_draws": 40},
                paired_within={"c2": {"MPC": pw(30, 0, 100), "offset-free MPC": pw(12, 2, 100)}},
                paired_within_both_stable={"c2": {"offset-free MPC": pw(1, 2, 80)}},
                paired_within_plausible={"c2": {"offset-free MPC": pw(0, 21, 40)}},
                plausible={"c2/offset-free MPC": dict(within_tol=0.9), "c2/DHC-ss": dict(within_tol=0.4)})
    md = report.verdict_markdown(head)
    assert "sign test" not in md                       # the SSE sign tests are not verdict tests
    assert "**beats it**" in md and "**is worse than it**" in md and "robustness" in md
    assert "40 physically plausible draws" in md and "(0 of 40" in md
    assert "wanders" not in md
    head["scenarios"] = [dict(scenario=n, case="c2", controller=c, within_tol=w) for n, c, w in
                         (("measurement noise", "DHC-ss", 0.96), ("measurement noise", "offset-free MPC", 1.0),
                          ("measurement noise, 20 s", "DHC-ss", 0.8), ("measurement noise, 20 s", "offset-free MPC", 1.0))]
    md = report.verdict_markdown(head)
    assert "measurement noise, 20 s: `DHC-ss` 80.0 %, offset-free MPC 100.0 %" in md and "wanders" in md
    line = report.readme_lines(head)[0]
    assert "plausible draws the strongest baseline is offset-free MPC" in line and "0–21" in line


def test_all_unstable_case_renders_dashes_and_strict_json():
    tr = _table({"MPC": [0.1, 0.2], "DHC-ss": [0.1, 0.2]}, stable={"MPC": [False, False], "DHC-ss": [False, False]})
    tab = report.table1(tr)
    md = report.table1_markdown(tab)
    assert "—" in md and "nan" not in md.lower()
    assert tab["within_tol"].tolist() == [0.0, 0.0]
    clean = report.strict({"a": np.nan, "b": [np.inf, 1.0], "c": np.float64(2.0), "d": np.bool_(True)})
    assert json.loads(json.dumps(clean, allow_nan=False)) == {"a": None, "b": [None, 1.0], "c": 2.0, "d": True}


def test_values_below_the_display_threshold_are_reported_as_such():
    assert report.fmt_m(3e-11) == "< 1e-09"
    assert report.fmt_m(0.0123) == "0.0123"
    assert report.fmt_m(np.nan) == "—"


def test_empty_or_foreign_tables_are_named_errors():
    with pytest.raises(ValueError, match="empty"):
        report.table1(pd.DataFrame(columns=COLUMNS))
    with pytest.raises(ValueError, match="lacks the columns"):
        report.table1(pd.DataFrame({"x": [1]}))
    with pytest.raises(ValueError, match="DataFrame"):
        report.scenario_table([1, 2])


def test_strongest_baseline_is_chosen_on_the_physical_scale():
    tr = _table({"MPC": [0.05, 0.05, 0.05], "oracle MPC": [1e-10, 1e-10, 0.05], "integral": [1e-3, 1e-3, 1e-3],
                 "DHC-ss": [1e-11, 1e-11, 1e-11]})
    tab = report.table1(tr)
    assert report.strongest_baseline(tab, "c1") == "integral"


def test_perturbation_table_counts_moved_and_flipped_trials():
    import pandas as pd

    from dhc_study.planar.report import perturbation_table

    base = pd.DataFrame({"case": "c1", "trial": [0, 1, 2], "controller": "X", "stable": True,
                         "sse_y": [1e-4, 9e-3, 2e-3], "sse_z": [0.0, 0.0, 0.0]})
    pert = base.copy()
    pert.loc[1, "sse_y"] = 1.2e-2      # moves 3 mm and leaves the 1 cm band
    pert.loc[2, "sse_y"] = 2.5e-3      # moves 0.5 mm: neither moved nor flipped
    t = perturbation_table(base, pert.iloc[::-1], tol=1e-2)  # row order does not matter
    r = t.iloc[0]
    assert (r.n_trials, r.n_moved, r.n_flipped) == (3, 1, 1)
    assert abs(r.max_delta_m - 3e-3) < 1e-12 and r.within_base == 1.0 and abs(r.within_perturbed - 2 / 3) < 1e-12
    with pytest.raises(ValueError, match="same"):
        perturbation_table(base, pert.iloc[:2])
