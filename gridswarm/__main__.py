"""``python -m gridswarm``: the ``gridswarm`` command."""

import sys

from gridswarm.app.cli import main

sys.exit(main())
