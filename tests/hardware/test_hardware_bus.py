"""The servo bus (dynamixel-sdk) against the emulator over a real pseudo-terminal."""

from __future__ import annotations

import errno
import os
import random
import subprocess
import sys
import termios
import time

import pytest
import serial

from handplan.errors import InputError
from handplan.hardware import protocol
from handplan.hardware.bus import CommunicationError, PortInUse, ServoBus, ServoFault, open_error
from handplan.hardware.control_table import XM430, XM430_MODEL
from handplan.emulator.server import ServoEmulator
from hardware_fixtures import FAST, LATENCY, wait_for  # noqa: E402  (tests/ is on sys.path)



@pytest.fixture
def emu():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False) as e:
        yield e


@pytest.fixture
def bus(emu):
    with ServoBus(emu.path, FAST, latency_ms=LATENCY) as b:
        yield b


# --- packets --------------------------------------------------------------------------


def test_crc_and_stuffing_match_the_sdk():
    from dynamixel_sdk import PacketHandler

    ph = PacketHandler(2.0)
    rng = random.Random(0)
    for n in (1, 7, 40, 200):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert protocol.crc16(data) == ph.updateCRC(0, list(data), n)
    # the e-manual's ping of id 1
    assert protocol.build_packet(1, protocol.PING) == bytes.fromhex("FFFFFD00010300011 94E".replace(" ", ""))
    params = bytes([0x74, 0x00, 0xFF, 0xFF, 0xFD, 0x01])  # a header pattern inside a write's data
    pkt = protocol.build_packet(3, protocol.WRITE, params)
    assert pkt.count(b"\xff\xff\xfd\xfd") == 1
    sdk_pkt = ph.addStuffing(list(b"\xff\xff\xfd\x00\x03" + bytes([len(params) + 3, 0, protocol.WRITE]) + params
                                  + b"\x00\x00"))
    assert bytes(sdk_pkt[:-2]) == pkt[:-2]
    (got,) = protocol.PacketReader().feed(b"\x00\x13" + pkt)  # noise before the header is skipped
    assert got.crc_ok and got.servo_id == 3 and got.params == params


# --- round trips ------------------------------------------------------------------------


def test_ping_and_read_write_round_trip(bus, emu):
    assert bus.ping(1) == XM430_MODEL and bus.ping(2) == XM430_MODEL
    bus.write(1, "led", 1)
    assert bus.read(1, "led") == 1 and emu.servo(1).get("led") == 1
    bus.write(2, "profile_velocity", 123)
    assert bus.read(2, "profile_velocity") == 123
    emu.set_load(1, -57)  # signed 2-byte register
    assert bus.read(1, "present_current") == -57


def test_sync_read_of_both_servos_and_sync_write(bus, emu):
    rows = bus.sync_read([1, 2], "present_current", "present_temperature")
    assert set(rows) == {1, 2}
    for i in (1, 2):
        assert rows[i]["present_position"] == round(emu.servo(i).position)
        assert rows[i]["present_temperature"] == 30
    for i in (1, 2):
        bus.write(i, "torque_enable", 1)
    bus.sync_write("goal_position", {1: 2000, 2: 2100})  # no status packets: wait for the servos to act
    assert wait_for(lambda: emu.servo(1).get("goal_position") == 2000 and emu.servo(2).get("goal_position") == 2100)
    assert wait_for(lambda: all(abs(r["present_position"] - g) <= 1 for r, g in zip(
        bus.sync_read([1, 2], "present_current", "present_temperature").values(), (2000, 2100))))


def test_servo_reported_errors_are_servo_faults(bus):
    with pytest.raises(ServoFault) as exc:
        bus.write(1, "present_position", 5)  # read-only
    assert exc.value.error == protocol.ERR_ACCESS and exc.value.servo_id == 1
    bus.write(1, "torque_enable", 1)
    with pytest.raises(ServoFault, match="EEPROM"):
        bus.write(1, "operating_mode", 3)
    with pytest.raises(ServoFault) as exc:
        bus.write(1, "goal_position", 5000)  # beyond Max Position Limit
    assert exc.value.error == protocol.ERR_DATA_LIMIT
    with pytest.raises(ServoFault) as exc:
        bus.write(1, "torque_enable", 3)
    assert exc.value.error == protocol.ERR_DATA_RANGE


def test_hardware_error_raises_with_its_status(bus, emu):
    bus.write(1, "torque_enable", 1)
    emu.set_temperature(1, 85.0)  # above the 80 °C Temperature Limit
    with pytest.raises(ServoFault) as exc:
        bus.read(1, "present_position")
    assert exc.value.hardware_errors == ["overheating"]
    assert "overheating" in str(exc.value)
    # the data still comes when the alert is not checked; the servo shut its torque off
    assert bus.read(1, "torque_enable", check_alert=False) == 0
    with pytest.raises(ServoFault) as exc:
        bus.write(1, "torque_enable", 1)
    assert exc.value.error == protocol.ERR_RESULT_FAIL
    emu.set_temperature(1, 40.0)
    bus.reboot(1)
    assert bus.hardware_status(1) == 0


# --- communication faults ----------------------------------------------------------------------


def test_missing_servo_is_a_communication_error_after_bounded_retries(bus):
    t0 = time.monotonic()
    with pytest.raises(CommunicationError) as exc:
        bus.ping(9)
    assert exc.value.servo_id == 9 and exc.value.attempts == 3 and "no answer" in str(exc.value)
    assert time.monotonic() - t0 < 2.0  # bounded: three timeouts, not a hang


def test_lost_replies_are_retried():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False, faults="lost=0.1,seed=3") as emu:
        with ServoBus(emu.path, FAST, retries=6, latency_ms=LATENCY) as bus:
            for _ in range(25):
                rows = bus.sync_read([1, 2], "present_current", "present_temperature")
                assert set(rows) == {1, 2}
        assert emu.stats["lost"] > 0


