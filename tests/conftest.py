"""Shared test fixtures: executing a notebook through papermill into a temporary out_dir."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def run_notebook(stem: str, out_dir: Path, **parameters) -> Path:
    """Execute ``notebooks/<stem>.ipynb`` with papermill (kernel ``python3``) writing under ``out_dir``.

    Returns the path of the executed notebook (in ``out_dir``).
    """
    import papermill as pm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    executed = out_dir / f"{stem}.executed.ipynb"
    parameters = {"out_dir": str(out_dir), **parameters}
    pm.execute_notebook(
        str(NOTEBOOKS / f"{stem}.ipynb"), str(executed), parameters=parameters,
        kernel_name="python3", cwd=str(NOTEBOOKS), progress_bar=False, log_output=False,
    )
    return executed


@pytest.fixture
def notebook_runner():
    """The :func:`run_notebook` function, as a fixture."""
    return run_notebook
