"""What the held-out-accuracy benchmarks share: opening reconstructor files and a dataset,
the large-screen split of the probes and their per-bin means."""

from __future__ import annotations

import sys

import numpy as np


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
    parser.add_argument("--data", default="data/bench",
                        help="dataset directory (rtcd dataset; default data/bench)")
    parser.add_argument("--n", type=int, default=n, help="held-out frames used")
    parser.add_argument("--seed", type=int, default=seed, help="seed of the subset")


def predict_frames(model, name: str, data, indices, prog: str):
    """Reconstructions (N, n_modes) by ``model`` (file ``name``) of the dataset frames
    ``indices``, each preprocessed as the model says, or ``None`` after printing,
    prefixed with ``prog``, that its modes do not match the data's."""
    from models.evaluate import images_of, predict, preprocessor_for
    if model.n_modes != data.n_modes:
        print(f"{prog}: {name} has {model.n_modes} modes, the data {data.n_modes}",
              file=sys.stderr)
        return None
    # with the set's dark where it has one, as the loop subtracts the camera's own
    return predict(model, images_of(data, indices, preprocessor_for(model, data)))


def large_screen_split(data, threshold_nm: float, n_test: int, seed: int, min_train: int = 1):
    """(train, test, size): the training-split and at most ``n_test`` test-split indices
    (drawn with ``seed + 1``) of the screens of at least ``threshold_nm``, and every
    screen's modal RMS. The probes (capacity, refinement) train and score on these.
    ValueError when fewer than ``min_train`` training or no test screens qualify."""
    from models.dataset import split_indices
    train_idx, _, test_idx = split_indices(len(data), seed=0)
    size = np.linalg.norm(data.coeffs, axis=1)
    train_idx = train_idx[size[train_idx] >= threshold_nm]
    test_idx = test_idx[size[test_idx] >= threshold_nm]
    rng = np.random.default_rng(seed + 1)
    test_idx = np.sort(rng.choice(test_idx, min(n_test, len(test_idx)), replace=False))
    if len(train_idx) < min_train or len(test_idx) == 0:
        raise ValueError(f"{len(train_idx)} training and {len(test_idx)} test screens of at "
                         f"least {threshold_nm:g} nm")
    return train_idx, test_idx, size


def bin_means(residual, size, edges):
    """Mean residual in each [edges[k], edges[k+1]) bin of ``size`` (None when empty)."""
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (size >= a) & (size < b)
        out.append(round(float(residual[sel].mean()), 2) if sel.any() else None)
    return out
