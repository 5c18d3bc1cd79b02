"""``python -m grip_lightning.cli`` = the ``grip`` command."""

import sys

from grip_lightning.cli.main import main

sys.exit(main())
