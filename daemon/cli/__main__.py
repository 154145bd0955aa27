"""``python -m daemon.cli``: the same as the ``slicerd`` command."""

import sys

from daemon.cli import main

sys.exit(main())
