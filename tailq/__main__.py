"""``python -m tailq``: the ``tailq`` command."""

import sys

from tailq.cli import main

sys.exit(main())
