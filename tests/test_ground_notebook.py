"""The ground-effect notebook end to end with one clearance, one speed and one trial."""
import numpy as np
import pandas as pd
import pytest

from conftest import run_notebook

COLUMNS = ["clearance_r", "height", "speed", "controller", "dhc", "trial", "seed",
           "mean_dev_obstacle", "max_dev_obstacle", "rms_dev"]


def test_notebook_small(tmp_path):
    run_notebook("03_ground_effect_replay", tmp_path, clearances_r=[1], speeds=[1.0], n_trials=1,
                 run_ablation=False, sensitivity_k_ge=None, t_tail=0.5)
    df = pd.read_csv(tmp_path / "data" / "ground_effect_flights.csv")
    assert list(df.columns) == COLUMNS
    assert len(df) == 4
    assert set(df.controller) == {"pid", "geometric"} and set(df.dhc) == {True, False}
    assert np.allclose(df.height, 0.313)
    base = df[~df.dhc]
    assert base[["mean_dev_obstacle", "max_dev_obstacle", "rms_dev"]].notna().all().all()
    ok = df.dropna()
    assert (ok.max_dev_obstacle >= ok.mean_dev_obstacle).all()
    assert (ok[["mean_dev_obstacle", "max_dev_obstacle", "rms_dev"]] < 0.2).all().all()
    for stem in ("fig_ground_effect_errors", "fig_ground_effect_trajectories", "fig_log_replay"):
        assert (tmp_path / "figures" / f"{stem}.png").stat().st_size > 10_000
    assert (tmp_path / "data" / "03_ground_effect_replay_headlines.json").exists()


def test_notebook_rejects_bad_parameter_before_work(tmp_path):
    import papermill as pm
    with pytest.raises(pm.PapermillExecutionError, match="n_trials"):
        run_notebook("03_ground_effect_replay", tmp_path, n_trials=0)
    assert not (tmp_path / "data" / "ground_effect_flights.csv").exists()
