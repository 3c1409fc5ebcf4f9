"""The docs' examples (docs/examples/*.py) are importable as robot files name
them (``handler = "sweep:Sweep"``), as with PYTHONPATH=docs/examples."""

from __future__ import annotations

import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "docs" / "examples"
if str(EXAMPLES) not in sys.path:
    sys.path.insert(0, str(EXAMPLES))
