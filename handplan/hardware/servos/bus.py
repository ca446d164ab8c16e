"""The servo bus: Dynamixel Protocol 2.0 over a serial port, through dynamixel-sdk.

`ServoBus` opens a port at a baud rate and offers register reads and writes
by name (the XM430 control table in `control_table`), a sync read of one
register block from several servos in one instruction, and a sync write of
one register to several servos in one packet (no reply): the two operations
of a control tick.

Two kinds of failure stay apart, as they mean different things at the bench:

- `CommunicationError`: no status packet came back, or it was corrupt, after
  `retries` repeats of the instruction. The bus (cable, power, id, baud) is
  the problem.
- `ServoFault`: the servo answered and reports an error: an instruction error
  in the status packet (e.g. writing EEPROM while torque is on), or the alert
  bit with its Hardware Error Status (overheating, overload, ...).

Port problems (missing, permission denied, not a serial device, a baud the
servos cannot use, a port another live process holds: `PortInUse`, naming
it) are `InputError`s raised by `open()` before a byte is sent;
a port that fails later (unplugged, the emulator's pty closed: OSError or
termios.error) is a `CommunicationError` ("port failed").

Answers are matched, not assumed: a status packet counts only with the id and
the length the instruction asked for, a missing one is waited for a latency
period longer before the instruction is repeated, and a repeated sync read
asks only the servos whose answer is still missing.

    with ServoBus("/dev/ttyUSB0", 57600) as bus:
        bus.ping(1)                                       # model number
        bus.write(1, "torque_enable", 1)
        bus.sync_write("goal_position", {1: 2048, 2: 2100})
        rows = bus.sync_read([1, 2], "present_current", "present_temperature")
        rows[1]["present_position"], rows[2]["present_current"]
"""

from __future__ import annotations

import errno
import math
import os
import termios
import threading
import time

from handplan.errors import DependencyNotInstalled, HandplanError, InputError
from handplan.hardware.servos import protocol
from handplan.hardware.servos.control_table import XM430, Register, block, hardware_error_names, unpack
from handplan.hardware.servos.port_lock import PortInUse, PortLock

#: baud rates both the servos and the SDK's port handler support
SUPPORTED_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
#: the order to try baud rates in when no servo answers at the requested one
PROBE_ORDER = (57600, 1_000_000, 115200, 2_000_000, 3_000_000, 4_000_000, 9600)
DEFAULT_RETRIES = 2
#: ms the port's receive path may add (the FTDI latency timer of a USB2Dynamixel/U2D2)
DEFAULT_LATENCY_MS = 16.0
#: what a serial port raises when it fails under us (pyserial's SerialException is an OSError;
#: a pty whose other end closed fails tcflush with termios.error, which is not)
PORT_ERRORS = (OSError, termios.error)


class CommunicationError(HandplanError):
    """No (valid) answer from a servo after the allowed retries."""

    def __init__(self, port: str, servo_id: int | None, operation: str, detail: str, attempts: int):
        self.port, self.servo_id, self.operation, self.detail, self.attempts = (
            port, servo_id, operation, detail, attempts)
        who = f"servo {servo_id}" if servo_id is not None else "the bus"
        super().__init__(f"{port}: {who}: {operation}: {detail} ({attempts} tries)")


class ServoFault(HandplanError):
    """The servo answered with an error: an instruction error or a hardware error (alert)."""

    def __init__(self, servo_id: int, operation: str, error: int, hardware_status: int | None = None):
        self.servo_id, self.operation, self.error, self.hardware_status = servo_id, operation, error, hardware_status
        if hardware_status:
            what = "hardware error: " + ", ".join(hardware_error_names(hardware_status) or [f"0x{hardware_status:02x}"])
        else:
            what = protocol.ERROR_NAMES.get(error & 0x7F, f"error 0x{error:02x}")
        super().__init__(f"servo {servo_id}: {operation}: {what}")

    @property
    def hardware_errors(self) -> list[str]:
        return hardware_error_names(self.hardware_status or 0)


