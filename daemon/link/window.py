"""The host's flow-control window: an explicit state machine, no I/O, no clock.

Part of the link's state machine (:class:`daemon.link.engine.LinkEngine`, with the
silence watch and the wire model), which asks the window for the bytes it may write
(:meth:`Window.fill`, :meth:`Window.sync`) and hands it every ``ok``, ``Resend:``
and ``skip``; :class:`daemon.link.host.PrintHost` owns the port and the loop.
Everything here can be driven by a test line by line.

Numbers
-------
Every line the host sends during a job is numbered and checksummed: the job's
lines, the status probes (M105) and the end's no-op alike. Line 1 is the
barrier ``N1 M105`` the host sends before the job (after ``M110 N0``); a
number is given to a line when it is first sent, and ``lines[n]`` keeps its
bytes, so the history is a record of what each number carried and a
``Resend: n`` is served by sending ``lines[n:]`` again, exactly, probes
included. The job's commands are encoded and their checksums computed once
(:func:`daemon.link.protocol.xor_each`), and the plan (the job, its probes,
the no-op) is numbered and formatted ahead in chunks of 512 lines as if sent
in a row; a sync given a number in between re-formats from there.

- A probe every ``sync_probe_lines`` job lines (window mode without
  ADVANCED_OK) is an M105 at the next number: it waits for room like any line.
- The job ends with a numbered no-op, :data:`END_NOOP` (M105), so the last line
  the printer is sent is never a job line.
- A *sync* (:meth:`Window.sync`) asks a quiet printer where it is, when an ok
  may have been lost: a fresh M105 at the next number when it fits, whose
  ``ok T:`` says it ran (and re-counts the answers); else, on a firmware that
  checks line numbers and once the link has shown a loss (below), the barrier
  sent again (``N1 M105``, 11 bytes, a number it already has: refused, never
  run; its ``Resend: last+1`` or Repetier's ``skip 1`` says the printer read
  every line before it).

A clean link
------------
The rule: **until the link has shown a loss, every byte on the wire is a line the
printer will take, and the bytes that may be in its RX buffer, probes and syncs
included, never exceed what it holds** (:func:`rx_holds`: ``rx_buffer_size - 1``).
A clean link therefore never sees a line error nor a resend request.

- What it holds: a firmware's RX buffer is a ring that keeps one slot free to tell
  full from empty (Marlin's ``store_rxd_char`` stores a byte only while
  ``head + 1 != tail``), so a ``RX_BUFFER_SIZE`` of 128 holds 127 bytes; the
  128th is lost while the firmware does not read (and the line it ended is run
  together with the next one).
- A loss shown (:meth:`Window.keep_reserve`): an ``ok T:`` that says answers were
  lost, a resend request or a skip, a response timeout (the host's). Until then a
  quiet printer with a full window is a busy one (its planner full, a move that
  takes time): it is asked only with a fresh M105 that fits, never with the
  barrier, whose refusal is an ``Error:`` line and a resend request by design.
  After it, the window keeps room for the barrier and may send it.

What the printer has read (the RX buffer)
-----------------------------------------
Every write is logged in send order (``sends``); a line leaves the printer's
RX buffer when the firmware reads it, which is in send order. The window keeps
two lower bounds of how many sent lines were read, and the bytes after
``max`` of them are what may still sit in the RX buffer (or on the wire):

- ``answered``, the count chain: each ``ok`` is one line read (a firmware
  answers a line at most once), so it moves one on; an answer that says *which*
  line ran (execution proofs: ``ok N<n>`` of ADVANCED_OK or Repetier's
  ``ok <n>``; the ``ok T:`` of an M105, attributed below) moves it to that
  line's first copy sent. Answers after an execution proof are for lines sent
  after it (execution is in order; a refusal is answered when read), so the
  chain stays a lower bound.
- ``read``, static proofs that later answers may not add to: ``B<b>`` of
  ADVANCED_OK (the ``BUFSIZE - b`` lines queued behind line ``n`` have left
  the RX buffer, though their oks are still to come), ``Resend: H+1`` (``H``
  the highest number sent: the printer has every line and has read one more,
  the sync, since), Repetier's ``skip 1`` (the k-th answers the k-th sync).

An ``ok T:`` cannot say which M105 ran. A firmware that checks numbers accepts
them strictly in order, one each, and answers in order of execution; a
refusal's ``ok`` comes right after its ``Resend:``. So after an answer known to
be line ``f`` and ``c`` plain oks of accepted lines since (not those right after
a resend request or a skip), the next ``ok T:`` is from an M105 numbered above
``f + c``: the first such M105 sent is its lower bound, and it re-synchronises
by itself after a lost ``ok T:``.

Room: ping-pong sends a job line when no job line is unread; window mode
while the bytes that may be in the RX buffer fit what it holds, minus one sync
line once the link has shown a loss (then a sync always fits; on a clean link
the whole buffer is used: three lines of a sliced job instead of two).
``Resend: n`` moves the cursor back to ``n``; repeats of a request caused by
lines already on the wire are counted (the answers still due from before the
rewind) and ignored.

The end: :data:`FINISHED` once the printer proved it has the end's no-op
(an execution proof at or beyond it, or ``Resend: H+1``); with every line
answered and no proof, :data:`SYNC_DUE`: send a fresh M105 and ask again. No
job line is ever sent twice on purpose.

The firmware's particulars are the window's parameters (RX buffer size,
ADVANCED_OK, the commands that block, whether a resend request has an ok
after it, whether numbers are checked), so another dialect is other
arguments, not another window.
"""

