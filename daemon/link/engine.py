"""The link's one state machine: the window, the silence watch and the wire model.

No I/O: the clock is an argument. A driver asks :class:`LinkEngine` what to do and
does it: :meth:`LinkEngine.fill` answers *write these bytes* or *finished*, and
:meth:`LinkEngine.plan` (given when they go) *then sleep until t* (a coalesced
wake-up) or *then wait for input until t*; the driver says
what came of it: :meth:`~LinkEngine.slept` (after a sleep, whether the answers came),
:meth:`~LinkEngine.answered` (input woke a wait), :meth:`~LinkEngine.take` (the lines
that came), :meth:`~LinkEngine.quiet` (a wait reached its deadline: the bytes of a probe
to write, or :class:`Stop`). It holds

- :class:`daemon.link.window.Window`: the flow control (what may be sent, the history,
  what the printer has read);
- :class:`daemon.link.silence.Silence`: what was last heard, and what a silence means;
- :class:`daemon.link.wire.Wire` and its ring: when each send leaves the wire, and when
  a coalesced wake-up is due (a paced link only).

Two drivers run it, with the same rules (the functions of ``silence``, ``wire`` and
``window`` named in their ``RULES``):

- the general driver, :meth:`daemon.link.host.PrintHost._stream_loop`, in Python: every
  case (ping-pong, ADVANCED_OK, an unpaced pty, resends, syncs, pauses, the end);
- the compiled steady state, :func:`daemon.link.steady.run`: while a paced job's answers
  are plain oks and the next lines are the chunk the window formatted ahead
  (:meth:`daemon.link.window.Window.run_ahead`), the same iteration (fill, plan, write,
  sleep or wait, take the oks) in machine code, over the same state: the silence watch
  and the wire model are records it reads and writes in place (numpy views of the same
  memory), the run's own numbers a third (:class:`SteadyRun`), the rules the same
  functions compiled by numba. It hands back at anything else, where the general driver
  goes on as if it had run that far itself (:meth:`~LinkEngine.steady_begin` ...
  :meth:`~LinkEngine.steady_end`). ``tests/link/test_link_replay.py`` feeds both one recorded
  reply trace and requires the same writes and wake-ups.
"""

from __future__ import annotations

import ctypes
import logging

import numpy as np

from daemon.link import protocol
from daemon.link.silence import PROBE, RESEND, STALL_PROBE, TIMEOUT_STEPS, WAIT_PROBE, Silence, \
    heard_at
from daemon.link.window import FINISHED, SYNC_DUE, Window, WindowError
from daemon.link.wire import OK_BYTES, PLAIN_OK, RING, Wire, late_after_answer, \
    late_after_sleep, note_write, wait_plan

DONE = "done"
FAILED = "failed"
INTERRUPTED = "interrupted"
CANCELLED = "cancelled"

log = logging.getLogger("slicerd.link")
_NEWLINE = PLAIN_OK[-1]


class Stop(Exception):
    """A job ends (not done): its state, the message, and what the stop path needs to
    know (whether the printer still listens, the link was lost, it halted, a bug)."""

    def __init__(self, state: str, message: str, *, listening: bool = True,
                 link_lost: bool = False, halted: bool = False, bug: bool = False):
        super().__init__(message)
        self.state, self.message = state, message
        self.listening, self.link_lost, self.halted = listening, link_lost, halted
        self.bug = bug          # a bug ended it: the window's counts are not trusted


