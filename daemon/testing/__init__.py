"""slicerd's virtual printer as a library: hardware-in-the-loop tests for any host.

The stable import path of the virtual printer (docs/testing.md). A printer on a
real pseudo-terminal that answers like a firmware (Marlin 2 by default; every
dialect of :data:`DIALECTS`, or a recorded session replayed), with the faults a
real link has::

    from daemon.testing import virtual_printer

    with virtual_printer(firmware="prusa", time_scale=0) as printer:
        port = printer.path                  # /dev/pts/N: open it with any host
        ...
        printer.wait_for("M104")             # the firmware executed it
        assert printer.temperatures["T"].target_c == 215

:func:`virtual_printer` takes every :class:`PrinterOptions` field by name
(``firmware``, ``baud``, ``bufsize``, ``rx_buffer_size``, ``block_buffer_size``,
``time_scale``, ``advanced_ok``, ``reset_on_open``, ``seed``, the fault rates and
counts, ``replay``/``replay_timing``, ...); the printer it returns
(:class:`VirtualPrinter`) is started and stops when the ``with`` block ends.

With pytest, the ``virtual_printer`` fixture (:mod:`daemon.testing.plugin`,
installed with slicerd) starts them for a test and stops them after it.
"""

from __future__ import annotations

import dataclasses
import os

from daemon.link.dialects import DEFAULT, DIALECTS, Dialect
from daemon.link.replay import Recording, parse_log, recording
from daemon.link.virtual_printer import (Executed, HeaterState, PrinterOptions, PrinterStats,
                                         VirtualPrinter)

__all__ = ["DEFAULT", "DIALECTS", "Dialect", "Executed", "HeaterState", "PrinterOptions",
           "PrinterStats", "Recording", "VirtualPrinter", "options", "parse_log", "recording",
           "virtual_printer"]

_FIELDS = tuple(f.name for f in dataclasses.fields(PrinterOptions))


def options(**values) -> PrinterOptions:
    """Checked :class:`PrinterOptions` from keyword values; ValueError naming an
    unknown name (with the known ones) or a value out of range."""
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ValueError(f"virtual printer: unknown option {', '.join(map(repr, unknown))} "
                         f"(known: {', '.join(_FIELDS)})")
    if "replay" in values and values["replay"]:
        values["replay"] = os.fspath(values["replay"])
    chosen = PrinterOptions(**values)
    chosen.check()
    return chosen


def virtual_printer(*, log_path: str | os.PathLike | None = None,
                    transcript_path: str | os.PathLike | None = None,
                    **values) -> VirtualPrinter:
    """A started virtual printer (a context manager that stops it). ``values``:
    :class:`PrinterOptions` fields; ``log_path`` gets every executed command,
    ``transcript_path`` every line exchanged (slicerd's link log)."""
    printer = VirtualPrinter(options(**values), log_path=log_path,
                             transcript_path=transcript_path)
    printer.start()
    return printer
