"""The run loop: watch the inbox, slice in a child, print, deliver outcomes.

Lives here: the service and its parts (watcher, job store, worker, control socket,
outcome delivery) and the configuration loader. May import :mod:`gcode` (the pipeline)
and :mod:`daemon.link` (the printer link); never :mod:`daemon.cli`.
"""
