"""What the held-out-accuracy benchmarks share: opening reconstructor files and a dataset."""

from __future__ import annotations

import sys


def open_models_and_data(files, data_dir: str, prog: str):
    """``(reconstructors, dataset)`` for ``files`` (a list) and ``data_dir``, or ``None``
    after printing what could not be read, prefixed with the script's name ``prog``."""
    from models.dataset import ChunkedDataset
    from models.errors import ModelError
    from models.onnx_backend import load_reconstructor
    try:
        return [load_reconstructor(f) for f in files], ChunkedDataset(data_dir)
    except (ModelError, OSError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
