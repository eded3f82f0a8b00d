"""``python -m rfe_pyro.cli``: the ``rfe`` command."""

import sys

from rfe_pyro.cli import main

sys.exit(main())
