"""Shared setup for the models tests: one torch thread, repo on the path."""

import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

try:  # torch is optional: only the training/export tests need it
    import torch
except ImportError:  # pragma: no cover - exercised where torch is absent
    torch = None
else:
    torch.set_num_threads(1)