@pytest.mark.parametrize("fault, detail", [("lost=1", "no answer"), ("crc=1", "corrupt")])
def test_every_reply_broken_gives_the_documented_error(fault, detail):
    with ServoEmulator(baud=FAST, sim=None, publish_state=False, faults=fault) as emu:
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            with pytest.raises(CommunicationError, match=detail):
                bus.read(1, "present_position")
            with pytest.raises(CommunicationError, match=detail) as exc:
                bus.sync_read([1, 2], "present_current", "present_temperature")
            assert exc.value.servo_id == 1


def test_servo_that_stops_answering():
    with ServoEmulator(baud=FAST, sim=None, publish_state=False, faults="dead=2@0.3s") as emu:
        with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
            assert bus.ping(2) == XM430_MODEL
            time.sleep(0.4)
            with pytest.raises(CommunicationError) as exc:
                bus.sync_read([1, 2], "present_current", "present_temperature")
            assert exc.value.servo_id == 2
            assert bus.ping(1) == XM430_MODEL
            # release still reaches the living servo, and never raises
            bus.write(1, "torque_enable", 1)
            assert bus.torque_off([1, 2]) == [1]
            assert not emu.servo(1).torque_enabled


def test_wrong_baud_gets_no_answer_and_the_probe_finds_the_right_one(emu):
    with ServoBus(emu.path, 57600, latency_ms=LATENCY) as bus:
        with pytest.raises(CommunicationError):
            bus.ping(1)
        assert bus.probe_baud(1) == FAST
        assert bus.baud == 57600


def test_instruction_with_bad_crc_gets_a_crc_error_status(emu):
    with serial.Serial(emu.path, FAST, timeout=0.5) as line:
        pkt = bytearray(protocol.build_packet(1, protocol.READ, bytes([132, 0, 4, 0])))
        pkt[-1] ^= 0xFF
        line.write(bytes(pkt))
        (status,) = protocol.PacketReader().feed(line.read(11))
    assert status.crc_ok and status.instruction == protocol.STATUS and status.error == protocol.ERR_CRC


def test_broadcast_ping_and_bulk_read_through_the_sdk(emu):
    import dynamixel_sdk as sdk

    with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
        found, result = bus._ph.broadcastPing(bus._port)
        assert result == sdk.COMM_SUCCESS and sorted(found) == [1, 2] and found[1][0] == XM430_MODEL
        group = sdk.GroupBulkRead(bus._port, bus._ph)
        group.addParam(1, XM430["present_position"].address, 4)
        group.addParam(2, XM430["present_temperature"].address, 1)
        assert group.txRxPacket() == sdk.COMM_SUCCESS
        assert group.getData(1, XM430["present_position"].address, 4) == round(emu.servo(1).position)
        assert group.getData(2, XM430["present_temperature"].address, 1) == 30


# --- port problems ---------------------------------------------------------------------------------


def test_port_problems_are_one_line_input_errors(tmp_path):
    with pytest.raises(InputError, match="no such device"):
        ServoBus(str(tmp_path / "ttyUSB9")).open()
    plain = tmp_path / "not_a_tty"
    plain.write_text("")
    with pytest.raises(InputError, match="not a serial port"):
        ServoBus(str(plain)).open()
    with pytest.raises(InputError, match="^baud: "):
        ServoBus("/dev/ttyUSB0", 12345)
    with pytest.raises(InputError, match="^port: "):
        ServoBus("")
    denied = open_error("/dev/ttyUSB0", serial.SerialException(errno.EACCES, "could not open port: Permission denied"))
    assert "permission denied" in str(denied) and "dialout" in str(denied)


def test_a_held_port_is_refused_before_a_byte_is_sent(bus, emu, tmp_path):
    link = tmp_path / "ttyT42"
    link.symlink_to(emu.path)
    packets = emu.stats["packets"]
    settings = termios.tcgetattr(bus._port.ser.fd)
    for name in (emu.path, str(link)):  # the device's lock, whatever name reaches it
        with pytest.raises(PortInUse, match=f"in use by this process \\(pid {os.getpid()}\\)") as refused:
            ServoBus(name, 57600, latency_ms=LATENCY).open()
        assert refused.value.pid == os.getpid()
    r = subprocess.run([sys.executable, "-m", "handplan.cli", "hand", "status", "--port", str(link), "--baud",
                        "57600"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    with open(f"/proc/{os.getpid()}/cmdline") as f:
        program = f.read().split("\0")[0]
    assert f"in use by pid {os.getpid()} ({program} " in r.stderr, r.stderr  # its command named
    assert emu.stats["packets"] == packets  # nothing reached the bus
    assert termios.tcgetattr(bus._port.ser.fd) == settings  # nor the line's settings (its speed)
    assert bus.ping(1) == XM430_MODEL
    bus.close()
    with ServoBus(str(link), FAST, latency_ms=LATENCY) as again:  # given back on close
        assert again.ping(1) == XM430_MODEL


def test_emulator_gone_mid_run_is_a_communication_error_not_a_termios_traceback():
    emu = ServoEmulator(baud=FAST, sim=None, publish_state=False).start()
    with ServoBus(emu.path, FAST, latency_ms=LATENCY) as bus:
        assert bus.ping(1) == XM430_MODEL
        emu.close()  # the other end of the line is gone (the emulator was killed)
        for op in (lambda: bus.read(1, "present_position"), lambda: bus.sync_write("goal_position", {1: 2000}),
                   lambda: bus.sync_read([1, 2], "present_current", "present_temperature")):
            with pytest.raises(CommunicationError):
                op()
        assert bus.torque_off([1, 2]) == []  # never raises
