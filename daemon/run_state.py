"""What the run loop's threads share: the stop flags and the one condition that wakes them.

The slicer and every printer thread wait on :attr:`RunState.cv` (a second at
most) for work; whatever may give them some (a job queued or made ready, a
queue move, a pause lifted, a bed cleared, a stop) calls :meth:`RunState.wake`.
"""

from __future__ import annotations

import threading


class RunState:
    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.stopping = threading.Event()       # no new files, prints or slicing
        self.stop_prints = threading.Event()    # the current prints are stopped too

    def wake(self) -> None:
        """Every waiting thread looks for work again."""
        with self.cv:
            self.cv.notify_all()
