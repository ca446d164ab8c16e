"""Progress on stderr: a bar (tqdm) on a terminal, plain lines elsewhere (a log, a CI job, a file).

Off a terminal a bar would be a stream of carriage returns, and none at all
leaves a log silent for the length of the work; instead the bar writes a line
like `compare: 5/18 runs (28%), 1m10s elapsed, about 3m left` each time
another tenth of the work is done, at least every `LOG_EVERY_S` seconds while
it goes on, and a last one when it ends. HANDPLAN_PROGRESS=1 draws the bar
even off a terminal; HANDPLAN_PROGRESS=0 writes nothing.
"""

from __future__ import annotations

import os
import sys
import time

from tqdm import tqdm

#: the longest a log goes without a progress line while the work goes on (s)
LOG_EVERY_S = 30.0


class _Bar(tqdm):
    def update_to(self, done: int, total: int | None = None) -> None:
        """Set the absolute position (callers report totals, not increments)."""
        if total is not None:
            self.total = total
        self.update(done - self.n)

    def stage(self, desc: str, unit: str):
        """An `update_to` for one stage of a longer task: the first report turns the bar to this stage
        (its name, unit and total), so one bar shows, say, a collection and then a training."""
        def report(done: int, total: int | None = None) -> None:
            if self.disable:  # a bar that is not shown has no stage to turn to
                return
            if self.unit != unit or self.desc.rstrip(": ") != desc:
                self.set_description(desc, refresh=False)
                self.unit = unit
                self.reset(total)
            self.update_to(done, total)
        return report

    def finish(self, note: str | None = None) -> None:
        """End the bar where the work really ended (an early stop before its total), saying why."""
        self.total = self.n
        if note:
            self.set_postfix_str(note, refresh=False)
        self.refresh()


class LogProgress:
    """The bar's calls (`update`, `update_to`, `set_postfix_str`, `finish`, `write`), written as log lines."""

    def __init__(self, total: float | None = None, desc: str = "", unit: str = "it", file=None,
                 every_s: float = LOG_EVERY_S):
        self.total, self.desc, self.unit = total, desc, unit
        self.n = 0
        self.postfix = ""
        self._file = file if file is not None else sys.stderr
        self._every = every_s
        self._t0 = self._last = time.monotonic()
        self._tenths = 0  # tenths of the total already reported
        self._lines = 0
        self._shown = None  # (count, postfix) of the last line
        self._closed = False
        self._finished = False

    def __enter__(self) -> "LogProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        self.n += n
        self._maybe_line()

    def update_to(self, done: float, total: float | None = None) -> None:
        if total is not None:
            self.total = total
        self.n = done
        self._maybe_line()

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)
        if refresh:
            self._maybe_line()

    def refresh(self) -> None:
        pass

    def stage(self, desc: str, unit: str):
        """`_Bar.stage`: the first report of a stage renames the task and restarts its count."""
        def report(done: float, total: float | None = None) -> None:
            if self.unit != unit or self.desc != desc:
                self.desc, self.unit, self.n, self._tenths = desc, unit, 0, 0
            self.update_to(done, total)
        return report

    def finish(self, note: str | None = None) -> None:
        self._finished = True  # where the work ended: no time left to foretell
        if note:
            self.postfix = note

    def write(self, s: str, file=None) -> None:
        print(s, file=file or self._file, flush=True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # a last line for work that was long enough to report on, unless the last one said it all
        if (self._lines or time.monotonic() - self._t0 >= self._every) and self._shown != (self.n, self.postfix):
            self._line()

    def _maybe_line(self) -> None:
        now = time.monotonic()
        tenths = int(10 * self.n / self.total) if self.total else 0
        if tenths > self._tenths or now - self._last >= self._every:
            self._tenths = max(tenths, self._tenths)
            self._line()

    def _line(self) -> None:
        elapsed = time.monotonic() - self._t0
        self._last = time.monotonic()
        self._lines += 1
        self._shown = (self.n, self.postfix)
        done = _count(self.n)
        # plural the unit when it is a word (runs, epochs; not tr, s)
        unit = self.unit + "s" if len(self.unit) > 2 and not self.unit.endswith("s") and (self.total or self.n) != 1 else self.unit
        if self.total:
            text = f"{done}/{_count(self.total)} {unit} ({100 * self.n / self.total:.0f}%), " \
                   f"{_clock(elapsed)} elapsed"
            if 0 < self.n < self.total and not self._finished:
                text += f", about {_clock(elapsed * (self.total - self.n) / self.n)} left"
        else:
            text = f"{done} {unit}, {_clock(elapsed)} elapsed"
        if self.postfix:
            text += f" [{self.postfix}]"
        try:
            print(f"{self.desc}: {text}" if self.desc else text, file=self._file, flush=True)
        except (OSError, ValueError):  # stderr went away (a hang-up): the work goes on
            pass


def _count(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) and not float(v).is_integer() else f"{int(v)}"


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def progress_bar(total: int | None = None, desc: str = "", unit: str = "it"):
    """A progress bar on a terminal (or with HANDPLAN_PROGRESS=1), log lines elsewhere (`LogProgress`)."""
    asked = os.environ.get("HANDPLAN_PROGRESS", "")
    if asked == "0":
        return _Bar(total=total, desc=desc, unit=unit, disable=True)
    if not sys.stderr.isatty() and not asked:
        return LogProgress(total=total, desc=desc, unit=unit)
    return _Bar(total=total, desc=desc, unit=unit, unit_scale=True, file=sys.stderr,
                dynamic_ncols=True, smoothing=0.1)
