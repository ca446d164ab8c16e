"""A built wheel carries what a fresh install needs: the shipped scenarios
and hand presets, found by bare name from the installed package."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # build from a copy: setuptools writes build/ and *.egg-info beside the sources
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "handplan", src / "handplan", ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(src),
                    "-w", str(out)], check=True, cwd=src, timeout=300)
    (whl,) = out.glob("handplan-*.whl")
    return whl


def test_wheel_holds_the_scenarios_and_presets(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = sorted(p.name for p in (REPO / "handplan" / "scenarios").glob("*.yaml"))
    assert "cyl35_pocket.yaml" in shipped
    for name in shipped:
        assert f"handplan/scenarios/{name}" in names
    drop_prone = sorted(p.name for p in (REPO / "handplan" / "scenarios" / "drop_prone").glob("*.yaml"))
    assert len(drop_prone) >= 8
    for name in drop_prone:
        assert f"handplan/scenarios/drop_prone/{name}" in names
    for name in ("blue.yaml", "red.yaml"):
        assert f"handplan/presets/{name}" in names


def test_bare_scenario_name_resolves_from_the_installed_package(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"  # no scenarios/ folder here
    work.mkdir()
    code = ("from handplan.scenario import load_scenario, resolve_scenario_path, shipped_scenarios\n"
            "import handplan\n"
            "print(handplan.__file__)\n"
            "print(resolve_scenario_path('cyl35_pocket'))\n"
            "print(load_scenario('cyl35_pocket').object)\n"
            "print(len(shipped_scenarios()))\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    res = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    package, scenario, obj, count = res.stdout.split()
    assert Path(package).is_relative_to(site)
    assert Path(scenario) == site / "handplan" / "scenarios" / "cyl35_pocket.yaml"
    assert obj == "cyl35"
    assert int(count) == len(list((REPO / "handplan" / "scenarios").glob("*.yaml")))