def _sdk():
    try:
        import dynamixel_sdk
    except ImportError:  # pragma: no cover - a declared dependency
        raise DependencyNotInstalled("the servo bus needs dynamixel-sdk: pip install dynamixel-sdk") from None
    return dynamixel_sdk


def _make_port(name: str, latency_ms: float):
    sdk = _sdk()

    class _Port(sdk.PortHandler):
        """The SDK's port with a configurable receive latency and blocking (not spinning) reads."""

        def setPacketTimeout(self, packet_length):  # noqa: N802 - SDK API
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * latency_ms + 2.0

        def setupPort(self, cflag_baud):  # noqa: N802 - SDK API
            ok = super().setupPort(cflag_baud)
            # the SDK polls reads in a loop; a short blocking read keeps that loop off the CPU
            self.ser.timeout = 0.001
            return ok

    return _Port(name)


def open_error(port: str, exc: BaseException) -> InputError:
    """The one-line `InputError` for a port that cannot be opened."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code == errno.ENOENT or "No such file" in text:
        return InputError("port", None, f"{port}: no such device (is the adapter plugged in?)")
    if code == errno.EACCES or "Permission denied" in text:
        return InputError("port", None, f"{port}: permission denied (add your user to the 'dialout' group)")
    if code == errno.EBUSY or "busy" in text.lower():
        return InputError("port", None, f"{port}: device busy (another program holds it)")
    if code == errno.EISDIR or "Inappropriate ioctl" in text or "Is a directory" in text:
        return InputError("port", None, f"{port}: not a serial port")
    return InputError("port", None, f"{port}: cannot open: {text}")


def check_baud(baud) -> int:
    try:
        b = int(baud)
    except (TypeError, ValueError):
        raise InputError("baud", None, f"expected a number, got {baud!r}") from None
    if b not in SUPPORTED_BAUDS:
        raise InputError("baud", None, f"{b} is not a Dynamixel baud rate; expected one of "
                                         + ", ".join(str(x) for x in SUPPORTED_BAUDS))
    return b


class ServoBus:
    """A Protocol 2.0 bus on one serial port. Thread-safe: one transaction at a time.

    The port is the bus's alone while it is open (`PortLock`): a second `open()`
    of the same device, from any process, raises `PortInUse`.
    """

    def __init__(self, port: str, baud: int = 57600, *, retries: int = DEFAULT_RETRIES,
                 latency_ms: float = DEFAULT_LATENCY_MS, table: dict[str, Register] = XM430):
        if not port:
            raise InputError("port", None, "no serial port given (e.g. /dev/ttyUSB0)")
        self.port_name = str(port)
        self.baud = check_baud(baud)
        if retries < 0:
            raise InputError("retries", None, "must be >= 0")
        self.retries = int(retries)
        self.latency_ms = float(latency_ms)
        self.table = table
        self.lock = threading.RLock()
        #: transactions run, attempts repeated after a lost or corrupt answer, transactions given up
        self.stats = {"transactions": 0, "retries": 0, "failures": 0}
        self._port = None
        self._ph = None
        self._lock: PortLock | None = None
        self._last_sent: float | None = None
        self._longest_silence = 0.0

    # --- port ---------------------------------------------------------------

    def open(self) -> "ServoBus":
        sdk = _sdk()
        if not os.path.exists(self.port_name):
            raise open_error(self.port_name, FileNotFoundError(errno.ENOENT, "No such file"))
        lock = PortLock(self.port_name)
        try:
            lock.acquire()  # before the port is opened: its settings (the line speed) are the holder's
        except OSError as exc:
            raise open_error(self.port_name, exc) from None
        port = _make_port(self.port_name, self.latency_ms)
        port.baudrate = self.baud
        try:
            port.openPort()
        except Exception as exc:  # serial.SerialException, OSError
            lock.release()
            raise open_error(self.port_name, exc) from None
        self._port, self._ph, self._lock = port, sdk.PacketHandler(2.0), lock
        return self

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def close(self) -> None:
        with self.lock:
            if self._port is not None:
                try:
                    self._port.closePort()
                except PORT_ERRORS:
                    pass  # the device is gone already
                finally:
                    self._port = None
                    self._lock.release()

    def set_baud(self, baud: int) -> None:
        with self.lock:
            self.baud = check_baud(baud)
            if self._port is not None:
                self._port.setBaudRate(self.baud)

    def recover(self) -> None:
        """Make the port usable after an interrupted transaction (the SDK's busy flag, stale bytes)."""
        if self._port is not None:
            self._port.is_using = False
            try:
                self._port.clearPort()
            except PORT_ERRORS:
                pass

    def __enter__(self) -> "ServoBus":
        if not self.is_open:
            self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- transactions ---------------------------------------------------------

    def longest_silence(self, reset: bool = False) -> float:
        """The longest time (s) between two instructions sent on this bus, or from the last one until
        now, since the last reset (infinite before the first). What a servo's Bus Watchdog measures."""
        with self.lock:
            if self._last_sent is None:
                return math.inf
            longest = max(self._longest_silence, time.monotonic() - self._last_sent)
            if reset:
                self._longest_silence = 0.0
            return longest

    def _sent(self) -> None:
        now = time.monotonic()
        if self._last_sent is not None:
            self._longest_silence = max(self._longest_silence, now - self._last_sent)
        self._last_sent = now

    def _transact(self, operation: str, servo_id: int | None, wanted, send):
        """Send an instruction and collect one status packet from each servo in `wanted`.

        `wanted`: {servo id: parameter bytes its status carries}; `send(ids)` transmits the
        instruction for those ids. A status packet counts only when its id is wanted and its
        length is the one asked for: an answer of another shape (a late answer to an earlier,
        different instruction) is discarded, never taken for this one's. A missing answer is
        listened for one latency period longer (a late answer is still a good one); then the
        instruction is repeated for the servos still missing only (one reply lost in a sync
        read costs one repeat for that servo, not the whole exchange). Returns
        {id: (error byte, data)}.
        """
        sdk = _sdk()
        with self.lock:
            if self._port is None:
                raise CommunicationError(self.port_name, servo_id, operation, "port not open", 0)
            self.stats["transactions"] += 1
            got: dict[int, tuple[int, list[int]]] = {}
            result, who = sdk.COMM_TX_FAIL, servo_id
            for attempt in range(1 + self.retries):
                missing = [i for i in wanted if i not in got]
                if attempt:
                    self.stats["retries"] += 1
                try:
                    result = send(missing)
                    if result == sdk.COMM_PORT_BUSY:
                        self._port.is_using = False  # left set by an interrupted transaction
                        result = send(missing)
                    self._sent()
                    if result == sdk.COMM_SUCCESS:
                        result = self._receive({i: wanted[i] for i in missing}, got)
                        if len(got) < len(wanted):
                            # late, not lost? listen a while longer before asking again
                            self._port.setPacketTimeoutMillis(self.latency_ms + 2.0)
                            late = self._receive({i: wanted[i] for i in wanted if i not in got}, got)
                            result = result if late == sdk.COMM_RX_TIMEOUT else late
                except PORT_ERRORS as exc:
                    self._port.is_using = False
                    raise CommunicationError(self.port_name, servo_id, operation, f"port failed: {exc}",
                                             attempt + 1) from None
                if len(got) == len(wanted):
                    return got
                who = next(i for i in wanted if i not in got) if servo_id is None else servo_id
            self.stats["failures"] += 1
            raise CommunicationError(self.port_name, who, operation, _describe(result), 1 + self.retries)

    def _receive(self, wanted: dict[int, int], got: dict) -> int:
        """Read status packets until every id in `wanted` has answered or the packet timer runs out."""
        sdk = _sdk()
        result = sdk.COMM_RX_TIMEOUT
        graces = len(wanted)
        while any(i not in got for i in wanted):
            packet, rx = self._ph.rxPacket(self._port, False)
            if rx != sdk.COMM_SUCCESS:
                if rx == sdk.COMM_RX_CORRUPT and not self._port.isPacketTimeout():
                    result = rx  # a corrupt packet with time left: the next servo's may follow
                    continue
                if graces and self._port.ser.in_waiting:
                    # the answer came while this process was not running (a loaded machine): the SDK
                    # looks at the clock before it looks at the port again; read what is there
                    graces -= 1
                    self._port.setPacketTimeoutMillis(2.0)
                    continue
                return rx if result == sdk.COMM_RX_TIMEOUT else result
            sid = packet[protocol.ID_INDEX]
            n_params = (packet[5] | packet[6] << 8) - 4  # length counts instruction, error and CRC
            if sid in wanted and sid not in got and n_params == wanted[sid]:
                data = protocol.ERROR_INDEX + 1
                got[sid] = (packet[protocol.ERROR_INDEX], packet[data:data + n_params])
        return sdk.COMM_SUCCESS

    def _check(self, servo_id: int, operation: str, error: int, check_alert: bool) -> None:
        if error & 0x7F:
            # a refused instruction from a servo in hardware error: the hardware error is the news
            hw = self.hardware_status(servo_id) if error & protocol.ERR_ALERT else None
            raise ServoFault(servo_id, operation, error & 0x7F, hw or None)
        if error & protocol.ERR_ALERT and check_alert:
            raise ServoFault(servo_id, operation, error, self.hardware_status(servo_id) or None)

    def ping(self, servo_id: int) -> int:
        """The servo's model number (CommunicationError when it does not answer)."""
        data = self._bare("ping", protocol.PING, servo_id, reply_length=3, timeout=14)
        return data[0] | data[1] << 8

    def _bare(self, operation: str, instruction: int, servo_id: int, reply_length: int, timeout: int):
        """Send `instruction` with no parameters to one servo; its reply's data, its status checked
        (a hardware error alert is not a refusal here)."""
        def send(_):
            packet = [0] * 10
            packet[protocol.ID_INDEX], packet[5], packet[6], packet[7] = servo_id, 3, 0, instruction
            result = self._ph.txPacket(self._port, packet)
            self._port.setPacketTimeout(timeout)
            return result

        error, data = self._transact(operation, servo_id, {servo_id: reply_length}, send)[servo_id]
        self._check(servo_id, operation, error, check_alert=False)
        return data

    def read(self, servo_id: int, name: str, *, check_alert: bool = True) -> int:
        return self.read_block(servo_id, name, name, check_alert=check_alert)[name]

    def read_block(self, servo_id: int, first: str, last: str, *, check_alert: bool = True) -> dict[str, int]:
        """Registers `first` through `last` of one servo, in one read instruction."""
        addr, length = block(first, last, self.table)
        op = f"read {first}" if first == last else f"read {first}..{last}"
        error, data = self._transact(op, servo_id, {servo_id: length},
                                     lambda _: self._ph.readTx(self._port, servo_id, addr, length))[servo_id]
        self._check(servo_id, op, error, check_alert)
        return unpack(data, addr, self._names(addr, length), self.table)

    def write(self, servo_id: int, name: str, value: int, *, check_alert: bool = False) -> None:
        """Write one register and wait for the servo's status (ServoFault if it refuses)."""
        r = self.table[name]
        raw = list(r.encode(value).to_bytes(r.size, "little"))
        op = f"write {name}={value}"

        def send(_):
            result = self._ph.writeTxOnly(self._port, servo_id, r.address, r.size, raw)
            self._port.setPacketTimeout(11)
            return result

        error, _ = self._transact(op, servo_id, {servo_id: 0}, send)[servo_id]
        self._check(servo_id, op, error, check_alert)

    def sync_read(self, ids, first: str, last: str, *, check_alert: bool = True) -> dict[int, dict[str, int]]:
        """Registers `first`..`last` of every servo in `ids`, in one sync read instruction."""
        ids = [int(i) for i in ids]
        addr, length = block(first, last, self.table)
        names = self._names(addr, length)
        op = f"sync read {first}..{last}"

        def send(missing):
            return self._ph.syncReadTx(self._port, addr, length, missing, len(missing), False)

        replies = self._transact(op, None, {i: length for i in ids}, send)
        out = {}
        for i in ids:
            error, data = replies[i]
            self._check(i, op, error, check_alert)
            out[i] = unpack(data, addr, names, self.table)
            out[i]["_error"] = error
        return out

    def sync_write(self, name: str, values: dict[int, int]) -> None:
        """Write register `name` on several servos in one packet (servos send no status)."""
        sdk = _sdk()
        r = self.table[name]
        with self.lock:
            if self._port is None:
                raise CommunicationError(self.port_name, None, f"sync write {name}", "port not open", 0)
            group = sdk.GroupSyncWrite(self._port, self._ph, r.address, r.size)
            for i, v in values.items():
                group.addParam(int(i), list(r.encode(v).to_bytes(r.size, "little")))
            try:
                result = group.txPacket()
                if result == sdk.COMM_PORT_BUSY:
                    self._port.is_using = False
                    result = group.txPacket()
                self._sent()
            except PORT_ERRORS as exc:
                self._port.is_using = False
                raise CommunicationError(self.port_name, None, f"sync write {name}", f"port failed: {exc}", 1) from None
            if result != sdk.COMM_SUCCESS:
                raise CommunicationError(self.port_name, None, f"sync write {name}", _describe(result), 2)

    def hardware_status(self, servo_id: int) -> int:
        return self.read(servo_id, "hardware_error_status", check_alert=False)

    def reboot(self, servo_id: int) -> None:
        """Reboot a servo (clears a hardware error; torque comes back off)."""
        self._bare("reboot", protocol.REBOOT, servo_id, reply_length=0, timeout=11)

    def torque_off(self, ids) -> list[int]:
        """Release torque on `ids` whatever state the bus is in; never raises.

        A broadcast sync write first (one packet, no reply needed, reaches servos
        whose replies are lost), then a confirmed write to each servo. Returns
        the ids whose release was confirmed.
        """
        ids = [int(i) for i in ids]
        confirmed = []
        with self.lock:
            if self._port is None:
                return confirmed
            self.recover()
            for _ in range(2):
                try:
                    self.sync_write("torque_enable", {i: 0 for i in ids})
                except Exception:
                    pass
            for i in ids:
                try:
                    self.write(i, "torque_enable", 0)
                    confirmed.append(i)
                except Exception:
                    pass
        return confirmed

    def probe_baud(self, servo_id: int, bauds=PROBE_ORDER) -> int | None:
        """The first baud rate (other than the current one) at which `servo_id` answers a ping."""
        original = self.baud
        found = None
        saved = self.retries
        self.retries = 0
        try:
            for b in bauds:
                if b == original:
                    continue
                self.set_baud(b)
                try:
                    self.ping(servo_id)
                    found = b
                    break
                except HandplanError:
                    continue
        finally:
            self.retries = saved
            self.set_baud(original)
        return found

    def _names(self, addr: int, length: int) -> list[str]:
        return [r.name for r in self.table.values() if addr <= r.address and r.address + r.size <= addr + length]


def _describe(result: int) -> str:
    sdk = _sdk()
    return {
        sdk.COMM_RX_TIMEOUT: "no answer",
        sdk.COMM_RX_CORRUPT: "corrupt answer (bad CRC or truncated)",
        sdk.COMM_TX_FAIL: "could not send (port closed or unplugged?)",
        sdk.COMM_PORT_BUSY: "port busy",
        sdk.COMM_TX_ERROR: "instruction too long",
        sdk.COMM_NOT_AVAILABLE: "not available",
    }.get(result, f"communication result {result}")


__all__ = ["ServoBus", "CommunicationError", "ServoFault", "PortInUse", "SUPPORTED_BAUDS", "PORT_ERRORS",
           "check_baud", "open_error"]
