"""The comparison behind `make check`: the tolerance table, tables as displayed, figures, manifests."""
import json
import shutil
import sys
from pathlib import Path

import pandas as pd
import pytest

from dhc_study.pipeline import check
from dhc_study.pipeline.check import TOLERANCES, compare_trees, tolerance

sys.path.insert(0, str(Path(__file__).parent))
from fake_papermill import pdf, png  # noqa: E402


def _tree(root, value=1.0, table="| a | 0.123 |\n", sse=5.3e-11, shade=100):
    (root / "data").mkdir(parents=True)
    (root / "figures").mkdir()
    pd.DataFrame({"name": ["x", "y"], "v": [value, 2.0]}).to_csv(root / "data" / "r.csv", index=False)
    pd.DataFrame({"controller": ["DHC", "MPC"], "sse_z": [sse, 0.03], "n_unstable": [0, 3]}).to_csv(
        root / "data" / "planar_trials.csv", index=False)
    (root / "data" / "h.json").write_text(json.dumps({"value": value, "n": 3}))
    (root / "figures" / "t.md").write_text(table)
    (root / "figures" / "f.png").write_bytes(png(40, 30, (shade, 20, 20)))
    (root / "figures" / "f.pdf").write_bytes(pdf(300, 200, "f"))
    (root / "data" / "example_log_synthetic.csv").write_text("shipped input\n")
    return root


def test_identical_trees_pass(tmp_path):
    rep = compare_trees(_tree(tmp_path / "a"), _tree(tmp_path / "b"))
    assert rep.ok, rep.problems
    assert "data/r.csv" in rep.compared and "data/example_log_synthetic.csv" not in rep.compared


def test_number_within_tolerance_passes_and_beyond_fails(tmp_path):
    assert compare_trees(_tree(tmp_path / "a"), _tree(tmp_path / "b", value=1.0 + 1e-9)).ok
    rep = compare_trees(_tree(tmp_path / "c"), _tree(tmp_path / "d", value=1.001))
    assert not rep.ok
    assert any("data/r.csv" in p for p in rep.problems) and any("data/h.json" in p for p in rep.problems)


def test_quantities_at_the_numerical_floor_compare_at_their_resolution(tmp_path):
    """A DHC z error of 5e-11 m that changes in its 4th digit (another BLAS kernel) is the same result;
    a change of a micrometre is not."""
    assert compare_trees(_tree(tmp_path / "a", sse=5.3e-11), _tree(tmp_path / "b", sse=5.9e-11)).ok
    rep = compare_trees(_tree(tmp_path / "c", sse=5.3e-11), _tree(tmp_path / "d", sse=1.2e-6))
    assert any("planar_trials.csv" in p and "sse_z" in p and "QP" in p for p in rep.problems), rep.problems


def test_counts_are_exact(tmp_path):
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    pd.DataFrame({"controller": ["DHC", "MPC"], "sse_z": [5.3e-11, 0.03], "n_unstable": [0, 4]}).to_csv(
        b / "data" / "planar_trials.csv", index=False)
    assert any("n_unstable" in p for p in compare_trees(a, b).problems)


def test_tolerance_table_has_a_reason_for_every_row_and_a_catch_all():
    assert all(len(t.reason) > 20 for t in TOLERANCES)
    assert (TOLERANCES[-1].file, TOLERANCES[-1].key) == ("*", "*")
    assert tolerance("data/planar_trials.csv", "sse_y").atol == 1e-6
    assert tolerance("data/02_planar_quadrotor_headlines.json", "median_sse_z").atol == 1e-6
    assert not tolerance("data/02_planar_quadrotor_headlines.json", "runtime_s").compare
    assert tolerance("data/toy_bounds.csv", "n_snapshots").rtol == 0


def test_display_rounding_in_tables(tmp_path):
    assert compare_trees(_tree(tmp_path / "a"), _tree(tmp_path / "b", table="| a | 0.124 |\n")).ok
    rep = compare_trees(_tree(tmp_path / "c"), _tree(tmp_path / "d", table="| a | 0.200 |\n"))
    assert any("figures/t.md" in p for p in rep.problems)
    rep = compare_trees(_tree(tmp_path / "e"), _tree(tmp_path / "f", table="| b | 0.123 |\n"))
    assert any("text" in p for p in rep.problems)


