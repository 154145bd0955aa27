"""The two kinds of error (see STYLE.md).

:class:`InputError` is the user's: a broken file, a model that does not fit,
a bad option. Its message is one line that names the file and what is wrong;
the CLI prints it and exits 2, the daemon fails that one job and carries on.
Anything else is a bug and keeps its traceback.
"""


class InputError(ValueError):
    """Bad input: one line, shown to the user as is."""

    exit_status = 2
