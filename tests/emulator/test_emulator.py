"""The servo emulator: `handplan hand emulate`, faults, servo motion, load and heat, the shared sim state."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from handplan.errors import InputError
from handplan.hardware.bus import ServoBus
from handplan.hardware.calibration import load_calibration
from handplan.hardware.control_table import XM430_MODEL
from handplan.emulator.server import ServoEmulator
from handplan.emulator.faults import parse_faults
from handplan.emulator.state import emulator_state_provider
from hardware_fixtures import FAST, LATENCY, wait_for  # noqa: E402  (tests/ is on sys.path)



def test_fault_syntax():
    plan = parse_faults("lost=0.1, crc=0.05,dead=2@5s,overheat=1,dead=3@0.5,seed=7")
    assert plan.lost == 0.1 and plan.crc == 0.05 and plan.seed == 7
    assert plan.dead == {2: 5.0, 3: 0.5} and plan.overheat == {1: 0.0}
    assert not parse_faults("").any
    for bad, where in (("lost=2", "lost=2"), ("melt=1", "melt=1"), ("dead=x@1", "dead=x@1"), ("crc", "crc")):
        with pytest.raises(InputError) as exc:
            parse_faults(bad)
        assert exc.value.source == "faults" and exc.value.field == where


def test_emulate_command_prints_the_pty_then_serves_until_sigterm(tmp_path):
    link = tmp_path / "ttyT42"
    proc = subprocess.Popen([sys.executable, "-m", "handplan.cli", "hand", "emulate", "--baud", str(FAST),
                             "--sim", "none", "--link", str(link), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/") and os.path.realpath(link) == path
        with ServoBus(str(link), FAST, latency_ms=LATENCY) as bus:
            assert bus.ping(1) == XM430_MODEL and bus.ping(2) == XM430_MODEL
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["packets"] >= 2 and summary["replies"] >= 2
    assert not link.exists()


def test_emulate_command_bad_input_is_one_line(capsys):
    from handplan.cli import main

    assert main(["hand", "emulate", "--faults", "lost=7"]) == 2
    assert main(["hand", "emulate", "--sim", "nothing"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "lost=7" in err[0] and "nothing" in err[1]


def test_the_time_the_hand_stands_open_before_a_reoffer_is_checked():
    for bad in (0.0, -1.0, float("nan"), 11.0):
        with pytest.raises(InputError, match="reoffer_open_s: expected seconds in"):
            ServoEmulator(sim="cyl35", reoffer_open_s=bad)
    with ServoEmulator(sim="cyl35", reoffer_open_s=0.1, publish_state=False) as emu:
        assert emu.reoffer_open_s == 0.1


def test_position_follows_the_goal_at_the_velocity_limit():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False) as emu:
        s = emu.servo(1)
        speed = s.max_speed()  # ticks/s at the default Velocity Limit (≈ 46 rev/min)
        assert 3000 < speed < 3300
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            start = bus.read(1, "present_position")
            bus.write(1, "torque_enable", 1)
            t0 = time.monotonic()
            bus.write(1, "goal_position", start + 2000)
            time.sleep(0.2)
            moved = bus.read(1, "present_position") - start
            elapsed = time.monotonic() - t0
            assert 0.5 * speed * 0.2 < moved <= speed * elapsed + 2
            assert wait_for(lambda: bus.read(1, "present_position") == start + 2000)
            assert bus.read(1, "moving") == 0


def test_load_rises_as_the_fingers_close_on_the_object():
    cal = load_calibration()
    with ServoEmulator(baud=FAST, sim="cyl35", calibration=cal, publish_state=False) as emu:
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            for i in cal.ids:
                bus.write(i, "torque_enable", 1)
            loads = []
            for angle in np.arange(0.3, 0.47, 0.01):
                bus.sync_write("goal_position", {a.id: a.to_ticks(angle) for a in cal.actuators})
                time.sleep(0.04)
                rows = bus.sync_read(cal.ids, "present_current", "present_temperature")
                loads.append([abs(rows[i]["present_current"]) for i in cal.ids])
            loads = np.array(loads)
            assert np.all(loads[:3] < 5)  # open: tendons just taut

            def closed_on_it():  # the sim steps at most 0.1 s at a time: a starved emulator lags
                rows = bus.sync_read(cal.ids, "present_current", "present_temperature")
                return all(abs(rows[i]["present_current"]) > 60 for i in cal.ids)

            assert wait_for(closed_on_it, timeout=10.0)  # closed on the cylinder
        assert emu.phase == "held"  # the object was let go into the fingers
        row = emu.state_row()
        assert 15 < row[0] < 45 and 60 < row[1] < 130  # the object between the fingers


def test_temperature_climbs_under_load_and_cools_without():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False, heating=0.1, cooling=0.2) as emu:
        s = emu.servo(1)
        emu.set_load(1, 150)
        assert wait_for(lambda: s.temperature > 30 + 3, timeout=10.0)  # about 0.3 s unloaded
        hot = s.temperature
        assert emu.servo(2).temperature < 30.5  # no load on servo 2
        emu.set_load(1, 0)
        assert wait_for(lambda: s.temperature < hot - 0.5, timeout=10.0)


def test_overheat_fault_sets_the_hardware_error_and_cuts_torque():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False, faults="overheat=2") as emu:
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            bus.write(2, "torque_enable", 1)
            emu.set_temperature(2, 79.0)  # 3 °C/s from here
            assert wait_for(lambda: bus.hardware_status(2) != 0, timeout=2.0)
            assert bus.read(2, "torque_enable", check_alert=False) == 0
            assert bus.hardware_status(1) == 0


def test_state_provider_gives_the_sim_row_to_another_reader():
    with ServoEmulator(baud=FAST, sim="cyl35") as emu:
        provider = emulator_state_provider(emu.path)

        def matches() -> bool:  # published every 10 ms (later on a loaded machine): the fingers may settle
            row, now = provider(), emu.state_row()
            return (row.shape == (13,) and np.all(np.isfinite(row)) and np.allclose(row[:3], now[:3], atol=0.5)
                    and np.allclose(row[3:11], now[3:11], atol=2e-3))

        assert wait_for(matches, timeout=10.0)
        path = emu.path
    # the emulator stopped: its row goes stale after STALE_AFTER_S
    assert wait_for(lambda: np.all(np.isnan(provider())), timeout=10.0)
    with pytest.raises(InputError, match="emulate"):
        emulator_state_provider(path)


_TRUNCATES = textwrap.dedent("""
    import os, time
    import numpy as np
    from handplan.emulator.server import ServoEmulator
    from handplan.emulator.state import emulator_state_provider, state_path
    with ServoEmulator(baud=1000000, sim=None) as emu:
        provider = emulator_state_provider(emu.path)
        published = lambda: np.all(np.isfinite(provider()[11:13]))  # free servos: the loads only
        for _ in range(3):
            while not published():
                time.sleep(0.005)
            with emu.lock:  # between two of the emulator's writes: the reader must see the short file
                os.truncate(state_path(emu.path), 0)
                assert np.all(np.isnan(provider()))
        print("alive", flush=True)
