"""Progress bars on stderr (tqdm), quiet when stderr is not a terminal unless asked."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm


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


def progress_bar(total: int | None = None, desc: str = "", unit: str = "it") -> _Bar:
    disable = not sys.stderr.isatty() and not os.environ.get("HANDPLAN_PROGRESS")
    return _Bar(total=total, desc=desc, unit=unit, unit_scale=True, file=sys.stderr, disable=disable,
                dynamic_ncols=True, smoothing=0.1)
