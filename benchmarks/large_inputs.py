"""Where the large-wavefront residual is: by power-law index and by mode group.

On the held-out frames of a dataset whose input modal RMS is in ``--bin``
(default 430-600 nm, the accuracy target's bin), for each reconstructor:

- by the screen's PSD power-law index (the chunks' ``psd_index``, drawn in
  [-3, -1] by `rtcd dataset`), in ``--index-edges`` groups: the mean
  residual RMS and its mean ratio to the input RMS. Steep spectra put the
  wavefront into a few low-order modes; flat ones spread it over all modes.
- by groups of modes (``--mode-edges``, in the basis order: lowest spatial
  frequencies first): the mean RMS of the input and of the residual in
  each group.

Prints one JSON object: ``{"bin_nm", "count", "mean_input_nm", "psd_index":
{"edges", "count", "models": {"<file>": {"residual_nm", "ratio"}}} (null
when the chunks carry no ``psd_index``), "mode_groups": {"edges",
"input_nm", "models": {"<file>": [residual_nm per group]}}, "seconds"}``.

    python benchmarks/large_inputs.py --data data/bench models/shipped/cnn.onnx \\
        models/shipped/linear.npz
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(_HERE, ".."), _HERE]       # the repository; benchmarks/_heldout


def chunk_field(data, name: str):
    """A per-frame field of every chunk (e.g. ``psd_index``) as one array, or None when a
    chunk lacks it."""
    parts = []
    for path in data.files:
        with np.load(path) as z:
            if name not in z.files:
                return None
            parts.append(np.asarray(z[name], dtype=np.float64).reshape(-1))
    out = np.concatenate(parts)
    return out if len(out) == len(data) else None


def group_means(values, keys, edges):
    """Mean of ``values`` for ``keys`` in each [edges[k], edges[k+1]) (the last edge
    included); None for an empty group."""
    out = []
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (keys >= a) & ((keys < b) | ((k == len(edges) - 2) & (keys == b)))
        out.append(round(float(values[sel].mean()), 3) if sel.any() else None)
    return out


def main(argv=None) -> int:
    from _heldout import add_held_out_arguments, open_models_and_data, predict_frames
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+", help="reconstructors (.onnx or linear .npz)")
    add_held_out_arguments(p, n=25000, seed=0)
    p.add_argument("--bin", type=float, nargs=2, default=[430.0, 600.0], metavar=("LO", "HI"),
                   help="input modal RMS range of the frames used (nm)")
    p.add_argument("--index-edges", type=float, nargs="+", default=[-3, -2.5, -2, -1.5, -1])
    p.add_argument("--mode-edges", type=int, nargs="+", default=[0, 10, 50, 200, 1000])
    args = p.parse_args(argv)
    if not args.bin[0] < args.bin[1] or sorted(args.mode_edges) != args.mode_edges:
        p.error("--bin needs LO < HI and --mode-edges increasing")
    from models.evaluate import held_out_sample

    t0 = time.perf_counter()
    opened = open_models_and_data(args.files, args.data, "large_inputs")
    if opened is None:
        return 1
    models, data = dict(zip(args.files, opened[0])), opened[1]
    if args.mode_edges[-1] > data.n_modes:
        p.error(f"--mode-edges go to {args.mode_edges[-1]}, the data has {data.n_modes} modes")
    idx = held_out_sample(data, args.n, args.seed)
    size = np.linalg.norm(data.coeffs[idx], axis=1)
    idx = idx[(size >= args.bin[0]) & (size < args.bin[1])]
    if len(idx) == 0:
        print(f"large_inputs: no held-out frame between {args.bin[0]:g} and {args.bin[1]:g} nm",
              file=sys.stderr)
        return 1
    true = data.coeffs[idx].astype(np.float64)
    inp = np.linalg.norm(true, axis=1)
    psd = chunk_field(data, "psd_index")
    groups = list(zip(args.mode_edges[:-1], args.mode_edges[1:]))
    out = {"bin_nm": args.bin, "count": int(len(idx)), "mean_input_nm": round(float(inp.mean()), 2),
           "psd_index": None if psd is None else {
               "edges": args.index_edges,
               "count": [int(c) for c in np.histogram(psd[idx], args.index_edges)[0]],
               "models": {}},
           "mode_groups": {"edges": args.mode_edges, "input_nm": [
               round(float(np.linalg.norm(true[:, a:b], axis=1).mean()), 2) for a, b in groups],
               "models": {}}}
    for f, m in models.items():
        pred = predict_frames(m, f, data, idx, "large_inputs")
        if pred is None:
            return 1
        resid = true - pred
        res = np.linalg.norm(resid, axis=1)
        if psd is not None:
            out["psd_index"]["models"][f] = {
                "residual_nm": group_means(res, psd[idx], args.index_edges),
                "ratio": group_means(res / inp, psd[idx], args.index_edges)}
        out["mode_groups"]["models"][f] = [
            round(float(np.linalg.norm(resid[:, a:b], axis=1).mean()), 2) for a, b in groups]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