def test_missing_and_extra_files_fail(tmp_path):
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    (b / "figures" / "f.png").unlink()
    (b / "figures" / "new.pdf").write_bytes(pdf(10, 10, "n"))
    problems = compare_trees(a, b).problems
    assert any("f.png: committed but not regenerated" in p for p in problems)
    assert any("new.pdf: regenerated but not committed" in p for p in problems)


def test_wall_clock_keys_are_not_results(tmp_path):
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    for root, t in ((a, 1.5), (b, 9.0)):
        (root / "data" / "h.json").write_text(json.dumps({"value": 1.0, "n": 3, "runtime_s": t, "run_seconds": t}))
    assert compare_trees(a, b).ok


def test_tiny_quantities_are_still_compared(tmp_path):
    """A headline ratio of 5.3e-11 against 9e-10 is a different result, whatever the floor of the errors."""
    a, b = _tree(tmp_path / "a", value=5.3e-11), _tree(tmp_path / "b", value=9e-10)
    assert not compare_trees(a, b).ok


@pytest.mark.parametrize("corrupt, expected", [
    (lambda f: f.write_bytes(b""), "empty file"),
    (lambda f: f.write_bytes(f.read_bytes()[:10]), "invalid image"),
    (lambda f: f.write_bytes(f.read_bytes()[:-20]), "invalid image"),
])
@pytest.mark.parametrize("name", ["f.png", "f.pdf"])
def test_broken_figures_fail(tmp_path, corrupt, expected, name):
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    corrupt(a / "figures" / name)
    problems = compare_trees(a, b).problems
    assert any(f"figures/{name}: committed {expected}" in p for p in problems), problems


def test_figures_byte_identical_or_within_the_perceptual_tolerance(tmp_path):
    from PIL import Image

    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    with Image.open(b / "figures" / "f.png") as im:  # an antialiased edge moved: two pixels, not byte-identical
        im = im.convert("RGB")
        im.putpixel((3, 4), (180, 20, 20))
        im.putpixel((4, 4), (120, 20, 20))
        im.save(b / "figures" / "f.png")
    rep = compare_trees(a, b)
    assert rep.ok, rep.problems
    assert any("f.png: not byte-identical" in n and "perceptual" in n for n in rep.notes)
    c, d = _tree(tmp_path / "c"), _tree(tmp_path / "d", shade=200)
    assert any("f.png: differs beyond the perceptual tolerance" in p for p in compare_trees(c, d).problems)
    e, f = _tree(tmp_path / "e"), _tree(tmp_path / "f")
    (f / "figures" / "f.png").write_bytes(png(41, 30, (100, 20, 20)))
    assert any("f.png: size differs" in p for p in compare_trees(e, f).problems)
    shutil.copy(f / "figures" / "f.png", e / "figures" / "f.png")
    (f / "figures" / "f.pdf").write_bytes(pdf(301, 200, "f"))
    assert any("f.pdf: size differs" in p for p in compare_trees(e, f).problems)


def test_command_line_exit_codes(tmp_path, capsys):
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert check.main([str(a), str(b)]) == 0
    pd.DataFrame({"name": ["x", "y"], "v": [1.5, 2.0]}).to_csv(b / "data" / "r.csv", index=False)
    assert check.main([str(a), str(b)]) == 1
    assert "MISMATCH data/r.csv" in capsys.readouterr().out