class SteadyRun(ctypes.Structure):
    """One stretch of the compiled steady state: where it stands in the chunk, what it
    needs of the window, and what it did (read by :class:`LinkEngine` when it hands
    back). Chunk line ``j`` is send ``j + seq0`` and line number ``first_number + j``."""

    _fields_ = [
        ("a", ctypes.c_int64),              # the oldest line unanswered (chunk index)
        ("s", ctypes.c_int64),              # the next line to send
        ("stop", ctypes.c_int64),           # hand back before this line (blocking, or the end)
        ("seq0", ctypes.c_int64),
        ("first_number", ctypes.c_int64),
        ("limit", ctypes.c_int64),          # the window's: bytes that may be unread
        ("holds", ctypes.c_int64),          # what the RX buffer holds
        ("loss_seen", ctypes.c_bool),       # the window's (a barrier sync may go)
        ("checks_numbers", ctypes.c_bool),
        ("callback_due", ctypes.c_double),  # the driver's own deadline (the progress callback)
        ("slice_end", ctypes.c_double),     # back to Python by then (signal handlers)
        # what it did since the engine last looked
        ("oks", ctypes.c_int64),            # plain oks taken
        ("most", ctypes.c_int64),           # most bytes unanswered at once
        ("took", ctypes.c_bool),            # it took oks
        ("written", ctypes.c_int64),        # bytes written
        ("writes", ctypes.c_int64),
        ("sleeps", ctypes.c_int64),
        ("waits", ctypes.c_int64),
        # how it ended
        ("nread", ctypes.c_int64),          # OTHER: bytes read that are not only plain oks
        ("now", ctypes.c_double),           # ... and when
        ("wstart", ctypes.c_int64),         # WRITE_SHORT: chunk[wstart:wend] is left to write
        ("wend", ctypes.c_int64),           # (READ_ERROR, WRITE_ERROR: errno in the port's record)
    ]


def record_view(record: ctypes.Structure) -> np.ndarray:
    """A one-element numpy array over ``record``'s memory: what compiled code is passed."""
    return np.frombuffer(record, dtype=np.dtype(type(record)))


