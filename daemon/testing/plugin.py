"""slicerd's pytest plugin: a virtual printer per test (docs/testing.md).

Installed with slicerd (the ``pytest11`` entry point ``slicerd``; ``-p no:slicerd``
turns it off). It gives

- the ``virtual_printer`` fixture: a factory, ``virtual_printer(**options)`` ->
  a started :class:`daemon.testing.VirtualPrinter` (options as for
  :func:`daemon.testing.virtual_printer`); every printer it started is stopped
  after the test;
- the ``firmware`` marker, ``@pytest.mark.firmware("marlin2", "prusa")`` (or
  ``"all"``): the test runs once per dialect, the fixture's printers speak it
  and ``virtual_printer_firmware`` names it;
- the ``virtual_printer`` marker, ``@pytest.mark.virtual_printer(time_scale=0)``:
  the fixture's default options for that test (a module's ``pytestmark``, a
  class's);
- on a failure, a report section per printer with the last lines it exchanged
  (``virtual_printer_report_lines`` in the ini file, 40 by default), in slicerd's
  link log format, so a failing run can be replayed
  (``slicerd virtual-printer --replay``).
"""

from __future__ import annotations

import pytest

from daemon.testing import DEFAULT, DIALECTS, virtual_printer as _start

_PRINTERS = pytest.StashKey[list]()
_REPORT_LINES = "virtual_printer_report_lines"


def pytest_addoption(parser) -> None:
    parser.addini(_REPORT_LINES, "lines of each virtual printer's exchange shown when a test "
                                 "fails (0: none)", default="40")


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "firmware(*names): run the test once per firmware dialect ('all': every "
                   "one); the virtual_printer fixture's printers speak it")
    config.addinivalue_line(
        "markers", "virtual_printer(**options): default options of the virtual_printer "
                   "fixture's printers")


def dialect_names(names) -> list[str]:
    """The ``firmware`` marker's names (``"all"``: every dialect); ValueError for an
    unknown one."""
    chosen: list[str] = []
    for name in names or (DEFAULT,):
        for one in (sorted(DIALECTS) if name == "all" else [name]):
            if one not in DIALECTS:
                raise ValueError(f"@pytest.mark.firmware({name!r}): expected one of "
                                 f"{', '.join(sorted(DIALECTS))} or 'all'")
            if one not in chosen:
                chosen.append(one)
    return chosen


def pytest_generate_tests(metafunc) -> None:
    marker = metafunc.definition.get_closest_marker("firmware")
    if marker is None or "virtual_printer_firmware" not in metafunc.fixturenames:
        return
    names = dialect_names(marker.args)
    metafunc.parametrize("virtual_printer_firmware", names, indirect=True, ids=names)


@pytest.fixture
def virtual_printer_firmware(request) -> str:
    """The dialect of this test's virtual printers (the ``firmware`` marker's)."""
    return getattr(request, "param", DEFAULT)


@pytest.fixture
def virtual_printer(request, virtual_printer_firmware):
    """A factory of started virtual printers, all stopped after the test."""
    started = request.node.stash.setdefault(_PRINTERS, [])
    defaults: dict = {}
    for marker in reversed(list(request.node.iter_markers("virtual_printer"))):
        defaults.update(marker.kwargs)      # the closest marker wins

    def start(**options):
        printer = _start(**{"firmware": virtual_printer_firmware, **defaults, **options})
        started.append(printer)
        return printer

    try:
        yield start
    finally:
        for printer in started:
            printer.stop()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not report.failed:
        return
    printers = item.stash.get(_PRINTERS, None)
    if not printers:
        return
    try:
        lines = int(item.config.getini(_REPORT_LINES))
    except ValueError:
        lines = 40
    if lines <= 0:
        return
    for i, printer in enumerate(printers, 1):
        what = (f"virtual printer {i} ({printer.dialect.name} on {printer.path}): the last "
                f"{lines} lines exchanged")
        if report.when != "call":
            what += f" ({report.when})"
        report.sections.append((what, "\n".join(printer.transcript(lines)) or "(nothing)"))
