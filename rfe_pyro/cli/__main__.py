"""``python -m rfe_pyro.cli``: the ``rfe`` command."""

import sys

from . import main

sys.exit(main())
