"""`python -m app.cli ...`: the softarm command (the twin supervisor starts the twin so)."""

import sys

from app.cli.command import main

sys.exit(main())
