"""Flag values the machine cannot do and hostile command-line input: one line, exit 2, before any work."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from handplan.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
DATA = "testpaths_cyl35_d_v0.pkl"


def _refused(argv, capsys) -> str:
    """The one line `handplan ARGV` answers with, exiting 2 (a usage error or an InputError)."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (code, err)
    return err


HUGE = [
    (["compare", "cyl35_pocket", "--trials", "1000000000"], "--trials"),
    (["compare", "cyl35_pocket", "--paths", "1000000000"], "--paths"),
    (["collect", "--object", "cyl35", "--validation-paths", "1000000000", "--out", "x.pkl"], "--validation-paths"),
    (["collect", "--object", "cyl35", "--transitions", "1000000000000", "--out", "x.npz"], "--transitions"),
    (["plan", "cyl35_pocket", "--benchmark", "--runs", "1000000000"], "--runs"),
    (["calibrate", "--paths", DATA, "--popsize", "1000000000", "--out", "h.yaml"], "--popsize"),
    (["calibrate", "--paths", DATA, "--budget", "1000000000", "--out", "h.yaml"], "--budget"),
    (["train", "nn", "--data", DATA, "--out", "m.npz", "--ensemble", "1000000"], "--ensemble"),
    (["train", "nn", "--data", DATA, "--out", "m.npz", "--smooth", "1000000000"], "--smooth"),
    (["train", "nn", "--data", DATA, "--out", "m.npz", "--epochs", "1000000000"], "--epochs"),
    (["train", "nn", "--data", DATA, "--out", "m.npz", "--prior", "sim", "--sim-transitions", "1000000000000"],
     "--sim-transitions"),
    (["train", "nn", "--data", DATA, "--out", "m.npz", "--prior", "sim", "--sim-transitions", "0"],
     "--sim-transitions"),
    (["evaluate", "--cv", "leave-one-object-out", "--kind", "nn", "--paths", DATA, "--prior", "sim",
      "--sim-transitions", "1000000000000"], "--sim-transitions"),
    (["evaluate", "--model", "m.npz", "--paths", DATA, "--starts", "1000000000"], "--starts"),
    (["hand", "emulate", "--seed", "-1"], "--seed"),
    (["hand", "emulate", "--duration", "nan"], "--duration"),
    (["hand", "emulate", "--duration", "-1"], "--duration"),
    (["hand", "status", "--watch", "nan"], "--watch"),
    (["hand", "status", "--watch", "inf"], "--watch"),
    (["track", "cyl35_pocket", "--seed", "9" * 5000], "--seed"),
    (["compare", "cyl35_pocket", "--hand-noise", "1e999"], "--hand-noise"),
]


@pytest.mark.parametrize("argv, flag", HUGE, ids=lambda a: " ".join(a[-2:]) if isinstance(a, list) else a)
def test_out_of_bounds_flags_are_refused_in_one_line(capsys, argv, flag):
    start = time.perf_counter()
    err = _refused(argv, capsys)
    assert flag in err and "expected" in err and len(err) < 300, err
    assert time.perf_counter() - start < 5  # refused before any work


@pytest.mark.parametrize("hidden, words", [("100000,100000", "layer sizes"), ("4096,4096,4096,4096", "weights")])
def test_train_refuses_a_net_too_big_before_reading_the_data(tmp_path, capsys, hidden, words):
    err = _refused(["train", "nn", "--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "m.npz"),
                    "--hidden", hidden], capsys)
    assert "--hidden" in err and words in err, err


def test_every_count_states_its_bound_and_metavars_agree():
    """--seed, --trials, --hand-noise...: the same metavar on every command, and each count flag bounded."""
    parser = build_parser()
    metavars = {}

    def walk(p):
        for action in p._actions:
            if hasattr(action, "choices") and isinstance(action.choices, dict):
                for sub in action.choices.values():
                    walk(sub)
            elif action.option_strings and action.type is not None:
                flag = action.option_strings[0]
                metavars.setdefault(flag, set()).add(action.metavar)
                assert action.metavar is not None, f"{p.prog} {flag} has no metavar"
                assert action.type not in (int, float), f"{p.prog} {flag} is unbounded ({action.type.__name__})"

    walk(parser)
    assert metavars["--seed"] == {"N"} and metavars["--trials"] == {"N"} and metavars["--hand-noise"] == {"F"}
    assert all(len(m) == 1 for flag, m in metavars.items() if not flag.startswith("--adapt-")), metavars


@pytest.mark.parametrize("faults, words", [("dead=9", "no servo 9"), ("dead=1@nan", "finite"),
                                           ("overheat=2@inf", "finite"), ("seed=-1", "seed")])
def test_emulate_refuses_faults_it_cannot_inject(capsys, faults, words):
    err = _refused(["hand", "emulate", "--sim", "none", "--faults", faults], capsys)
    assert "--faults" in err and words in err, err


def test_emulate_refuses_a_link_it_cannot_make(tmp_path, capsys):
    for link, words in ((tmp_path / "missing" / "ttyT42", "no folder"), (Path("/proc/ttyT42"), "/proc"),
                        (tmp_path / ("n" * 300), "at most 255")):
        err = _refused(["hand", "emulate", "--sim", "none", "--link", str(link)], capsys)
        assert "--link" in err and words in err, err
    assert not (tmp_path / "missing").exists()