""")


def test_a_truncated_state_file_is_no_row_not_a_sigbus():
    """Both the emulator (writing) and the driver (reading) outlive a state file truncated under them;
    the emulator's next write makes it whole again. In a child: a SIGBUS would kill the test run."""
    r = subprocess.run([sys.executable, "-c", _TRUNCATES], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout == "alive\n", (r.returncode, r.stderr)


def test_bus_watchdog_halts_a_servo_the_host_stops_talking_to():
    from handplan.hardware import protocol
    from handplan.hardware.bus import ServoFault
    from handplan.hardware.control_table import BUS_WATCHDOG_ERROR

    with ServoEmulator(baud=FAST, sim=None, publish_state=False) as emu:
        s1, s2 = emu.servo(1), emu.servo(2)
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            start = {i: bus.read(i, "present_position") for i in (1, 2)}
            for i in (1, 2):
                bus.write(i, "torque_enable", 1)
            bus.write(1, "bus_watchdog", 25)  # 0.5 s; servo 2 keeps it off
            # a host that keeps talking (every 20 ms) keeps the watchdog fed
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                bus.read(1, "present_position")
                time.sleep(0.02)
            assert not s1.bus_watchdog_tripped and s1.torque_enabled
            goal = {i: 4000 if start[i] < 2048 else 100 for i in (1, 2)}  # a long move (about 0.8 s)
            for i in (1, 2):
                bus.write(i, "goal_position", goal[i])
            assert wait_for(lambda: abs(s1.position - start[1]) > 50)
            # ... and one that goes quiet: servo 1 stops where it is, still holding (torque on), as an XM does
            assert wait_for(lambda: s1.bus_watchdog_tripped, timeout=5.0)
            assert s1.bus_watchdog_tripped_at - s1.last_heard > 0.5
            halted = s1.position
            assert abs(halted - goal[1]) > 50 and s1.get("goal_position") == round(halted)
            assert s1.torque_enabled
            assert wait_for(lambda: s2.position == goal[2])  # no watchdog: servo 2 went on
            assert abs(s1.position - halted) <= 1
            assert bus.read(1, "bus_watchdog") == BUS_WATCHDOG_ERROR
            with pytest.raises(ServoFault) as exc:  # goals are read-only in the watchdog error state
                bus.write(1, "goal_position", start[1])
            assert exc.value.error == protocol.ERR_DATA_RANGE
            with pytest.raises(ServoFault):  # a new period needs the error cleared first
                bus.write(1, "bus_watchdog", 25)
            bus.write(1, "bus_watchdog", 0)  # clears the error; goals are accepted again
            bus.write(1, "goal_position", start[1])
            assert wait_for(lambda: abs(s1.position - start[1]) <= 1)


def test_state_file_is_private_and_never_follows_a_planted_link(tmp_path, monkeypatch):
    import stat
    import tempfile

    from handplan.errors import HandplanError
    from handplan.emulator.state import StatePublisher, state_dir, state_path

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # a temp folder of the test's own
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    port = "/dev/pts/4242"
    os.symlink(victim, state_path(port))  # planted where the state file goes
    publisher = StatePublisher(port)
    try:
        info = os.lstat(publisher.path)
        assert stat.S_ISREG(info.st_mode) and stat.S_IMODE(info.st_mode) == 0o600
        assert stat.S_IMODE(os.lstat(state_dir()).st_mode) == 0o700
    finally:
        publisher.close()
    assert victim.read_text() == "precious"
    # a folder someone else prepared (here: a symlink to an open folder) is refused, not used
    os.rmdir(state_dir())
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o777)
    os.symlink(shared, tmp_path / f"handplan-{os.getuid()}")
    with pytest.raises(HandplanError, match="not a private folder"):
        StatePublisher(port)
    assert list(shared.iterdir()) == []
