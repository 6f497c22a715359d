"""Regression tests of issue 11's findings (one module per area). They import the service
helpers of tests/_service_support.py, so the parent folder goes on the import path."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
