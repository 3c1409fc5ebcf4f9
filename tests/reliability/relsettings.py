"""Settings of the reliability suite (a module of its own: test files that
import names from `conftest` get whichever conftest was imported first)."""

import os

#: seconds of mixed load in the soak test; BBD_SOAK_SECONDS=60 for the long run
SOAK_SECONDS = float(os.environ.get("BBD_SOAK_SECONDS", "15"))
