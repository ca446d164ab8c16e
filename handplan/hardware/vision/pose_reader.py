"""A pose source read in its own thread, so the control loop never waits for an image.

A camera delivers frames at its own pace and finding the markers in one
takes tens of milliseconds; done inside the 10 Hz loop, that time is taken
from the servos' tick. `BackgroundPoseSource(tracker)` reads the tracker
continuously in a daemon thread; `read()` returns the newest reading at
once (`wait_s` > 0: waiting that long for one newer than the last it
returned; the control loop does not wait). A reading
keeps its capture `stamp`, so a caller can tell (and flag) a stale one:
`age()` says how old the last returned reading is. An error of the camera
(unplugged, recording ended) is raised by the next `read()`.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from handplan.hardware.vision.pose import PoseReading, PoseSource
from handplan.hardware.safety import uninterrupted


class BackgroundPoseSource:
    """A `PoseSource` over another one, read in a thread (see the module docstring)."""

    def __init__(self, source: PoseSource, wait_s: float = 0.0):
        self.source = source
        self.wait_s = float(wait_s)
        self._cond = threading.Condition()
        self._newest: PoseReading | None = None
        self._count = 0
        self._returned = 0
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._source_lock = threading.Lock()
        self._reset_wanted = threading.Event()  # the tracker's history to forget before its next frame
        self.last: PoseReading | None = None
        self._thread = threading.Thread(target=self._run, name="handplan-pose-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with self._source_lock:
                    if self._reset_wanted.is_set() and hasattr(self.source, "reset"):
                        self._reset_wanted.clear()
                        self.source.reset()
                    reading = self.source.read()
            except BaseException as exc:  # handed to the control loop's next read()
                with self._cond:
                    self._error = exc
                    self._cond.notify_all()
                return
            with self._cond:
                self._newest = reading
                self._count += 1
                self._cond.notify_all()
            if getattr(self.source, "exhausted", False):
                return

    def read(self) -> PoseReading:
        with self._cond:
            self._cond.wait_for(lambda: self._count > self._returned or self._error is not None, self.wait_s)
            if self._error is not None:
                raise self._error
            if self._newest is None:
                self._cond.wait_for(lambda: self._newest is not None or self._error is not None, 1.0)
                if self._error is not None:
                    raise self._error
            self._returned = self._count
            reading = self._newest
        if reading is None:
            width = getattr(self.source, "width", 11)  # x, y, angle and the finger markers
            reading = PoseReading(np.full(width, np.nan), False, "no frame from the camera yet", time.monotonic(),
                                  np.zeros((width - 3) // 2, dtype=bool))
        self.last = reading
        return reading

    @property
    def width(self) -> int:
        return getattr(self.source, "width", 11)

    def age(self, now: float | None = None) -> float:
        """Seconds since the capture of the reading `read()` last returned (inf before any)."""
        if self.last is None or not self.last.stamp:
            return float("inf")
        return (time.monotonic() if now is None else now) - self.last.stamp

    def reset(self) -> None:
        """Forget the tracker's jump history (between grasps), before its next frame. Returns at once: the
        reader thread does it, so a caller driving servos (their watchdogs armed) never waits for a frame."""
        if hasattr(self.source, "reset"):
            self._reset_wanted.set()

    def close(self) -> None:
        """Stop the reader thread (waiting for its frame) and close the source, whatever signals arrive
        meanwhile: a reader left running into interpreter exit can abort it."""
        uninterrupted(self._close)

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.source.close()
