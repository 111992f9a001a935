"""Give a reconstructor file the basis fingerprint of the loop's mode-to-command matrix.

rtcd refuses, at start and on a swap, a model whose modes are not the rows
of ``controller.m2c``, by the model's ``m2c_fingerprint`` (see
:mod:`models.metadata`). A file made before fingerprints existed, or from a
dataset that did not carry one, has only the SHA-256 of its training matrix,
which another build of the same basis does not reproduce (the last bits
differ), so the loop can check no more than its number of modes.

``python -m models.fingerprint MODEL M2C.npy OUT`` writes OUT: MODEL (an
rtcd CNN ``.onnx`` or linear ``.npz``) with the fingerprint of ``M2C`` added
to its mode description, everything else unchanged (the SHA-256 of the
training matrix is kept). Use it with the m2c the model was trained for
(for the simulated twin, ``build/sim/m2c.npy``); the loop then refuses the
model under any other basis. Refused, with nothing written: an m2c whose
number of rows is not the model's number of modes, and a model that carries
a fingerprint already (the output says whether it is ``M2C``'s).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from .errors import ModelError, check_out_file
from .metadata import basis_fingerprint, fingerprint_mismatch, matrix_sha256, mode_description

__all__ = ["add_fingerprint"]


def add_fingerprint(src: str, dst: str, m2c: np.ndarray) -> dict:
    """Write ``dst``: the reconstructor ``src`` with ``m2c``'s basis fingerprint.

    Returns ``{"n_modes", "sha256_matches"}``: whether ``src``'s recorded
    ``m2c_sha256`` is that of ``m2c`` itself (False for another build of the
    basis, or when ``src`` records none).

    Raises
    ------
    ModelError
        ``src`` does not load, ``m2c`` does not have one row per mode, or
        ``src`` already has a fingerprint.
    """
    from .onnx_backend import load_reconstructor
    src, dst = os.fspath(src), os.fspath(dst)
    model = load_reconstructor(src)
    modes = dict(model.describe()["modes"])
    m2c = np.asarray(m2c)
    if not np.issubdtype(m2c.dtype, np.number) or np.iscomplexobj(m2c) \
            or not np.all(np.isfinite(m2c)) or not np.any(m2c):
        raise ModelError(f"the m2c must hold finite real numbers, not all zero (dtype "
                         f"{m2c.dtype})")
    if m2c.ndim != 2 or m2c.shape[0] != model.n_modes:
        raise ModelError(f"{src}: {model.n_modes} modes; the m2c has shape {m2c.shape}, "
                         f"expected ({model.n_modes}, n_actuators)")
    if modes.get("m2c_fingerprint") is not None:
        problem = fingerprint_mismatch(modes["m2c_fingerprint"], m2c)
        raise ModelError(f"{src} has a basis fingerprint already ("
                         + ("it is this m2c's" if problem is None else
                            f"not this m2c's: {problem}") + "); nothing written")
    new_modes = mode_description(modes.get("basis", "unknown"), model.n_modes,
                                 m2c_sha256=modes.get("m2c_sha256"),
                                 m2c_fingerprint=basis_fingerprint(m2c))
    tmp = dst + ".tmp" + os.path.splitext(dst)[1]
    try:
        if model.kind == "onnx":
            _write_onnx(src, tmp, new_modes)
        else:
            _write_linear(src, model, tmp, new_modes)
        again = load_reconstructor(tmp)
        if fingerprint_mismatch(again.describe()["modes"].get("m2c_fingerprint"), m2c):
            raise ModelError(f"{dst}: the fingerprint did not survive writing; nothing written")
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    os.replace(tmp, dst)
    return {"n_modes": model.n_modes,
            "sha256_matches": modes.get("m2c_sha256") == matrix_sha256(m2c)}


def _write_onnx(src: str, dst: str, modes: dict) -> None:
    import onnx
    from .metadata import to_json
    from .onnx_backend import METADATA_PREFIX
    proto = onnx.load(src)
    key = METADATA_PREFIX + "modes"
    entry = next((p for p in proto.metadata_props if p.key == key), None)
    if entry is None:        # load_reconstructor has read it: cannot happen for a valid file
        raise ModelError(f"{src}: no {key} metadata")
    entry.value = to_json(modes)
    onnx.save_model(proto, dst, save_as_external_data=False)


def _write_linear(src: str, model, dst: str, modes: dict) -> None:
    """``model`` (loaded from ``src``) saved with ``modes``, its matrix in the file's dtype."""
    with np.load(src, allow_pickle=False) as data:
        matrix_dtype = data["R"].dtype       # float16 when models.compact made it
    model.modes = dict(modes)
    model.save(dst, matrix_dtype=matrix_dtype)


def main(argv=None) -> int:
    """``python -m models.fingerprint MODEL M2C.npy OUT``."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m models.fingerprint",
                                description="add the loop's basis fingerprint to a "
                                            "reconstructor file")
    p.add_argument("model", help="an rtcd CNN (.onnx) or linear model (.npz)")
    p.add_argument("m2c", help="the mode-to-command matrix it was trained for (.npy, "
                               "one row per mode)")
    p.add_argument("out", help="the file to write")
    args = p.parse_args(argv)
    try:
        check_out_file(args.out, args.model, args.m2c)
    except ValueError as exc:
        p.error(str(exc))
    from rtc.config import ConfigError, _load_npy
    try:
        m2c = _load_npy("m2c", args.m2c)
    except ConfigError as exc:
        p.error(f"{args.m2c}: {exc.expected}")
    try:
        print(json.dumps(add_fingerprint(args.model, args.out, m2c)))
    except (ModelError, OSError) as exc:
        print(f"models.fingerprint: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.fingerprint"))