from __future__ import annotations

from array import array
from bisect import bisect_left, bisect_right
from dataclasses import dataclass
from itertools import accumulate
from typing import Iterable

import numpy as np

from daemon.link import protocol
from daemon.link.job_lines import JobLines

BLOCKING_CODES = frozenset({"M109", "M190", "M191", "G28", "G29", "G4", "M400", "M303",
                            "M600", "G30", "G33", "G34", "M0", "M1", "M116"})
PROBE = "M105"             # the status probe: its ok T:... is recognisable
END_NOOP = PROBE           # the job's last numbered line: its answer is recognisable
BARRIER = 1                # line 1: the barrier M105, sent before the job
BARRIER_LINE = (protocol.format_line(BARRIER, PROBE) + "\n").encode("ascii")
# What :meth:`Window.finish_step` answers.
SENDING, FINISHED, SYNC_DUE = "sending", "finished", "sync-due"
_PROBE_BYTES = PROBE.encode("ascii")
_PROBE_XOR = protocol.xor_of(_PROBE_BYTES)
_FRESH_BYTES = 11          # N M105*<3 digits>\n and the number's digits: a fresh probe
_BARRIER_BYTES = len(BARRIER_LINE)
_MAX_FRESH_BYTES = _FRESH_BYTES + 6     # ... numbered below 1,000,000
_CHUNK = 512               # plan lines formatted ahead at once
# XOR of the digits of i (str(i)) and of i written with 4 digits ("%04d"), i < 10,000:
# the XOR of any line number's digits from these, for a whole chunk at once.
_DIGITS_XOR = np.array([protocol.xor_of(b"%d" % i) for i in range(10000)], dtype=np.int64)
_DIGITS4_XOR = np.array([protocol.xor_of(b"%04d" % i) for i in range(10000)], dtype=np.int64)
_HEAD_XOR = protocol.xor_of(b"N ")


def number_xor(numbers: np.ndarray) -> np.ndarray:
    """XOR of the bytes of ``N<n> `` for each line number ``n`` (< 10**12) at once."""
    lo, hi = numbers % 10000, numbers // 10000
    mid, top = hi % 10000, hi // 10000
    short_hi = np.where(top > 0, 0, hi)             # < 10,000 where it is used
    digits = np.where(top > 0, _DIGITS_XOR[top] ^ _DIGITS4_XOR[mid] ^ _DIGITS4_XOR[lo],
                      np.where(hi > 0, _DIGITS_XOR[short_hi] ^ _DIGITS4_XOR[lo],
                               _DIGITS_XOR[lo]))
    return digits ^ _HEAD_XOR


# The rules of what fits, written once: the window's methods call them, and the compiled
# steady state (daemon.link.steady) calls the same functions compiled (numbers only).
def fresh_probe_fits(inflight_bytes, next_number, holds):
    """A fresh M105 numbered ``next_number`` fits what the RX buffer holds (``holds``)
    behind the ``inflight_bytes`` that may be in it."""
    digits = 1
    while next_number >= 10:
        next_number //= 10
        digits += 1
    return inflight_bytes + _FRESH_BYTES + digits <= holds


def barrier_fits(loss_seen, checks_numbers, inflight_bytes, holds):
    """The barrier may go (the link has shown a loss, the firmware checks numbers) and
    fits behind the ``inflight_bytes``."""
    return loss_seen and checks_numbers and inflight_bytes + _BARRIER_BYTES <= holds


def can_sync_at(fresh_may, inflight_bytes, next_number, holds, loss_seen, checks_numbers):
    """:meth:`Window.can_sync`: a fresh M105 may go (``fresh_may``: no line is being
    sent again) and fits, or the barrier may go and fits."""
    return (fresh_may and fresh_probe_fits(inflight_bytes, next_number, holds)) or \
        barrier_fits(loss_seen, checks_numbers, inflight_bytes, holds)


RULES = (fresh_probe_fits, barrier_fits, can_sync_at)


def rx_holds(rx_buffer_size: int) -> int:
    """The bytes a firmware's RX buffer of ``rx_buffer_size`` holds: one less, a ring
    that keeps a slot free (see the module docstring, *A clean link*)."""
    return rx_buffer_size - 1


