"""The emulator's reset (`collect --real --reset emulator`): ask `handplan hand emulate` on the
hand's port to offer the object again, then wait for the camera to see it."""

from __future__ import annotations

import time
from typing import Callable

from handplan.emulator.state import request_reset, reset_answered
from handplan.errors import InputError
from handplan.hardware.resets import DEFAULT_TIMEOUT_S, ObjectWait, ResetFailed, checked_timeout, wait_until


class EmulatorReset:
    name = "emulator"

    def __init__(self, port: str, timeout_s: float = 20.0):
        self.port = port
        self.timeout_s = float(timeout_s)

    def __call__(self, wait_for_object: ObjectWait, say: Callable[[str], None]) -> None:
        try:
            number = request_reset(self.port)
        except InputError as exc:
            raise ResetFailed(str(exc)) from None
        say("waiting for the emulator to offer the object again")
        end = time.monotonic() + self.timeout_s
        # the emulator's answer first: the object seen right after the release may be the one falling away
        if not wait_until(lambda: reset_answered(self.port) >= number, self.timeout_s, lambda: False, 0.05):
            raise ResetFailed(f"the emulator on {self.port} did not offer the object within {self.timeout_s:g} s")
        if not wait_for_object(max(end - time.monotonic(), 1.0), lambda: False):
            raise ResetFailed(f"the emulator on {self.port} did not offer the object within {self.timeout_s:g} s")


def emulator_resets(port: str) -> dict[str, Callable[[float], EmulatorReset]]:
    """The resets the emulator on `port` offers, for `hardware.resets.parse_reset(named=...)`."""
    return {"emulator": lambda timeout_s: EmulatorReset(port, timeout_s=min(checked_timeout(timeout_s),
                                                                            DEFAULT_TIMEOUT_S))}
