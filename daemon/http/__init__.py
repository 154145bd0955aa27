"""The HTTP face of the daemon: the web dashboard, a native JSON API and the
OctoPrint-compatible upload API that desktop slicers speak (:mod:`daemon.http.server`).

A face of the run loop, like the command line: it may import the run loop
(:mod:`daemon`), the printer link's pure protocol functions and the pipeline;
the run loop never imports it (``slicerd run`` adds it to ``Service.faces``).
It reads and changes the daemon only through the request API the Unix control
socket uses too (:class:`daemon.commands.Commands`, its records in
:mod:`daemon.api`).
"""