def test_hand_calibrate_replaces_a_symlink_never_writing_through_it(tmp_path, capsys):
    target = tmp_path / "shared_preset.yaml"
    target.write_text("keep me")
    link = tmp_path / "my_t42.yaml"
    link.symlink_to(target)
    assert main(["hand", "calibrate", "--open-ticks", "400,3700", "--closed-ticks", "3700,400",
                 "--out", str(link)]) == 0
    assert target.read_text() == "keep me"
    assert not link.is_symlink() and "actuators" in link.read_text()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_a_reader_leaving_the_pipe_ends_the_command_quietly(rum_dir):
    """`handplan data info FILE | head` with the reader gone: exit 0, no BrokenPipeError traceback."""
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    read, write = os.pipe()
    os.close(read)
    proc = subprocess.run([sys.executable, "-m", "handplan.cli", "data", "info", str(rum_dir / DATA)], stdout=write,
                          stderr=subprocess.PIPE, text=True, env=env, timeout=60)
    os.close(write)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


# ---------------------------------------------------------------------- evaluate --cv leave-one-object-out

def _looo(rum_dir, *files, extra=()):
    return ["evaluate", "--cv", "leave-one-object-out", "--kind", "knn", "--paths", str(rum_dir / DATA),
            *map(str, files), "--starts", "2", "--horizons", "10", "--buckets", "none", *extra]


@pytest.mark.parametrize("kind", ["folder", "device", "model", "text"])
def test_leave_one_object_out_names_the_file_that_is_not_paths(rum_dir, tmp_path, capsys, kind):
    from handplan.dynamics import SimModel

    path = {"folder": tmp_path, "device": Path("/dev/zero"), "model": tmp_path / "sim.npz",
            "text": tmp_path / "notes.txt"}[kind]
    if kind == "model":
        SimModel().save(path)
    elif kind == "text":
        path.write_text("not paths\n")
    err = _refused(_looo(rum_dir, path), capsys)
    assert str(path) in err and "several hands" not in err, err


def test_leave_one_object_out_takes_a_dataset_beside_a_rum_file(rum_dir, tmp_path, capsys):
    from handplan.data.paths import paths_from_file
    from handplan.dynamics.training import dataset_from_paths

    other = tmp_path / "cyl30_paths.npz"
    dataset_from_paths(paths_from_file(rum_dir / "testpaths_cyl30_d_v0.pkl"), {"object": "cyl30"}).save(other)
    csv = tmp_path / "looo.csv"
    assert main(_looo(rum_dir, other, extra=["--csv", str(csv)])) == 0
    assert str(other) in capsys.readouterr().out
    assert len(csv.read_text().splitlines()) == 3  # the header and one row per object


def test_leave_one_object_out_refuses_what_leaves_nothing_to_test_or_write(rum_dir, tmp_path, capsys):
    second = rum_dir / "testpaths_cyl30_d_v0.pkl"
    err = _refused(_looo(rum_dir, second, extra=["--target-paths", "99"]), capsys)
    assert "--target-paths" in err and "6 paths" in err, err
    for bad in (tmp_path, Path("/proc/looo.csv")):
        start = time.perf_counter()
        err = _refused(_looo(rum_dir, second, extra=["--csv", str(bad)]), capsys)
        assert "--csv" in err and str(bad) in err, err
        assert time.perf_counter() - start < 2  # before the folds, not after


def test_the_leave_one_object_out_example_matches_one_hand(rum_dir):
    """`evaluate --help`'s glob picks the blue hand's files only, as the command requires."""
    from handplan.commands import evaluate
    from handplan.data.rum import parse_rum_name

    pattern = next(w for line in evaluate.__doc__.splitlines() if "leave-one-object-out" in line
                   for w in line.split() if "testpaths_*" in w).rsplit("/", 1)[1]
    files = sorted(rum_dir.glob(pattern))
    assert len(files) >= 2 and {parse_rum_name(f).hand for f in files} == {"blue"}


@pytest.mark.parametrize("shown", [True, False])
def test_one_progress_bar_shows_each_stage_of_a_long_task(monkeypatch, shown):
    """train --prior sim: the collection, then the training, on one bar; a hidden bar takes reports too."""
    from handplan.progress import progress_bar

    monkeypatch.setenv("HANDPLAN_PROGRESS", "1" if shown else "")
    with progress_bar(desc="train nn", unit="epoch") as bar:
        collect, train = bar.stage("sim prior: collect", "transition"), bar.stage("train nn", "epoch")
        for done in (100, 200):
            collect(done, 200)
        if shown:
            assert (bar.desc.rstrip(": "), bar.unit, bar.n, bar.total) == ("sim prior: collect", "transition", 200, 200)
        train(1, 3)
        train(3, 3)
        if shown:
            assert (bar.desc.rstrip(": "), bar.unit, bar.n, bar.total) == ("train nn", "epoch", 3, 3)
