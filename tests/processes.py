"""Helpers for tests that stop commands: the processes a command left behind."""

from __future__ import annotations

from pathlib import Path


def session_members(sid: int) -> set[int]:
    """Live processes of session `sid` (Linux /proc), zombies excluded."""
    out = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        if fields[0] != "Z" and int(fields[3]) == sid:
            out.add(int(entry.name))
    return out
