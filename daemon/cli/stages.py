"""A slicing's progress at the command line (``slicerd slice``, ``optimize``, ``compare``).

:class:`StageDisplay` takes the pipeline's reports (:class:`gcode.progress.StageProgress`)
and shows them on stdout, where ``slicerd print`` shows a print's: on a terminal
one live bar per stage (tqdm), each left on its own line when the next stage
starts, with the run's ETA; elsewhere (a pipe, a file, a CI log) one line per
stage; with ``--quiet`` or ``--json`` nothing (:func:`stage_display` decides).
Errors and warnings stay on stderr, one line each, as before.
"""

from __future__ import annotations

import shutil
import sys

from daemon.progress import duration
from gcode.progress import StageProgress

# a bar's line: the stage (padded to the longest name), its layers done, its own time and
# the run's time left
_BAR = "{desc}{percentage:3.0f} %|{bar}| {elapsed}{postfix}"
_NO_FRACTION = "{desc}{elapsed}{postfix}"


class StageDisplay:
    """``display(report)`` for each report; :meth:`close` after the last one.
    ``prefix``: put before each stage's name (``slicerd compare``'s model)."""

    def __init__(self, out=None, live: bool | None = None, prefix: str = ""):
        self.out = out if out is not None else sys.stdout
        self.live = self.out.isatty() if live is None else live
        self.prefix = prefix
        self._stage: str | None = None
        self._bar = None

    def __call__(self, report: StageProgress) -> None:
        if not self.live:
            if report.stage != self._stage:
                self._stage = report.stage
                print(f"stage: {self.prefix}{report.stage}", file=self.out, flush=True)
            return
        if report.stage != self._stage:
            self._close_bar()
            self._stage = report.stage
            self._bar = self._new_bar(report)
        bar = self._bar
        if report.fraction is not None:
            bar.n = round(100 * report.fraction, 1)
        left = f"{duration(report.eta_s)} left" if report.eta_s is not None else ""
        bar.set_postfix_str(left, refresh=False)
        bar.refresh()

    def _new_bar(self, report: StageProgress):
        from tqdm import tqdm       # only on a terminal

        known = report.fraction is not None
        # a terminal that tells no size (a bare pty) is taken as 80 x 24 (tqdm would
        # take it as 0 rows and draw nothing)
        size = shutil.get_terminal_size((80, 24))
        return tqdm(total=100 if known else None, desc=f"{self.prefix}{report.stage:<11}",
                    file=self.out, leave=True, ncols=size.columns, nrows=size.lines,
                    mininterval=0,
                    bar_format=_BAR if known else _NO_FRACTION)

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self) -> None:
        self._close_bar()


def stage_display(args, out=None, prefix: str = "") -> StageDisplay | None:
    """The display a command's options ask for: None with ``--quiet`` or ``--json``."""
    if getattr(args, "quiet", False) or getattr(args, "json", False):
        return None
    return StageDisplay(out, prefix=prefix)


def add_quiet(p) -> None:
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress lines (a terminal shows a live bar per stage, "
                        "elsewhere one line per stage)")
