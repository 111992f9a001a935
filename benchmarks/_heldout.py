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


def add_held_out_arguments(parser, n: int, seed: int) -> None:
    """The dataset and subset options every held-out benchmark takes."""
    parser.add_argument("--data", default="data/bench", help="dataset directory (rtcd dataset)")
    parser.add_argument("--n", type=int, default=n, help="held-out frames used")
    parser.add_argument("--seed", type=int, default=seed, help="seed of the subset")


def predict_frames(model, name: str, data, indices, prog: str):
    """Reconstructions (N, n_modes) by ``model`` (file ``name``) of the dataset frames
    ``indices``, each preprocessed as the model says, or ``None`` after printing,
    prefixed with ``prog``, that its modes do not match the data's."""
    from models.evaluate import images_of, predict
    from models.preprocess import Preprocessor
    if model.n_modes != data.n_modes:
        print(f"{prog}: {name} has {model.n_modes} modes, the data {data.n_modes}",
              file=sys.stderr)
        return None
    return predict(model, images_of(data, indices, Preprocessor(model.preprocess_params,
                                                                data.frame_shape)))
