"""The planar notebook end to end with 3 trials per case, into a temporary out_dir."""
import json

import numpy as np
import pandas as pd

from conftest import run_notebook

COLUMNS = ["case", "sigma", "trial", "seed", "controller", "m", "Ixx", "stable", "settling_time", "effort",
           "sse_y", "sse_z", "overshoot", "diverged"]


def test_notebook_small(tmp_path):
    run_notebook("02_planar_quadrotor", tmp_path, n_trials=3, n_ablation_trials=2, n_nonlinear_trials=2, n_workers=1,
                 t_final=6.0)
    df = pd.read_csv(tmp_path / "data" / "planar_trials.csv")
    assert list(df.columns) == COLUMNS
    assert not (df["diverged"] & df["stable"]).any(), "a diverged trial is never stable"
    ctrls = {"SFC", "MPC", "MRAC", "DHC", "DHC-paper", "DHC-paper-pinv", "DHC-inverse"}
    assert set(df["controller"]) == ctrls
    assert len(df) == 2 * 3 * len(ctrls)
    assert set(df["case"]) == {"c1", "c2"} and set(df["trial"]) == {0, 1, 2}
    assert np.all(df["m"] > 0) and np.all(df["Ixx"] > 0)
    # Same draws for every controller of a trial.
    assert df.groupby(["case", "trial"])["m"].nunique().max() == 1
    # Unstable rows carry NaN metrics, stable rows finite ones.
    st = df["stable"].astype(bool)
    assert df.loc[st, ["settling_time", "sse_y", "sse_z"]].notna().all().all()
    assert df.loc[~st, ["settling_time", "sse_y", "sse_z"]].isna().all().all()
    # The literal algorithm never starts with a constant set point: identical to the MPC.
    mpc = df[df["controller"] == "MPC"].reset_index(drop=True)
    pap = df[df["controller"] == "DHC-paper"].reset_index(drop=True)
    pd.testing.assert_series_equal(mpc["sse_z"], pap["sse_z"])
    for f in ("table1.csv", "table1.md", "table1.tex", "fig_planar_trajectories.png", "fig_planar_sse.pdf"):
        assert (tmp_path / "figures" / f).stat().st_size > 0
    tab = pd.read_csv(tmp_path / "figures" / "table1.csv")
    assert {"sse_z_median", "sse_z_lo", "sse_z_hi", "sse_z_paper"} <= set(tab.columns)
    head = json.loads((tmp_path / "data" / "02_planar_quadrotor_headlines.json").read_text())
    assert head["c1"]["DHC-paper"]["dhc_active"] == 0.0
