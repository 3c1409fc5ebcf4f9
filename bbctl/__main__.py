"""``python -m bbctl``: the command line (see `bbctl.cli`)."""

import sys

from bbctl.cli import main

sys.exit(main())
