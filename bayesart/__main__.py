"""``python -m bayesart``: the ``bayesart`` command line."""

import sys

from .cli import main

sys.exit(main())
