"""The printer link: the serial protocol, the streaming host and the virtual printer.

Both ends of the wire live here, each usable alone. May import only itself and the
shared vocabulary :mod:`gcode.errors` / :mod:`gcode.settings` (and :mod:`gcode.compiled`,
numba's cache directory, for the compiled steady state :mod:`daemon.link.steady`); never the pipeline's
stages, the run loop (:mod:`daemon`) or the command line (:mod:`daemon.cli`).
"""