# ---------------------------------------------------------------- rounding-sensitive trials
def _sensitive_tree(root, n_div=10, within=0.5, sse_marked=0.01, k=2, md_count=None, marked=True):
    (root / "data").mkdir(parents=True)
    (root / "figures").mkdir()
    pd.DataFrame({"case": ["c1"] * 3, "trial": [0, 1, 2], "controller": ["A"] * 3,
                  "sse_z": [1e-3, sse_marked, 2e-3], "diverged": [False, marked and sse_marked > 1, False],
                  "rounding_sensitive": [False, marked, False]}).to_csv(root / "data" / "planar_trials.csv",
                                                                         index=False)
    pd.DataFrame({"case": ["c1", "c2"], "n_trials": [100, 100], "n_diverged": [n_div, 3],
                  "within_tol": [within, 0.9], "sse_z_median": [sse_marked, 4e-3],
                  "n_rounding_sensitive": [k, 0]}).to_csv(root / "figures" / "table1.csv", index=False)
    (root / "data" / "planar_h.json").write_text(json.dumps(
        {"c1": {"n_trials": 100, "n_rounding_sensitive": k, "fraction_diverged": n_div / 100},
         "lines": [f"diverged in {n_div} of 100 trials"]}))
    (root / "figures" / "table1.md").write_text(f"| c1 | {n_div if md_count is None else md_count} |\n")
    return root


def test_a_marked_trial_is_not_compared_value_by_value(tmp_path):
    a = _sensitive_tree(tmp_path / "a", sse_marked=0.01)
    b = _sensitive_tree(tmp_path / "b", sse_marked=5.0)          # the marked trial moved (and diverged)
    rep = compare_trees(a, b)
    assert not any("planar_trials.csv" in p for p in rep.problems), rep.problems
    assert any("1 rounding-sensitive trials not compared" in n for n in rep.notes)
    # ... but an unmarked trial that moves is caught.
    c = _sensitive_tree(tmp_path / "c", sse_marked=5.0, marked=False)
    d = _sensitive_tree(tmp_path / "d", sse_marked=0.01, marked=False)
    assert any("planar_trials.csv" in p and "sse_z" in p for p in compare_trees(c, d).problems)


def test_counts_and_fractions_move_within_the_marked_trials_and_not_beyond(tmp_path):
    a = _sensitive_tree(tmp_path / "a", n_div=10, within=0.50)
    ok = _sensitive_tree(tmp_path / "b", n_div=12, within=0.52)   # k = 2 of 100: +-2 and +-0.02
    rep = compare_trees(a, ok)
    assert rep.ok, rep.problems
    assert any("sse_z_median" in n or "not compared digit by digit" in n for n in rep.notes)
    bad = _sensitive_tree(tmp_path / "c", n_div=13, within=0.53)  # beyond k
    probs = compare_trees(a, bad).problems
    assert any("n_diverged" in p for p in probs) and any("within_tol" in p for p in probs)
    assert any("fraction_diverged" in p for p in probs), probs
    # A row that holds no marked trial is exact: c2's count may not move at all.
    e = _sensitive_tree(tmp_path / "e")
    t = pd.read_csv(e / "figures" / "table1.csv")
    t.loc[1, "n_diverged"] = 4
    t.to_csv(e / "figures" / "table1.csv", index=False)
    assert any("n_diverged" in p for p in compare_trees(a, e).problems)


def test_a_rendered_number_is_accepted_only_as_an_accepted_value(tmp_path):
    a = _sensitive_tree(tmp_path / "a", n_div=10)
    b = _sensitive_tree(tmp_path / "b", n_div=12)                 # the text says 12 as the table does
    rep = compare_trees(a, b)
    assert rep.ok, rep.problems
    c = _sensitive_tree(tmp_path / "c", n_div=12, md_count=17)    # the Markdown says something else
    assert any("figures/table1.md" in p for p in compare_trees(a, c).problems)


def test_a_figure_of_marked_trials_is_checked_for_validity_and_size_only(tmp_path):
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    def fig(root, shade, k):
        info = PngInfo()
        if k:
            info.add_text("rounding_sensitive", str(k))
        Image.new("RGB", (40, 30), (shade, 20, 20)).save(root / "figures" / "s.png", pnginfo=info)

    a, b = _sensitive_tree(tmp_path / "a"), _sensitive_tree(tmp_path / "b")
    fig(a, 100, 2)
    fig(b, 200, 2)
    rep = compare_trees(a, b)
    assert rep.ok, rep.problems
    assert any("s.png" in n and "rounding-sensitive" in n for n in rep.notes)
    fig(a, 100, 0)
    fig(b, 200, 0)
    assert any("s.png" in p for p in compare_trees(a, b).problems)
