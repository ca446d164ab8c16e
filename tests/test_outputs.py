"""Output paths: refused before the work starts, never replacing a read-only file, kept when the write fails."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from handplan.cli import main
from handplan.outputs import atomic_write
from handplan.errors import InputError
from handplan.outputs import check_output, check_output_folder, save_or_keep

VALIDATION = Path(os.environ.get("HANDPLAN_RUM_DIR")
                  or Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "rum" / "validation")
PATHS = VALIDATION / "testpaths_cyl35_d_v0.pkl"


def read_only(path: Path, text: str = "keep me") -> Path:
    path.write_text(text)
    path.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    return path


@pytest.fixture
def bad_outputs(tmp_path):
    """Paths no command may write, each with a word its error must carry."""
    folder = tmp_path / "folder.npz"
    folder.mkdir()
    locked = read_only(tmp_path / "locked.npz")
    return {
        "folder": (folder, "is a folder"),
        "read-only": (locked, "read-only"),
        "proc": (Path("/proc/handplan_out.npz"), "/proc"),
        "sys": (Path("/sys/handplan/out.npz"), "/sys"),
        "device": (Path("/dev/null"), "/dev"),
        "under a file": (locked / "x.npz", "not a folder"),
    }


def test_check_output_refuses_each_bad_path_in_one_line(bad_outputs, tmp_path):
    for name, (path, words) in bad_outputs.items():
        with pytest.raises(InputError) as err:
            check_output(path, "--out")
        assert words in str(err.value) and "\n" not in str(err.value), name
        assert err.value.source == "--out"
    assert check_output(tmp_path / "new" / "deeper" / "x.npz") == tmp_path / "new" / "deeper" / "x.npz"
    assert not (tmp_path / "new").exists()  # checking creates nothing


def unwritable_names(tmp_path, suffix: str = ".npz") -> dict:
    """Paths no file can have, each with a word its error must carry: a symlink loop, a name of 300
    characters, a path of 5000."""
    loop = tmp_path / f"loop{suffix}"
    loop.symlink_to(loop.name)
    return {"symlink loop": (loop, "symlink loop"), "long name": (tmp_path / ("n" * 300 + suffix), "at most 255"),
            "long path": (tmp_path.joinpath(*["d" * 200] * 25, f"x{suffix}"), "bytes long")}


def test_check_output_refuses_names_no_file_can_have(tmp_path):
    for name, (path, words) in unwritable_names(tmp_path).items():
        for check in (check_output, check_output_folder):
            with pytest.raises(InputError) as err:
                check(path, "--out")
            message = str(err.value)
            assert words in message and "\n" not in message and len(message) < 400, (name, message)
    near_limit = tmp_path / ("n" * 250 + ".npz")  # 254 bytes: a name the kernel takes
    assert check_output(near_limit) == near_limit
    atomic_write(near_limit, lambda f: f.write(b"ok"))  # its temporary file's name fits too
    assert near_limit.read_bytes() == b"ok"


def test_check_output_folder(tmp_path):
    assert check_output_folder(tmp_path / "results") == tmp_path / "results"
    with pytest.raises(InputError, match="is a file"):
        check_output_folder(read_only(tmp_path / "f.txt"))
    with pytest.raises(InputError, match="/proc"):
        check_output_folder("/proc/results")


def test_atomic_write_never_replaces_a_read_only_file(tmp_path):
    locked = read_only(tmp_path / "plan.json")
    with pytest.raises(InputError, match="read-only"):
        atomic_write(locked, lambda f: f.write(b"new"))
    assert locked.read_text() == "keep me"
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"]  # no temporary left


def test_a_failed_final_write_keeps_the_results_and_names_the_copy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "gone" / "run.json"
    out.parent.mkdir()
    check_output(out)
    out.parent.rmdir()
    out.parent.write_text("a file where the folder was")  # the output went away during the run

    def save(path):
        atomic_write(path, lambda f: f.write(b'{"rows": [1, 2, 3]}'))

    with pytest.raises(InputError) as err:
        save_or_keep(out, save, "--out")
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("handplan-kept-")]
    assert len(kept) == 1 and kept[0].name.endswith("run.json")
    assert kept[0].read_text() == '{"rows": [1, 2, 3]}'
    message = str(err.value)
    assert str(kept[0]) in message and str(out) in message and "\n" not in message
    assert save_or_keep(tmp_path / "fine.json", save) == tmp_path / "fine.json"


@pytest.mark.parametrize("argv", [
    ["collect", "--object", "cyl35", "--transitions", "50", "--out", "{out}"],
    ["train", "knn", "--data", str(PATHS), "--out", "{out}"],
    ["plan", "cyl35_pocket", "--time", "0.5", "--out", "{out}"],
    ["track", "cyl35_pocket", "--out", "{out}"],
    ["plan", "cyl35_pocket", "--time", "0.5", "--rerun", "{out}"],
    ["plan", "cyl35_pocket", "--benchmark", "--runs", "1", "--time", "0.5", "--log", "{out}"],
    ["evaluate", "--cv", "leave-one-path-out", "--kind", "knn", "--paths", str(PATHS), "--plot", "{out}"],
    ["data", "export", str(PATHS), "--out", "{out}"],
    ["data", "plot", str(PATHS), "--out", "{out}"],
    ["calibrate", "--paths", str(PATHS), "--budget", "2", "--out", "{out}"],
    ["hand", "calibrate", "--open-ticks", "400,3700", "--closed-ticks", "3700,400", "--out", "{out}"],
    ["transfer", "--base", "missing.npz", "--data", str(PATHS), "--out", "{out}"],
], ids=lambda a: " ".join(a[:2]))
def test_every_command_refuses_a_bad_output_before_working(tmp_path, capsys, argv):
    """Read-only, a folder, and /proc: exit 2, one line naming the path, the read-only file intact."""
    if not PATHS.exists() and str(PATHS) in argv:
        pytest.skip("needs the RUM validation paths")
    locked = read_only(tmp_path / ("locked.rrd" if "--rerun" in argv else "locked.npz"))
    folder = tmp_path / ("folder.rrd" if "--rerun" in argv else "folder.npz")
    folder.mkdir()
    for bad in (locked, folder, Path("/proc/handplan.rrd" if "--rerun" in argv else "/proc/handplan.npz")):
        assert main([str(bad) if a == "{out}" else a for a in argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(bad) in err, err
    for name, (bad, words) in unwritable_names(tmp_path, ".rrd" if "--rerun" in argv else ".npz").items():
        assert main([str(bad) if a == "{out}" else a for a in argv]) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
    assert locked.read_text() == "keep me"


def test_compare_refuses_a_read_only_result_in_its_folder(tmp_path, capsys):
    read_only(tmp_path / "compare.csv")
    assert main(["compare", "cyl35_pocket", "--controllers", "carrot", "--trials", "1", "--paths", "1",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "compare.csv" in err and "read-only" in err and len(err.splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["compare.csv"]
