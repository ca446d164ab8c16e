"""Shared pytest fixtures."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# pytester runs the skip summary's own test on a small suite in this process; the emulated hand of the
# real-hand collection tests (`emulator`) serves the stop-signal tests too
pytest_plugins = ["pytester", "collect_real_fixtures"]


def skip_reason(report) -> str:
    """Why a skipped test skipped, without pytest's "Skipped: " prefix."""
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    return reason.removeprefix("Skipped: ")


def pytest_terminal_summary(terminalreporter):
    """Each reason tests skipped for, once, with its count (`pytest -q` shows only the total);
    nothing more under `-rs`, which lists every skip itself."""
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped or terminalreporter.hasopt("s"):
        return
    reasons = Counter(skip_reason(r) for r in skipped)
    terminalreporter.write_sep("-", f"{len(skipped)} skipped, {len(reasons)} reason{'s' * (len(reasons) > 1)}")
    for reason, n in reasons.most_common():
        terminalreporter.write_line(f"{n:4d}  {reason}")


# Modules whose tests start a local Ray instance share one (`ray_executor`), so they run on one
# pytest-xdist worker; every other module is a group of its own, so that its module-scoped fixtures
# are built once (README's test command runs the suite on `-n auto` workers, `--dist loadgroup`).
RAY_MODULES = {"test_executor", "test_plan_benchmark"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rpartition(".")[2]
        item.add_marker(pytest.mark.xdist_group("ray" if module in RAY_MODULES else module))


@pytest.fixture(scope="session")
def ray_executor():
    """One local Ray instance with 2 CPUs for the session (its start costs seconds)."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'handplan[ray]')")
    from handplan.executor import get_executor

    saved = os.environ.pop("RAY_ADDRESS", None)
    ex = get_executor("ray", workers=2)
    try:
        yield ex
    finally:
        ex.close()
        if saved is not None:
            os.environ["RAY_ADDRESS"] = saved


@pytest.fixture(scope="session")
def rum_dir() -> Path:
    """The folder of real RUM validation paths (`testpaths_*_d_v0.pkl`):
    `$HANDPLAN_RUM_DIR`, else `<repo>/../shared/data/rum/validation`."""
    env = os.environ.get("HANDPLAN_RUM_DIR")
    path = Path(env) if env else REPO.parent / "shared" / "data" / "rum" / "validation"
    if not path.is_dir() or not any(path.glob("testpaths_*.pkl")):
        pytest.skip(f"RUM validation files not found at {path} (set HANDPLAN_RUM_DIR to the folder)")
    return path


@pytest.fixture(scope="session")
def shoot_data(tmp_path_factory):
    """3,000 sim transitions of cyl35 on the blue hand, shooting exploration: the one sim dataset
    the model, control, planning and transfer tests share (collected once per session)."""
    from handplan.collection.sim import CollectionConfig, collect

    return collect(CollectionConfig(object="cyl35", transitions=3000, seed=3, strategy="shoot",
                                    max_episode_steps=800), tmp_path_factory.mktemp("shoot") / "cyl35.npz")


@pytest.fixture(scope="session")
def small_nn(tmp_path_factory, shoot_data) -> Path:
    """A small NN of cyl35 trained on `shoot_data`."""
    from handplan.dynamics.training import train_model

    model = train_model("nn", shoot_data, seed=0, epochs=10, hidden=(32, 32))
    path = tmp_path_factory.mktemp("nn") / "cyl35_nn.npz"
    model.save(path)
    return path


@pytest.fixture(scope="session")
def small_ensemble(shoot_data, tmp_path_factory) -> Path:
    """Three small NN members of cyl35 on `shoot_data` (a model with a predictive distribution)."""
    from handplan.dynamics.training import train_model

    model = train_model("nn", shoot_data, seed=0, epochs=10, hidden=(32, 32), ensemble=3)
    path = tmp_path_factory.mktemp("ensemble") / "cyl35_ensemble.npz"
    model.save(path)
    return path


@pytest.fixture(scope="session")
def small_local_gp(shoot_data, tmp_path_factory) -> Path:
    """A local GP of cyl35 on `shoot_data` (a model that propagates its uncertainty by moments)."""
    from handplan.dynamics.training import train_model

    model = train_model("local-gp", shoot_data, seed=0)
    path = tmp_path_factory.mktemp("local_gp") / "cyl35_local_gp.npz"
    model.save(path)
    return path