class LinkEngine:
    """One job's state: :attr:`window`, :attr:`silence`, :attr:`wire` (and its ring),
    the counts of what the printer did; ``baud`` when wake-ups may be coalesced (window
    mode on a paced link), 0 otherwise; ``note_temperatures(reply)`` for every reply."""

    def __init__(self, window: Window, response_timeout_s: float,
                 blocking_timeout_s: float, now: float, *, baud: int = 0,
                 note_temperatures=None) -> None:
        self.window = window
        self.silence = Silence(response_timeout_s, blocking_timeout_s, now)
        self.batching = bool(baud)
        self.wire = Wire(baud)
        self.ring = np.zeros(RING if baud else 1)
        self.timeouts = 0               # silence steps (probe, re-send, give up)
        self.printer_errors = 0         # Error: lines that were not a known halt
        self.last_error = ""
        self._note_temperatures = note_temperatures or (lambda reply: None)
        self.run = SteadyRun()
        self._views = None              # the records as numpy arrays, for the compiled loop
        self._chunk = None              # the chunk whose arrays these are
        self._chunk_arrays = None
        self._told = 0                  # the chunk line up to which the window was told
        self._began = 0
        self._sent_before = 0           # the sends before fill()'s

    # -------------------------------------------------------- the general driver
    def fill(self, paused: bool) -> bytes | None:
        """What to write now (may be b""), None when the job is finished (the printer
        proved it has every line); then :meth:`plan`, once the bytes are ready (the
        clock read after the fill, which may format a chunk ahead: the wire model's
        time is when they go). ``paused``: no new line goes, answers are still
        waited for."""
        w = self.window
        self._sent_before = len(w.send_number)
        data = w.fill() if not paused else b""
        if not data:
            # The printer proved it has every line (the end's no-op ran, or it asked
            # for the line after the last); with every line answered and no proof, a
            # fresh M105 asks it.
            finish = w.finish_step()
            if finish == FINISHED:
                return None
            if finish == SYNC_DUE and not paused:
                data = w.sync() or b""
        return data

    def plan(self, now: float, data: bytes, until: float) -> tuple[float, float]:
        """``data`` (:meth:`fill`'s) is written at ``now``; what to do after the write:
        ``(due, deadline)``, sleep until ``due`` when it is >= 0 (then :meth:`slept`),
        else wait for input until ``deadline`` (``inf``: no limit), then
        :meth:`answered` and :meth:`take`, or at the deadline :meth:`quiet`. ``until``:
        the driver's own next deadline (``inf``: none)."""
        w = self.window
        answered = w.answered
        if self.batching:
            if data:
                note_write(self.wire, self.ring, w.cum_bytes, self._sent_before,
                           len(w.send_number), 0, now)
            coalesce = w.read <= answered and not w.blocking
        else:
            coalesce = False
        return wait_plan(self.wire, self.ring, w.cum_bytes, answered, len(w.send_number), 0,
                         now, coalesce, self.silence.deadline_s(w), until)

    def _note_write(self, data: bytes, sent_before: int, now: float) -> None:
        """``data``, the window's sends from ``sent_before`` on, is written at ``now``."""
        if data and self.batching:
            w = self.window
            note_write(self.wire, self.ring, w.cum_bytes, sent_before, len(w.send_number), 0,
                       now)

    def slept(self, over_s: float, nbytes: int) -> None:
        """After a coalesced wake-up: ``nbytes`` came (the oks waited for, or fewer), the
        host woke ``over_s`` after the wake-up was due."""
        late_after_sleep(self.wire, nbytes, over_s)

    def answered(self, now: float) -> None:
        """Input woke a wait on the port at ``now``."""
        if self.batching:
            late_after_answer(self.wire, self.ring, self.window.answered, now)

    def take(self, now: float, buf: bytearray) -> None:
        """Every complete line in ``buf`` (taken out of it), heard at ``now``; a read of
        nothing but plain oks is counted, not parsed. :class:`Stop` when a line ends the
        job."""
        size = len(buf)
        if not size:
            return
        w, silence = self.window, self.silence
        if buf[-1] == _NEWLINE and buf.count(PLAIN_OK) * OK_BYTES == size:
            # Nothing but plain oks (most wake-ups): count them.
            oks = size // OK_BYTES
            buf.clear()
            w.on_plain_oks(oks)
            heard_at(silence, now, True, True, oks)
            return
        end = buf.rfind(b"\n")
        if end < 0:
            return
        lines = bytes(buf[:end]).split(b"\n")
        del buf[:end + 1]
        for raw in lines:
            if raw == b"ok" or raw == b"ok\r":
                w.on_plain_ok()
                silence.heard(now, ok=True)
            else:
                self.on_line(raw.decode("ascii", "replace").strip("\r"), now)

    def on_line(self, line: str, now: float) -> None:
        """One line from the printer (not a plain ok) at ``now``."""
        w = self.window
        reply = protocol.parse_reply(line)
        kind = reply.kind
        self._note_temperatures(reply)
        # Autoreports come whatever the queue does: they prove nothing (but during a wait).
        proves = kind != protocol.TEMPERATURE or bool(w.blocking)
        self.silence.heard(now, proves=proves, ok=kind == protocol.OK)
        if kind == protocol.OK:
            w.on_ok(reply.line_number, bool(reply.temperatures), reply.planner_free,
                    reply.buffer_free)
        elif kind == protocol.SKIP:
            w.on_skip(reply.line_number)
        elif kind == protocol.RESEND:
            if w.lost_its_place(reply.line_number):
                raise Stop(INTERRUPTED, f"the printer asked for line 1 again at line "
                                        f"{w.confirmed} of {w.job_total}: it was reset",
                           listening=False, link_lost=True)
            try:
                w.on_resend(reply.line_number)
            except WindowError as exc:
                raise Stop(FAILED, str(exc)) from None
        elif kind == protocol.ERROR:
            if reply.fatal:
                raise Stop(FAILED, f"printer error: {reply.message} (at line "
                                   f"{w.confirmed} of {w.job_total})",
                           listening=False, halted=True)
            # A line error (its resend request follows) or an error the printer
            # carries on after: noted, not fatal.
            self.printer_errors += 1
            self.last_error = reply.message
            log.info("printer: %s", reply.text)
        elif kind == protocol.START:
            raise Stop(INTERRUPTED, f"the printer reset ('start') at line "
                                    f"{w.confirmed} of {w.job_total}", listening=False)

    def quiet(self, now: float) -> bytes | None:
        """A wait reached its deadline at ``now`` with nothing heard: the bytes to write
        (a sync or a probe), if any; :class:`Stop` when the printer stopped answering."""
        w = self.window
        action = self.silence.on_quiet(now, w)
        if action in TIMEOUT_STEPS:
            self.timeouts += 1
            w.keep_reserve()        # silent for a response timeout: a loss shown
        if action == STALL_PROBE:
            return self._probe(now)
        if action == WAIT_PROBE:
            # A fresh M105 when it fits: it runs after the wait, and its ok T: also
            # answers the wait's ok if that was lost.
            return self._probe(now)
        if action in (PROBE, RESEND):
            # Probes, not a job line again: a firmware that skips line numbers would
            # run it twice. A line lost on the way is asked for when the next
            # numbered line arrives. After two response timeouts of silence the
            # probe goes even if the RX buffer may look full.
            return self._probe(now, force=action == RESEND)
        if action is not None:
            last = f"; its last error: {self.last_error}" if self.last_error else ""
            raise Stop(FAILED, f"printer stopped answering: nothing for "
                               f"{self.silence.limit_s(w):g} s after an M105 probe and a "
                               f"second probe (line {w.confirmed} of {w.job_total}){last}")
        return None

    def _probe(self, now: float, force: bool = False) -> bytes | None:
        """A sync (:meth:`Window.sync`), numbered like every line, when it fits the
        RX buffer; with ``force`` (the printer has said nothing for two response
        timeouts) room or not, and with lines sent before still to send again, the
        next of them instead."""
        w = self.window
        sent = len(w.send_number)
        data = w.sync()
        if data is None and force:
            data = w.sync(force=True) if w.cursor > w.highest_sent else w.force_next()
        if data is not None:
            self._note_write(data, sent, now)
        return data

    def end(self, window) -> None:
        """The job ended: its window and the chunk let go (``window``: what stays of it,
        :meth:`Window.ended`), so that the job's buffers are freed now."""
        self.window = window
        self._chunk = self._chunk_arrays = None

    # ------------------------------------------------ the compiled steady state
    def steady_begin(self, callback_due: float, slice_end: float) -> bool:
        """Set up :attr:`run` for the compiled steady state (:func:`daemon.link.steady.run`)
        when the window is in it (:meth:`Window.run_ahead`); False when it is not."""
        w = self.window
        ahead = w.run_ahead()
        if ahead is None:
            return False
        chunk, ends, k, stop = ahead
        sent = len(w.send_number)
        inflight = sent - w.answered
        if self.wire.sent != sent or inflight > RING:
            return False                # (every send is on the wire model, kept)
        if self._chunk is not chunk:
            self._chunk = chunk
            self._chunk_arrays = (np.frombuffer(chunk, dtype=np.uint8),
                                  np.array(ends, dtype=np.int64))
        if self._views is None:
            self._views = tuple(map(record_view, (self.wire, self.silence, self.run)))
        run = self.run
        ctypes.memset(ctypes.addressof(run), 0, ctypes.sizeof(run))
        run.a, run.s, run.stop = k - inflight, k, stop
        run.seq0, run.first_number = sent - k, w.highest_sent + 1 - k
        run.limit, run.holds = w.limit, w.holds
        run.loss_seen, run.checks_numbers = w.loss_seen, w.checks_numbers
        run.callback_due, run.slice_end = callback_due, slice_end
        self._told = self._began = k
        return True

    def steady_arrays(self) -> tuple:
        """What :func:`daemon.link.steady.run` is passed after the port: the chunk, its
        line ends, the ring, the wire, silence and run records."""
        return (*self._chunk_arrays, self.ring, *self._views)

    @property
    def steady_chunk(self) -> bytes:
        return self._chunk

    def steady_sync(self) -> None:
        """The window told what the steady state sent and which plain oks it took."""
        run, w = self.run, self.window
        w.took_ahead(run.s - self._told, run.most)
        self._told = run.s
        run.most = 0
        if run.oks:
            w.on_plain_oks(run.oks)
            run.oks = 0

    def steady_resume(self) -> bool:
        """After :meth:`steady_sync` and :meth:`take` of a probe's answer: whether the
        steady state may go on (and :attr:`run` follows the window)."""
        run, w = self.run, self.window
        run.a = w.answered - run.seq0
        run.limit, run.loss_seen = w.limit, w.loss_seen
        return not (w.all_accepted or w.cursor <= w.highest_sent or w.read > w.answered)

    def steady_end(self) -> tuple[int, int, int, int, int]:
        """The window told everything (:meth:`steady_sync`); what the steady state did:
        ``(lines sent, bytes written, writes, sleeps, waits)``."""
        self.steady_sync()
        run = self.run
        return run.s - self._began, run.written, run.writes, run.sleeps, run.waits


__all__ = ["CANCELLED", "DONE", "FAILED", "INTERRUPTED", "LinkEngine", "Stop",
           "SteadyRun", "record_view"]
