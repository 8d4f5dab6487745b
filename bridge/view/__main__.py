"""``python -m bridge.view --serve SPEC``: the view process, started by ``View``."""

import sys

from bridge.view.server import main

sys.exit(main())
