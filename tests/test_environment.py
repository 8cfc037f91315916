"""environment.yml (conda) and pyproject.toml (pip) list the same runtime packages."""
import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _split(spec: str) -> tuple[str, str]:
    m = re.match(r"^\s*([A-Za-z0-9_.\-]+)\s*(.*)$", spec)
    return m.group(1).lower().replace("_", "-"), m.group(2).replace(" ", "")


def test_conda_and_pip_list_the_same_packages():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    pip = dict(_split(s) for s in pyproject["project"]["dependencies"])
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    conda = dict(_split(s) for s in env["dependencies"] if isinstance(s, str) and not s.startswith(("python", "pip")))
    assert conda == pip


def test_required_runtime_packages_are_declared():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    names = {_split(s)[0] for s in pyproject["project"]["dependencies"]}
    required = {"numpy", "scipy", "control", "cvxpy", "osqp", "filterpy", "pandas", "matplotlib",
                "jupyter", "papermill", "ipykernel"}
    assert required <= names


def test_conda_environment_installs_the_package_with_its_extras():
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    pip_lists = [d["pip"] for d in env["dependencies"] if isinstance(d, dict) and "pip" in d]
    assert pip_lists and any(line.startswith("-e .") for line in pip_lists[0])
