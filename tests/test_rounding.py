"""Rounding-sensitive trials: what `rounding.mark` calls moved is what `make check` would not accept."""
import numpy as np
import pandas as pd
import pytest

from dhc_study.pipeline import rounding
from dhc_study.planar import study as planar


def _trials(sse, stable=(True, True, True)):
    return pd.DataFrame({"case": "c1", "trial": [0, 1, 2], "controller": "A", "sse_z": sse, "stable": stable})


def test_moves_within_the_check_tolerance_are_not_marked_and_beyond_are():
    base = _trials([1e-3, 2e-3, 5e-11])
    same = _trials([1e-3 * (1 + 1e-9), 2e-3, 7e-11])          # last digits, and the floor (below 1 µm)
    assert not rounding.mark(base, same, ["case", "trial", "controller"], "data/planar_trials.csv").any()
    moved = _trials([1e-3, 2e-3 + 5e-6, 5e-11], stable=(True, True, False))
    got = rounding.mark(base, moved.iloc[::-1], ["case", "trial", "controller"], "data/planar_trials.csv")
    assert got.tolist() == [False, True, True], "a value beyond 1 µm and a flipped flag; row order is irrelevant"
    assert rounding.count(base.assign(rounding_sensitive=got)) == 2 and rounding.count(base) == 0


def test_mismatched_tables_are_refused_with_the_parameter_named():
    base = _trials([1e-3, 2e-3, 3e-3])
    with pytest.raises(ValueError, match="keys"):
        rounding.mark(base, base, ["case", "nope"], "data/planar_trials.csv")
    with pytest.raises(ValueError, match="exactly base's rows"):
        rounding.mark(base, base.iloc[:2], ["case", "trial", "controller"], "data/planar_trials.csv")


def test_the_planar_probe_is_a_negligible_relative_change_of_the_draws():
    cfg = planar.validate_config(cases={"c1": 0.2}, n_trials=4, seed=3, controllers=["MPC"], dhc_variants={},
                                 t_final=6.0)
    a, _ = planar.run_study(cfg, keep_trajectories=False)
    b, _ = planar.run_study(planar.perturbed(cfg, 1e-12), keep_trajectories=False)
    np.testing.assert_allclose(b["m"], a["m"] * (1 + 1e-12), rtol=1e-15)
    assert not rounding.mark(a, b, ["case", "trial", "controller"], "data/planar_trials.csv").any(), \
        "the MPC's stable trials do not move"
    for bad in (0, 1e-6, "x"):
        with pytest.raises(ValueError, match="eps"):
            planar.perturbed(cfg, bad)
    with pytest.raises(ValueError, match="perturbation"):
        cfg.replace(perturbation=1e-3)
