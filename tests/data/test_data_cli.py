"""`handplan data info | plot | export`."""

from __future__ import annotations

import argparse
import importlib
import json
import sys

import numpy as np
import pytest

from handplan.commands import data as data_command
from handplan.data import Dataset, Episode, load_any, read_raw_episodes
from handplan.errors import HandplanError


def _main(argv: list[str]) -> int:
    """`handplan.cli.main`, or, while another subcommand module cannot be
    imported yet, the same protocol with only the data command."""
    from handplan import cli

    try:
        for name in cli.COMMANDS:
            importlib.import_module(f"handplan.commands.{name}")
    except ImportError:
        return _data_only_main(argv)
    return cli.main(argv)


def _data_only_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="handplan")
    sub = parser.add_subparsers(dest="command")
    data_command.add_arguments(sub.add_parser(data_command.NAME))
    args = parser.parse_args(argv)
    try:
        return data_command.run(args)
    except HandplanError as exc:
        print(f"handplan {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _small_dataset(path, strategy, seed):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(3):
        s = rng.normal(size=(21, 13)) * 10 + 50
        eps.append(Episode(states=s[:-1], actions=rng.choice([-1.0, 1.0], size=(20, 2)), next_states=s[1:],
                           time_stamps=None, episode_number=i, failed=i == 0))
    Dataset.from_episodes(eps, {"object": "cyl35", "strategy": strategy, "action_mode": "discrete"}).save(path)
    return path


def test_info_on_validation_file(rum_dir, capsys):
    path = rum_dir / "testpaths_cyl35_d_v0.pkl"
    assert _main(["data", "info", str(path)]) == 0
    out = capsys.readouterr().out
    expected = len(load_any(path))
    line = next(l for l in out.splitlines() if l.startswith("transitions"))
    assert line.split()[-1] == str(expected)
    assert "cyl35" in out and "x range" in out


def test_info_json(rum_dir, capsys):
    path = rum_dir / "testpaths_cyl35_red_d_v0.pkl"
    assert _main(["data", "info", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["transitions"] == len(load_any(path))
    assert (s["object"], s["hand"], s["episodes"]) == ("cyl35", "red", 6)


def test_info_missing_file(tmp_path, capsys):
    missing = tmp_path / "missing.npz"
    assert _main(["data", "info", str(missing)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "missing.npz" in lines[0]
    assert captured.out == ""


def test_plot_writes_png(tmp_path, capsys):
    a = _small_dataset(tmp_path / "naive.npz", "naive", 0)
    b = _small_dataset(tmp_path / "shoot.npz", "shoot", 1)
    out = tmp_path / "plots" / "cmp.png"
    assert _main(["data", "plot", str(a), str(b), "--out", str(out), "--title", "naive vs shoot"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000


def test_plot_bad_format(tmp_path, capsys):
    a = _small_dataset(tmp_path / "a.npz", "naive", 0)
    assert _main(["data", "plot", str(a), "--out", str(tmp_path / "x.nope")]) == 2
    assert "unsupported image format" in capsys.readouterr().err
    assert not (tmp_path / "x.nope").exists()


def test_export_raw_and_npz(tmp_path, capsys):
    src = _small_dataset(tmp_path / "d.npz", "naive", 0)
    raw = tmp_path / "raw_t42_cyl35_d.obj"
    assert _main(["data", "export", str(src), "--out", str(raw), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["transitions"] == 60
    eps = read_raw_episodes(raw)
    assert [len(e) for e in eps] == [20, 20, 20] and [e.failed for e in eps] == [True, False, False]
    again = tmp_path / "again.npz"
    assert _main(["data", "export", str(raw), "--out", str(again)]) == 0
    np.testing.assert_array_equal(Dataset.load(again).states, Dataset.load(src).states)


@pytest.mark.parametrize("argv", [["data"], ["data", "info"], ["data", "plot", "x.npz"]])
def test_usage_errors_exit_2(argv, capsys):
    assert _main(argv) == 2
    assert "error" in capsys.readouterr().err
