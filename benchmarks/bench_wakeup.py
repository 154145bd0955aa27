"""What a wake-up costs on this machine before the host does anything: the floor under
``bench_serial.py``'s host CPU per line.

    python benchmarks/bench_wakeup.py [--wakeups N] [--period-ms MS ...]

Three loops, each ``--wakeups`` times (default 1,000) at each period (default 6.6 ms,
two sliced-job lines of 38 bytes at 115200 baud, the coalesced wait of
the compiled steady state, ``daemon.link.steady``; and 3.0 ms, the same at 250000), CPU time
(``time.process_time``) per wake-up:

- ``select``: ``select.select`` on a pipe with a timeout, nothing else (the sleep);
- ``sleep``: ``time.sleep`` (``clock_nanosleep``), for comparison;
- ``pty``: the host's system calls and nothing of its Python: the sleep, a ``read`` of
  what a peer answered on a pseudo-terminal and a ``write`` of 76 bytes (two lines) to
  it; the peer (a child process) answers each write with ``ok\\nok\\n``, as the virtual
  printer does.

Each figure is printed with the load average before and after it, and the voluntary
context switches per wake-up (1.00: every wait slept).
"""

from __future__ import annotations

import argparse
import os
import pty
import resource
import select
import sys
import time
import tty

LINES = b"N1234 G1 X101.234 Y98.765 E0.01234*71\n" * 2      # two 38-byte numbered lines


def load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def peer(fd: int) -> None:
    """The other end: two oks for every write that came."""
    while True:
        try:
            data = os.read(fd, 4096)
        except OSError:
            os._exit(0)
        if not data:
            os._exit(0)
        os.write(fd, b"ok\nok\n" * max(1, len(data) // len(LINES)))


def measure(kind: str, period_s: float, wakeups: int) -> None:
    wake_r, wake_w = os.pipe()
    child = master = port = -1
    if kind == "pty":
        master, port = pty.openpty()
        tty.setraw(port)
        tty.setraw(master)
        child = os.fork()
        if child == 0:
            os.close(port)
            peer(master)
        os.close(master)
        os.set_blocking(port, False)
    before = load()
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = time.process_time()
    wake = [wake_r]
    for _ in range(wakeups):
        if kind == "sleep":
            time.sleep(period_s)
            continue
        select.select(wake, (), (), period_s)
        if kind == "pty":
            try:
                os.read(port, 4096)
            except BlockingIOError:
                pass
            os.write(port, LINES)
    cpu = time.process_time() - cpu
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    if child > 0:
        os.close(port)
        os.kill(child, 9)
        os.waitpid(child, 0)
    os.close(wake_r)
    os.close(wake_w)
    print(f"{kind:6s} {1e3 * period_s:4.1f} ms: {1e6 * cpu / wakeups:5.1f} us CPU a wake-up "
          f"(user {1e6 * (r1.ru_utime - r0.ru_utime) / wakeups:4.1f}, system "
          f"{1e6 * (r1.ru_stime - r0.ru_stime) / wakeups:4.1f}); "
          f"{(r1.ru_nvcsw - r0.ru_nvcsw) / wakeups:.2f} voluntary switches a wake-up; "
          f"{before} -> {load()}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wakeups", type=int, default=1000)
    parser.add_argument("--period-ms", type=float, nargs="+", default=[6.6, 3.0])
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; {load()}")
    for period_ms in args.period_ms:
        for kind in ("select", "sleep", "pty"):
            measure(kind, period_ms / 1000.0, args.wakeups)
    return 0


if __name__ == "__main__":
    sys.exit(main())
