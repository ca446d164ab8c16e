"""`handplan ARGS` run in the test's own process, for tests that are about what a command does and
says, not about the process (signals, exit codes of the interpreter, import time keep their subprocess)."""

from __future__ import annotations

from types import SimpleNamespace

from handplan.cli import main


def run_cli(capsys, *args) -> SimpleNamespace:
    """`main(args)` (each arg made a string) with what it printed: `returncode`, `stdout`, `stderr`,
    as `subprocess.run(..., capture_output=True, text=True)` gives them."""
    capsys.readouterr()  # what came before is not this command's
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out, stderr=err)