class WindowError(Exception):
    """The printer asked for something the job cannot give (one line)."""


@dataclass(frozen=True)
class EndedWindow:
    """What is still read of a job's window once its stream has ended (its
    progress), without the per-line history a 900k-line job fills."""

    confirmed: int
    job_total: int
    resends: int
    probes: int
    planner_free: int | None
    buffer_free: int | None
    most_queued: int                # most lines ADVANCED_OK's B said were queued
    most_unanswered_bytes: int


class _History:
    """``window.lines[n]``: the bytes line ``n`` carried (formatted again from what
    the window keeps of it: its job line, or a probe)."""

    __slots__ = ("_window",)

    def __init__(self, window: "Window") -> None:
        self._window = window

    def __len__(self) -> int:
        return self._window.highest_sent + 1

    def __getitem__(self, number):
        if isinstance(number, slice):
            return [self[n] for n in range(*number.indices(len(self)))]
        if number < 0:
            number += len(self)
        if not 0 <= number < len(self):
            raise IndexError(number)
        return self._window.line_bytes(number)


class Window:
    def __init__(self, commands: Iterable[str] | JobLines, *, ping_pong: bool = False,
                 rx_buffer_size: int = 128, advanced_ok: bool = False,
                 sync_probe_lines: int = 0, max_resend_repeats: int = 10,
                 blocking_codes: frozenset[str] = BLOCKING_CODES,
                 resend_has_ok: bool = True, checks_numbers: bool = True) -> None:
        # The job's commands, encoded and checksummed once (daemon.link.job_lines): one
        # buffer, offsets, an XOR and two flags a line; nothing a line in Python objects.
        self._job = commands if isinstance(commands, JobLines) else \
            JobLines.from_commands(commands, blocking_codes)
        self.job_total = len(self._job)
        self.ping_pong = ping_pong
        self.rx_buffer_size = rx_buffer_size
        self.advanced_ok = advanced_ok
        self.probe_every = 0 if ping_pong or advanced_ok else sync_probe_lines
        self.max_resend_repeats = max_resend_repeats
        self.resend_has_ok = resend_has_ok
        self.checks_numbers = checks_numbers
        # What the RX buffer holds; the sync a quiet printer is asked with, and the
        # room kept for it once the link has shown a loss (until then the whole
        # buffer is used, and no line goes that the printer would refuse).
        self.holds = rx_holds(rx_buffer_size)
        self.reserve = len(BARRIER_LINE) if checks_numbers else _MAX_FRESH_BYTES
        self.limit = self.holds
        self.loss_seen = False
        # The history, by number (0: M110 N0 and 1: the barrier, both sent before the
        # job), in typed arrays (one buffer each, not an object a line; int32 but the
        # running byte count).
        self.line_job = array("i", [-1, -1])         # job line index, -1 for a probe
        self.line_blocking = array("b", [0, 0])
        self.line_m105 = array("b", [0, 1])
        self.first_seq = array("i", [-1, -1])        # where each number was first sent
        self.job_upto = array("i", [0, 0])           # job lines numbered up to n
        self.m105_numbers = array("i")               # the job's M105 lines, ascending
        self.highest_sent = BARRIER
        self.cursor = BARRIER + 1
        self.end_number: int | None = None
        # The sends, in order: number, and running sums of bytes and blocking lines.
        self.send_number = array("i")
        self.cum_bytes = array("q", [0])
        self.cum_blocking = array("i", [0])
        self.last_job_seq = -1                       # the last send that was no probe
        self.sync_seqs = array("i")                  # sends of the barrier again
        self.answered = 0                            # the count chain (sends answered)
        self.read = 0                                # static read proofs
        # Attributing ok T: (see the module docstring).
        self.known_number = BARRIER                  # the last line known to have run
        self.accepted_since = 0                      # plain oks of accepted lines since
        self.after_refusal = False                   # the next ok answers a refused line
        self.top_resends = 0                         # Resend: H+1 seen for this H
        self.skips_1 = 0                             # Repetier's skip 1 seen
        self.max_free_b = 0                          # the largest B<b> seen (BUFSIZE)
        self.planner_free: int | None = None         # the printer's last P<p> and B<b>
        self.buffer_free: int | None = None
        self.most_queued = 0                         # most lines B said were queued
        self.most_unanswered_bytes = 0               # most bytes sent and unanswered
        self.confirmed_number = BARRIER
        self.rewind_n: int | None = None
        self.stale_due = 0
        self.oks_since_rewind = 0
        self.repeat_n: int | None = None
        self.repeat_count = 0
        self.all_accepted = False
        self.resends = 0
        self.probes = 0
        # The plan: the job's lines (their index), a probe (-1) after every
        # probe_every of them (none after the last), the end's no-op (-2). Item p is
        # computed from p (:meth:`_plan_items`); numbered and formatted ahead in
        # chunks, as if sent in a row (a sync given a number in between re-formats
        # the chunk from there).
        every = self.probe_every
        probes = (self.job_total - 1) // every if every and self.job_total else 0
        self._plan_len = self.job_total + probes + 1 if self.job_total else 0
        self._plan_pos = 0
        self._chunk_start, self._chunk_first = 0, -1
        self._chunk_buf = b""
        self._chunk_ends: list[int] = [0]
        self._room_ended = False
        if not self.job_total:
            self.end_number = BARRIER
            self.all_accepted = True

    @property
    def lines(self) -> _History:
        """``lines[n]``: the bytes line ``n`` carried (a view made on demand: the
        window holds no reference to itself, so it is freed, buffers and all, the
        moment its job lets go of it, not at the next cyclic collection)."""
        return _History(self)

    def ended(self) -> EndedWindow:
        """This window's progress alone, to keep once the job has ended."""
        return EndedWindow(self.confirmed, self.job_total, self.resends, self.probes,
                           self.planner_free, self.buffer_free, self.most_queued,
                           self.most_unanswered_bytes)

    # ------------------------------------------------------------ state
    @property
    def sent_count(self) -> int:
        return len(self.send_number)

    @property
    def unread(self) -> int:
        """Sends that may still be in the RX buffer."""
        return len(self.send_number) - max(self.answered, self.read)

    @property
    def inflight_bytes(self) -> int:
        """Bytes that may still be in the printer's RX buffer (or on the wire)."""
        return self.cum_bytes[-1] - self.cum_bytes[max(self.answered, self.read)]

    @property
    def unanswered(self) -> int:
        """Sends whose answer has not come (or was lost): what silence watches."""
        return len(self.send_number) - self.answered

    @property
    def blocking(self) -> int:
        """Unanswered blocking commands (M109, G28, ...)."""
        return self.cum_blocking[-1] - self.cum_blocking[self.answered]

    @property
    def probes_out(self) -> int:
        """Probes and syncs sent and not yet read (not the job's own M105 lines)."""
        n = len(self.send_number)
        start = max(self.answered, self.read)
        out = len(self.sync_seqs) - bisect_left(self.sync_seqs, start)
        for seq in range(start, n):
            number = self.send_number[seq]
            if self.line_job[number] < 0 and number != self.end_number and number != BARRIER:
                out += 1
        return out

    @property
    def confirmed(self) -> int:
        """Job lines the printer has confirmed."""
        return self.job_upto[min(self.confirmed_number, self.highest_sent)]

    # ------------------------------------------------------------- sending
    def _fits(self, nbytes: int) -> bool:
        start = max(self.answered, self.read)
        if self.ping_pong:
            return start > self.last_job_seq
        if start >= len(self.send_number):
            return True            # a line larger than the window still goes alone
        return self.cum_bytes[-1] - self.cum_bytes[start] + nbytes <= self.limit

    def line_bytes(self, number: int) -> bytes:
        """The bytes line ``number`` carried (the history: formatted again)."""
        if number == BARRIER:
            return BARRIER_LINE
        if number == 0:
            return b""
        index = self.line_job[number]
        if index >= 0:
            body, xor = self._job.data(index), self._job.xor[index]
        else:
            body, xor = _PROBE_BYTES, _PROBE_XOR
        head = b"N%d " % number
        return b"%s%s*%d\n" % (head, body, protocol.xor_of(head) ^ xor)

    def _number(self, item: int) -> None:
        """Give the next number to plan item ``item`` (a job line's index; -1: a
        probe, -2: the end's no-op)."""
        number = self.highest_sent + 1
        if item >= 0:
            blocking, m105 = self._job.blocking[item], self._job.m105[item]
        else:
            blocking, m105 = 0, 1
        self.highest_sent = number
        self.top_resends = 0
        self.line_job.append(item if item >= 0 else -1)
        self.line_blocking.append(blocking)
        self.line_m105.append(m105)
        self.first_seq.append(-1)
        self.job_upto.append(self.job_upto[-1] + (item >= 0))
        if m105:
            self.m105_numbers.append(number)
        if item == -2:
            self.end_number = number

    def _plan_items(self, start: int, stop: int) -> np.ndarray:
        """Plan items ``start..stop-1``: job line indices, -1 for a probe, -2 for the end."""
        positions = np.arange(start, stop, dtype=np.int64)
        every = self.probe_every
        if every:
            group, rest = np.divmod(positions, every + 1)
            items = np.where(rest == every, -1, group * every + rest)
        else:
            items = positions.copy()
        items[positions == self._plan_len - 1] = -2
        return items

    def _format_chunk(self) -> None:
        """Number and format the next plan items as if sent in a row from the next
        number, into one buffer: the commands' checksums were computed once, the
        numbers' are computed here for the whole chunk at once, and so is what the
        history records of each line (:meth:`_fresh` extends it by slices)."""
        start = self._plan_pos
        stop = min(start + _CHUNK, self._plan_len)
        items = self._plan_items(start, stop)
        first = self.highest_sent + 1
        job = self._job
        is_job = items >= 0
        index = np.where(is_job, items, 0)
        job_xor = np.frombuffer(job.xor, dtype=np.uint8).astype(np.int64)[index] \
            if self.job_total else np.zeros(len(items), dtype=np.int64)
        xors = number_xor(np.arange(first, first + len(items), dtype=np.int64)) ^ \
            np.where(is_job, job_xor, _PROBE_XOR)
        starts = np.where(is_job, job.starts[index] if self.job_total else 0, -1).tolist()
        ends = job.ends[index].tolist() if self.job_total else [0] * len(items)
        body = job.body
        lines = [b"N%d %s*%d\n" % (number, body[s:e] if s >= 0 else _PROBE_BYTES, x)
                 for number, s, e, x in zip(range(first, first + len(items)), starts, ends,
                                            xors.tolist())]
        self._chunk_buf = b"".join(lines)
        self._chunk_ends = [0, *accumulate(map(len, lines))]
        self._chunk_start, self._chunk_first = start, first
        # What the history records of each item (see _fresh), by the item's place.
        if self.job_total:
            blocking = np.where(is_job, np.frombuffer(job.blocking, dtype=np.int8)[index], 0)
            m105 = np.where(is_job, np.frombuffer(job.m105, dtype=np.int8)[index], 1)
        else:
            blocking = np.zeros(len(items), dtype=np.int8)
            m105 = np.ones(len(items), dtype=np.int8)
        self._chunk_line_job = array("i", np.where(is_job, items, -1).astype(np.int32).tobytes())
        self._chunk_blocking = array("b", blocking.astype(np.int8).tobytes())
        self._chunk_m105 = array("b", m105.astype(np.int8).tobytes())
        self._chunk_job_upto = array("i", (self.job_upto[-1] + np.cumsum(is_job))
                                     .astype(np.int32).tobytes())
        self._chunk_blocking_cum = [0, *accumulate(blocking.tolist())]
        self._chunk_m105_at = np.flatnonzero(m105).tolist()
        self._chunk_probe_at = np.flatnonzero(items == -1).tolist()
        self._chunk_m105_i = self._chunk_probe_i = 0    # the first at or after _fresh's k
        self._chunk_end_at = int(np.flatnonzero(items == -2)[0]) if (items == -2).any() else -1

    def _fresh(self, most: int) -> bytes:
        """The next lines of the plan (numbered and recorded now), as many as fit,
        at most ``most``, in one piece; b"" when none is left or there is no room."""
        pos = self._plan_pos
        if pos >= self._plan_len or most <= 0:
            return b""
        k = pos - self._chunk_start
        ends = self._chunk_ends
        first = self.highest_sent + 1
        if k >= len(ends) - 1 or self._chunk_first + k != first:
            self._format_chunk()
            k = 0
            ends = self._chunk_ends
        left = len(ends) - 1 - k
        send_number = self.send_number
        seq = len(send_number)
        cum_bytes = self.cum_bytes
        if self.ping_pong:
            count = 1 if self._fits(ends[k + 1] - ends[k]) else 0
        else:
            start = self.answered if self.answered > self.read else self.read
            if start >= seq:
                room, empty = self.limit, True
            else:
                room, empty = self.limit - (cum_bytes[-1] - cum_bytes[start]), False
            hi = k + most + 1
            count = bisect_right(ends, ends[k] + room, k, hi if hi < len(ends) else len(ends)) \
                - 1 - k
            if count <= 0 and empty:
                count = 1
        if count > left:
            count = left
        if count <= 0:
            return b""
        # Whether the room (not the chunk's end or ``most``) ended the run: then no
        # more fits now.
        self._room_ended = count < left and count < most
        return self._take(k, count, first, seq)

    def _take(self, k: int, count: int, first: int, seq: int) -> bytes:
        """Chunk lines ``k..k+count-1`` numbered from ``first`` and recorded as sent
        from send ``seq`` on (slices of what the chunk computed); their bytes."""
        pos = self._chunk_start + k
        ends = self._chunk_ends
        send_number = self.send_number
        cum_bytes = self.cum_bytes
        stop = k + count
        number = first + count - 1
        self.line_job.extend(self._chunk_line_job[k:stop])
        self.line_blocking.extend(self._chunk_blocking[k:stop])
        self.line_m105.extend(self._chunk_m105[k:stop])
        self.job_upto.extend(self._chunk_job_upto[k:stop])
        self.first_seq.extend(range(seq, seq + count))
        send_number.extend(range(first, number + 1))
        shift = cum_bytes[-1] - ends[k]
        cum_bytes.extend([shift + e for e in ends[k + 1:stop + 1]])
        bcum = self._chunk_blocking_cum
        cum_blocking = self.cum_blocking
        if bcum[stop] == bcum[k]:
            cum_blocking.extend([cum_blocking[-1]] * count)
        else:
            bshift = cum_blocking[-1] - bcum[k]
            cum_blocking.extend([bshift + b for b in bcum[k + 1:stop + 1]])
        # The chunk's M105 lines and probes at or after k (k only grows in a chunk).
        m105_at, i = self._chunk_m105_at, self._chunk_m105_i
        while i < len(m105_at) and m105_at[i] < stop:
            self.m105_numbers.append(first - k + m105_at[i])
            i += 1
        self._chunk_m105_i = i
        probe_at, i = self._chunk_probe_at, self._chunk_probe_i
        last = stop - 1                 # the last send that was no probe
        while i < len(probe_at) and probe_at[i] < stop:
            self.probes += 1
            i += 1
        self._chunk_probe_i = i
        while i > 0 and probe_at[i - 1] == last and last >= k:
            i -= 1
            last -= 1
        if last >= k:
            self.last_job_seq = seq + last - k
        if k <= self._chunk_end_at < stop:
            self.end_number = first - k + self._chunk_end_at
        self.highest_sent = number
        self.top_resends = 0
        self._plan_pos = pos + count
        self.cursor = number + 1
        return self._chunk_buf[ends[k]:ends[stop]]

    def run_ahead(self) -> tuple[bytes, list[int], int, int] | None:
        """The steady state, for a driver that streams the chunk formatted ahead by
        itself for a while (the compiled one, :mod:`daemon.link.steady`): ``(chunk,
        ends, k, stop)``, the chunk's bytes, its line ends (line ``j`` is
        ``chunk[ends[j]:ends[j+1]]``), the next line to send and the line before which
        the host must stop (the
        chunk's end, or its next blocking command), when every line in flight is the
        run of chunk lines just before ``k`` and nothing but plain oks is expected
        to change the window; None otherwise (a rewind, a static read proof, a
        blocking command in flight, ping-pong, the plan all sent). The host then
        reports what it did with :meth:`took_ahead` and :meth:`on_plain_oks`."""
        if self.ping_pong or self.cursor <= self.highest_sent or self.read > self.answered \
                or self._plan_pos >= self._plan_len or self.blocking:
            return None
        k = self._plan_pos - self._chunk_start
        first = self.highest_sent + 1
        if k >= len(self._chunk_ends) - 1 or self._chunk_first + k != first:
            self._format_chunk()
            k = 0
        sent = len(self.send_number)
        inflight = sent - self.answered
        if inflight > k or (inflight and self.send_number[self.answered:] !=
                            array("i", range(first - inflight, first))):
            return None
        bcum = self._chunk_blocking_cum
        stop = bisect_right(bcum, bcum[k]) - 1        # the next blocking line, or the end
        if stop <= k:
            return None
        return self._chunk_buf, self._chunk_ends, k, stop

    def took_ahead(self, count: int, most_unanswered_bytes: int = 0) -> None:
        """The host sent the next ``count`` lines of :meth:`run_ahead`'s chunk, in
        order (recorded as :meth:`fill` would have, whatever the writes were), and
        at most ``most_unanswered_bytes`` were unanswered at once."""
        if count > 0:
            self._take(self._plan_pos - self._chunk_start, count, self.highest_sent + 1,
                       len(self.send_number))
        if most_unanswered_bytes > self.most_unanswered_bytes:
            self.most_unanswered_bytes = most_unanswered_bytes

    def _record(self, number: int, nbytes: int, sync: bool = False) -> None:
        seq = len(self.send_number)
        self.send_number.append(number)
        self.cum_bytes.append(self.cum_bytes[-1] + nbytes)
        self.cum_blocking.append(self.cum_blocking[-1] + self.line_blocking[number])
        if sync:
            self.sync_seqs.append(seq)
            return
        if self.first_seq[number] < 0:
            self.first_seq[number] = seq
        if self.line_job[number] >= 0 or number == self.end_number:
            self.last_job_seq = seq

    def fill(self, most_lines: int = 1 << 30) -> bytes:
        """Every line the window allows now (at most ``most_lines``), in one piece
        (b"" for none): the cursor's line onwards, lines sent before again after a
        rewind, then new lines numbered as they go (from the chunk formatted ahead,
        a run of them in one slice)."""
        if self.cursor > self.highest_sent:
            # Nothing to send again (the usual case): fresh lines in one slice.
            data = self._fresh(most_lines)
            if not data or self._room_ended or self._plan_pos >= self._plan_len:
                if data:
                    unanswered = self.cum_bytes[-1] - self.cum_bytes[self.answered]
                    if unanswered > self.most_unanswered_bytes:
                        self.most_unanswered_bytes = unanswered
                return data
            most_lines -= data.count(b"\n")
            out = [data]
        else:
            out = []
        left = most_lines
        while left > 0:
            number = self.cursor
            if number <= self.highest_sent:
                data = self.line_bytes(number)
                if not self._fits(len(data)):
                    break
                self._record(number, len(data))
                self.cursor = number + 1
                left -= 1
            else:
                before = self.highest_sent
                data = self._fresh(left)
                if not data:
                    break
                left -= self.highest_sent - before
                if self._room_ended:
                    out.append(data)
                    break
            out.append(data)
        if not out:
            return b""
        unanswered = self.cum_bytes[-1] - self.cum_bytes[self.answered]
        if unanswered > self.most_unanswered_bytes:
            self.most_unanswered_bytes = unanswered
        return out[0] if len(out) == 1 else b"".join(out)

    def keep_reserve(self) -> None:
        """The link has shown a loss (an answer lost, a line refused or asked for
        again, a response timeout): from now on the count of oks may run behind and
        the window fill with lines already read, so room is kept for a sync, and the
        barrier, which the printer refuses, may be sent (:meth:`sync`)."""
        self.loss_seen = True
        self.limit = self.holds - self.reserve

    def _fresh_probe_fits(self) -> bool:
        """A fresh M105 may go and fits what the RX buffer holds."""
        return self.cursor > self.highest_sent and \
            fresh_probe_fits(self.inflight_bytes, self.highest_sent + 1, self.holds)

    def _barrier_fits(self) -> bool:
        """The barrier may go (the link has shown a loss, the firmware checks numbers)
        and fits what the RX buffer holds."""
        return barrier_fits(self.loss_seen, self.checks_numbers, self.inflight_bytes,
                            self.holds)

    def sync(self, force: bool = False) -> bytes | None:
        """A line that makes a quiet printer say where it is (see the module
        docstring), recorded as sent: a fresh M105 at the next number when it fits
        (its ok T: re-counts the answers), else, on a firmware that checks line
        numbers and once the link has shown a loss, the barrier again; None when
        neither may go. ``force`` (the printer silent for two response timeouts):
        a loss shown, and the sync goes even when it does not fit."""
        if force:
            self.keep_reserve()
        if self.cursor > self.highest_sent and (force or self._fresh_probe_fits()):
            number = self.highest_sent + 1
            self._number(-1)
            data = self.line_bytes(number)
            self._record(number, len(data))
            self.cursor = number + 1
            self.probes += 1
            return data
        if not self.checks_numbers or not (force or self._barrier_fits()):
            return None
        self._record(BARRIER, len(BARRIER_LINE), sync=True)
        self.probes += 1
        return BARRIER_LINE

    def force_next(self) -> bytes | None:
        """The cursor's line (one sent before, being sent again), recorded as sent
        whatever the room: for a printer silent for a whole response timeout
        while the window waits for answers that were lost."""
        number = self.cursor
        if number > self.highest_sent:
            return None
        data = self.line_bytes(number)
        self._record(number, len(data))
        self.cursor = number + 1
        return data

    def can_sync(self) -> bool:
        """:meth:`sync` would send a line now: a fresh M105 fits, or the barrier may
        go and fits."""
        return can_sync_at(self.cursor > self.highest_sent, self.inflight_bytes,
                           self.highest_sent + 1, self.holds, self.loss_seen,
                           self.checks_numbers)

    def sync_fits(self) -> bool:
        """A sync may go now: nothing blocks, and :meth:`sync` would send one."""
        return not self.blocking and self.can_sync()

    def finish_step(self) -> str:
        """:data:`FINISHED`: the printer proved it has the end's no-op; :data:`SYNC_DUE`:
        every line answered, no proof: send a fresh M105 (:meth:`sync`) and
        ask again; :data:`SENDING`: not yet."""
        if self.all_accepted:
            return FINISHED
        if self.end_number is None or self.cursor <= self.highest_sent:
            return SENDING
        return SYNC_DUE if self.answered >= len(self.send_number) else SENDING

    # ----------------------------------------------------------- receiving
    def _advance(self, to: int) -> None:
        n = len(self.send_number)
        if to > n:
            to = n
        step = to - self.answered
        self.oks_since_rewind += step if step > 0 else 1
        if step <= 0:
            return
        self.answered = to
        number = self.send_number[to - 1]
        last = self.cursor - 1
        if number > last:
            number = last
        if number > self.confirmed_number:
            self.confirmed_number = number

    def _ran(self, number: int) -> int:
        """Line ``number`` is known to have run: every line before its first copy was read."""
        if number > self.known_number + self.accepted_since + 1:
            self.keep_reserve()             # answers of accepted lines were lost
        self.known_number = number
        self.accepted_since = 0
        if number > self.confirmed_number:
            self.confirmed_number = number
        if self.end_number is not None and number >= self.end_number:
            self.all_accepted = True
        return self.first_seq[number] + 1

    def on_plain_ok(self) -> None:
        """A plain ``ok``."""
        if self.after_refusal:
            self.after_refusal = False
        else:
            self.accepted_since += 1
        self._advance(self.answered + 1)

    def on_plain_oks(self, count: int) -> None:
        """``count`` plain oks read at once: the same as :meth:`on_plain_ok` that
        many times, in one call."""
        to = self.answered + count
        if count <= 0 or to > len(self.send_number):
            for _ in range(count):
                self.on_plain_ok()
            return
        if self.after_refusal:
            self.after_refusal = False
            self.accepted_since += count - 1
        else:
            self.accepted_since += count
        self.oks_since_rewind += count
        number = max(self.send_number[self.answered:to])
        self.answered = to
        last = self.cursor - 1
        if number > last:
            number = last
        if number > self.confirmed_number:
            self.confirmed_number = number

    def on_ok(self, line_number: int | None = None, temperatures: bool = False,
              planner_free: int | None = None, buffer_free: int | None = None) -> None:
        """An ``ok`` (``ok N<n> P<p> B<b>`` with ADVANCED_OK, ``ok <n>`` from Repetier,
        ``ok T:...`` with temperatures)."""
        if line_number is None and not temperatures:
            if buffer_free is not None:
                self._note_counts(planner_free, buffer_free)
            self.on_plain_ok()
            return
        self.after_refusal = False
        to = self.answered + 1
        if temperatures:
            # The first M105 numbered above what is known to have run, and the
            # accepted lines answered since.
            floor = self.known_number + self.accepted_since
            i = bisect_right(self.m105_numbers, floor)
            if i < len(self.m105_numbers) and self.first_seq[self.m105_numbers[i]] >= 0:
                to = max(to, self._ran(self.m105_numbers[i]))
            else:
                self.accepted_since += 1
        elif 2 <= line_number <= self.highest_sent and self.first_seq[line_number] >= 0:
            first = self._ran(line_number)
            to = max(to, first)
            if buffer_free is not None:
                # The lines queued behind it have left the RX buffer.
                self._note_counts(planner_free, buffer_free)
                queued = self.max_free_b - buffer_free
                self.read = min(max(self.read, first + queued), len(self.send_number))
                if queued > self.most_queued:
                    self.most_queued = queued
        else:
            self.accepted_since += 1
            if buffer_free is not None:
                self._note_counts(planner_free, buffer_free)
        self._advance(to)

    def _note_counts(self, planner_free: int | None, buffer_free: int) -> None:
        self.planner_free, self.buffer_free = planner_free, buffer_free
        if buffer_free > self.max_free_b:
            self.max_free_b = buffer_free

    def on_skip(self, number: int | None) -> None:
        """Repetier's ``skip n``: a line it already has, read and not run (an ok follows)."""
        self.keep_reserve()
        self.after_refusal = True
        if number == BARRIER and self.skips_1 < len(self.sync_seqs):
            self.read = max(self.read, self.sync_seqs[self.skips_1] + 1)
            self.skips_1 += 1

    def lost_its_place(self, number: int | None) -> bool:
        """``Resend: 1`` during a job: the barrier was taken before the job began, so
        the printer's last line is 0 again, which only a reset does (a board
        without a boot banner, or one whose banner was lost). Serving it would
        print the job again."""
        return number == BARRIER

    def on_resend(self, number: int | None) -> None:
        """``Resend: number``; :class:`WindowError` for a line never sent or a resend loop."""
        if number is None:
            return
        self.keep_reserve()
        if not self.resend_has_ok:
            self._advance(self.answered + 1)     # the request is the refused line's answer
        self.after_refusal = True
        top = self.highest_sent
        if number < 1 or number > top + 1:
            raise WindowError(f"printer asked for line {number}, but lines 1..."
                              f"{top} were sent")
        if number == top + 1:
            # The printer has every line sent, and has read one more line since the
            # first copy of the highest (the sync, or a line sent again).
            self.top_resends += 1
            first = self.first_seq[top]
            if first >= 0:
                self.read = min(max(self.read, first + 1 + self.top_resends),
                                len(self.send_number))
            self.cursor = top + 1
            if top > self.confirmed_number:
                self.confirmed_number = top
            if self.end_number is not None and top >= self.end_number:
                self.all_accepted = True
            return
        if number == self.rewind_n and self.oks_since_rewind < self.stale_due:
            return      # most likely an echo of the request already served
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
        # line itself (its ok follows this request: oks_since_rewind starts at -1;
        # without that ok, the request itself was its answer).
        self.stale_due = self.unanswered - (1 if self.resend_has_ok else 0)
        self.oks_since_rewind = -1
        self.cursor = number
        self.confirmed_number = min(self.confirmed_number, number - 1)
