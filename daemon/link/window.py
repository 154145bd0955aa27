"""The host's flow-control window: an explicit state machine, no I/O, no clock.

:class:`daemon.link.host.PrintHost` owns the port and the read loop; it asks the
window what may be sent next, tells it what it wrote, and hands it every ``ok``
and ``Resend:``. Everything here can be driven by a test line by line.

State
-----
- ``inflight``: a FIFO of :class:`Entry` (number, bytes, kind) sent and not yet
  answered. Each ``ok`` answers the oldest entry; with ADVANCED_OK the ``N`` of
  ``ok N<n>`` answers every entry up to line ``n`` (a lost ``ok`` heals). An
  ``ok T:...`` answers the oldest M105 probe and everything sent before it.
- ``cursor``: the next job line to send (line ``n`` is ``commands[n-1]``, so
  the job is the resend history). ``Resend: n`` moves it back to ``n``; repeats
  of a request caused by lines already on the wire when it came are recognised
  (the answers still due from before the rewind are counted) and ignored.
- Room: ping-pong sends when no job line is in flight; window mode while the
  bytes in flight fit ``rx_buffer_size`` minus :data:`PROBE_RESERVE`.
- The end: the job's lines are followed by one numbered no-op,
  :data:`END_NOOP` (M105, line ``job_total + 1``), so the last line the
  printer is sent is never a job line. ``doubt``: an ``ok`` may have been
  lost; the end is then proven by sending the no-op once more: a firmware that
  checks line numbers answers ``Resend: total+1`` (it has every line), one
  that skips them (Klipper) runs M105 again, harmlessly, and its ``ok T:``
  answers. No job line is ever sent twice on purpose.

The firmware's particulars are the window's parameters (RX buffer size,
ADVANCED_OK, the commands that block), so another firmware dialect is other
arguments, not another window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

PROBE_BYTES = len("M105\n")
PROBE_RESERVE = 2 * PROBE_BYTES   # RX bytes kept free of job lines so a probe always fits
BLOCKING_CODES = frozenset({"M109", "M190", "M191", "G28", "G29", "G4", "M400", "M303",
                            "M600", "G30", "G33", "G34", "M0", "M1", "M116"})
JOB, PROBE, SYNC = "job", "probe", "sync"
END_NOOP = "M105"          # the job's last numbered line: its answer is recognisable
# What :meth:`Window.finish_step` answers.
SENDING, FINISHED, SYNC_DUE = "sending", "finished", "sync-due"


class WindowError(Exception):
    """The printer asked for something the job cannot give (one line)."""


@dataclass
class Entry:
    kind: str
    number: int | None
    nbytes: int
    blocking: bool = False
    is_m105: bool = False


def line_bytes(number: int, command: str) -> int:
    """Bytes of ``N<number> <command>*<xor>\\n`` with a checksum of up to 3 digits
    (the window's estimate before a line is formatted)."""
    return len(command) + len(str(number)) + 7


class Window:
    def __init__(self, commands: list[str], *, ping_pong: bool = False,
                 rx_buffer_size: int = 128, advanced_ok: bool = False,
                 sync_probe_lines: int = 0, max_resend_repeats: int = 10,
                 blocking_codes: frozenset[str] = BLOCKING_CODES) -> None:
        self.job_total = len(commands)
        # The resend history: the job, then the end's no-op (none for an empty job).
        self.commands = list(commands) + [END_NOOP] if commands else []
        self.total = len(self.commands)
        self.ping_pong = ping_pong
        self.rx_buffer_size = rx_buffer_size
        self.advanced_ok = advanced_ok
        self.sync_probe_lines = sync_probe_lines
        self.max_resend_repeats = max_resend_repeats
        self.blocking_codes = blocking_codes
        self.cursor = 1
        self.highest_sent = 0
        self.inflight: deque[Entry] = deque()
        self.inflight_bytes = 0
        self.inflight_job = 0
        self.blocking = 0
        self.probes_out = 0
        self.since_probe = 0
        self.confirmed = 0
        self.rewind_n: int | None = None
        self.stale_due = 0
        self.oks_since_rewind = 0
        self.repeat_n: int | None = None
        self.repeat_count = 0
        self.doubt = False
        self.all_accepted = False
        self.resends = 0

    # ------------------------------------------------------------- sending
    def has_room(self, nbytes: int) -> bool:
        if self.ping_pong:
            return self.inflight_job == 0
        # Every unanswered byte may still sit in the printer's RX buffer: a line
        # leaves it when the firmware reads it, which it does not do while a
        # command blocks (M109, a full planner), and the ok only comes later.
        limit = self.rx_buffer_size - PROBE_RESERVE
        return not self.inflight or self.inflight_bytes + nbytes <= limit

    def next_number(self) -> int | None:
        """The job line that may be sent now; None when all are sent or there is no room."""
        if self.cursor > self.total:
            return None
        number = self.cursor
        return number if self.has_room(line_bytes(number, self.commands[number - 1])) else None

    def sent(self, number: int, nbytes: int, kind: str = JOB) -> None:
        """Job line ``number`` was written (``nbytes`` on the wire); the cursor stays."""
        code = self.commands[number - 1].split(None, 1)[0].upper()
        if kind == SYNC:
            self.doubt = False
        self._enqueue(Entry(kind, number, nbytes, code in self.blocking_codes, code == "M105"))
        self.highest_sent = max(self.highest_sent, number)

    def sent_next(self, nbytes: int) -> bool:
        """The cursor's line was written; True when a sync probe is due now
        (window mode without ADVANCED_OK, every ``sync_probe_lines`` lines)."""
        self.sent(self.cursor, nbytes)
        self.cursor += 1
        self.since_probe += 1
        return (not self.ping_pong and not self.advanced_ok and self.sync_probe_lines > 0
                and self.since_probe >= self.sync_probe_lines and not self.probes_out)

    def probe_sent(self, nbytes: int) -> None:
        """An unnumbered M105 was written; its ``ok T:...`` is recognisable."""
        self.since_probe = 0
        self._enqueue(Entry(PROBE, None, nbytes, is_m105=True))
        self.probes_out += 1

    def probe_fits(self) -> bool:
        """A probe for a lost ok may go now (nothing blocks, it fits the RX buffer)."""
        return (not self.blocking and self.probes_out < 2 and
                self.inflight_bytes + PROBE_BYTES <= self.rx_buffer_size)

    def finish_step(self) -> str:
        """:data:`FINISHED`: all lines sent and answered, or proven by the printer;
        :data:`SYNC_DUE`: in doubt, send the end's no-op once more (:meth:`sent`
        with :data:`SYNC`) and ask again; :data:`SENDING`: not yet.

        ``Resend: total+1`` means the printer's last line is the no-op: it has
        every line, whatever became of the oks; so does an ``ok T:`` answering
        the repeated no-op (a firmware that does not check line numbers).
        """
        if self.cursor <= self.total:
            return SENDING
        if self.all_accepted:
            return FINISHED
        if any(e.kind != PROBE for e in self.inflight):
            return SENDING
        if self.inflight:
            self.doubt = True          # probes whose answers went to other entries
        return SYNC_DUE if self.doubt else FINISHED

    def _enqueue(self, entry: Entry) -> None:
        self.inflight.append(entry)
        self.inflight_bytes += entry.nbytes
        if entry.kind == JOB:
            self.inflight_job += 1
        if entry.blocking:
            self.blocking += 1

    # ----------------------------------------------------------- receiving
    def _pop(self) -> Entry:
        entry = self.inflight.popleft()
        self.inflight_bytes -= entry.nbytes
        if entry.kind == JOB:
            self.inflight_job -= 1
            self.confirmed = max(self.confirmed,
                                 min(entry.number, self.cursor - 1, self.job_total))
        if entry.blocking:
            self.blocking -= 1
        if entry.kind == PROBE:
            self.probes_out -= 1
        return entry

    def on_ok(self, line_number: int | None = None, temperatures: bool = False) -> None:
        """An ``ok`` (``ok N<n>`` with ADVANCED_OK; ``ok T:...`` with temperatures)."""
        self.oks_since_rewind += 1
        if not self.inflight:
            return  # an ok for nothing we sent (a re-sent line answered twice)
        if temperatures and self.probes_out:
            # The probe's answer: everything sent before it has been answered.
            index = next(i for i, e in enumerate(self.inflight) if e.kind == PROBE)
            if not any(e.is_m105 for e in list(self.inflight)[:index]):
                for _ in range(index):
                    entry = self._pop()
                    if entry.kind in (JOB, SYNC):
                        self.doubt = True      # its ok was lost on the way
                        self.oks_since_rewind += 1
                self._pop()
                return
        if self.advanced_ok and line_number is not None:
            for i, entry in enumerate(self.inflight):
                if entry.number == line_number:
                    for _ in range(i + 1):
                        self._pop()
                    self.oks_since_rewind += i
                    return
        entry = self._pop()
        if entry.kind == PROBE:
            self.doubt = True   # a plain ok cannot answer M105: the count has slipped
        elif entry.kind == SYNC and temperatures:
            self.all_accepted = True    # the repeated no-op ran: it was not refused

    def lost_its_place(self, number: int | None) -> bool:
        """``Resend: 1`` after lines 1 and 2 were answered: the printer's last line
        is 0 again, which only a reset does (a board without a boot banner, or
        one whose banner was lost). Serving it would print the job again."""
        return number == 1 and self.confirmed >= 2

    def on_resend(self, number: int | None) -> None:
        """``Resend: number``; :class:`WindowError` for a line never sent or a resend loop."""
        if number is None:
            return
        if number < 1 or number > self.highest_sent + 1:
            raise WindowError(f"printer asked for line {number}, but lines 1..."
                              f"{self.highest_sent} were sent")
        if number == self.total + 1 and self.highest_sent == self.total:
            # "Send me the line after your last one": the printer has them all.
            self.all_accepted = True
            self.cursor = self.total + 1
            return
        if number == self.rewind_n and self.oks_since_rewind < self.stale_due:
            self.doubt = True   # most likely an echo of the request already served
            return
        if number == self.repeat_n:
            self.repeat_count += 1
            if self.repeat_count >= self.max_resend_repeats:
                raise WindowError(f"resend loop: the printer asked for line {number} "
                                  f"{self.repeat_count} times in a row; the link is "
                                  f"too noisy or the line cannot be received")
        else:
            self.repeat_n, self.repeat_count = number, 1
        self.resends += 1
        self.rewind_n = number
        # Answers still owed for lines already sent, not counting the refused
        # line itself (its ok follows this request: oks_since_rewind starts at -1).
        self.stale_due = len(self.inflight) - 1
        self.oks_since_rewind = -1            # the ok that follows this request
        self.cursor = number
        self.confirmed = min(self.confirmed, number - 1, self.job_total)
