"""``python -m bbd``: the daemon (see `bbd.daemon`)."""

import sys

from bbd.daemon import main

sys.exit(main())
