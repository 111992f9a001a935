"""Start an rtcd for a benchmark, wait until every process runs, stop it."""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from rtc.launch import start, stop  # noqa: E402,F401
