"""Descriptions shared by every reconstructor file: mode basis and provenance.

A reconstructor file (linear ``.npz`` or CNN ``.onnx``) names the modal basis
its coefficients refer to, so the loop can refuse a model whose modes do not
match its mode-to-command matrix. The basis is described by a plain dict::

    {"basis": "fourier", "n_modes": 1000, "units": "nm",
     "m2c_sha256": "9f2c..."}    # optional

``units`` is always ``"nm"``: coefficients are nm RMS of wavefront per mode.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json

import numpy as np

__all__ = ["MODE_UNITS", "matrix_sha256", "mode_description", "check_mode_description",
           "encode_array", "decode_array",
           "to_json", "utc_now"]

#: Units of every modal coefficient produced or consumed by rtcd models.
MODE_UNITS = "nm"


def matrix_sha256(matrix: np.ndarray) -> str:
    """SHA-256 of a matrix, independent of its dtype and memory layout.

    The digest covers the ASCII shape (``"rows,cols;"``) followed by the
    values as little-endian float64 in C order, so a float32 and a float64
    copy of the same matrix hash alike.
    """
    m = np.ascontiguousarray(np.asarray(matrix), dtype="<f8")
    h = hashlib.sha256((",".join(str(n) for n in m.shape) + ";").encode("ascii"))
    h.update(m.tobytes())
    return h.hexdigest()


def mode_description(basis: str, n_modes: int, m2c: np.ndarray | None = None,
                     m2c_sha256: str | None = None) -> dict:
    """Build a mode description dict.

    Parameters
    ----------
    basis : str
        Name of the modal basis, e.g. ``"fourier"``.
    n_modes : int
        Number of modes reconstructed.
    m2c : ndarray, optional
        Mode-to-command matrix; its :func:`matrix_sha256` is recorded.
    m2c_sha256 : str, optional
        A digest computed beforehand (ignored when ``m2c`` is given).
    """
    d = {"basis": str(basis), "n_modes": int(n_modes), "units": MODE_UNITS}
    if m2c is not None:
        d["m2c_sha256"] = matrix_sha256(m2c)
    elif m2c_sha256 is not None:
        d["m2c_sha256"] = str(m2c_sha256)
    return d


def check_mode_description(d, n_modes: int) -> dict:
    """Validate a mode description against the model's number of outputs.

    Raises
    ------
    ValueError
        Naming the missing key or the inconsistent value.
    """
    if not isinstance(d, dict):
        raise ValueError(f"mode description must be a dict, got {type(d).__name__}")
    for key in ("basis", "n_modes", "units"):
        if key not in d:
            raise ValueError(f"mode description lacks {key!r}")
    if d["n_modes"] != n_modes:
        raise ValueError(
            f"mode description says n_modes={d['n_modes']} but the model has {n_modes} outputs")
    if d["units"] != MODE_UNITS:
        raise ValueError(f"mode units must be {MODE_UNITS!r}, got {d['units']!r}")
    return d


def _default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def to_json(obj) -> str:
    """JSON text of ``obj``; numpy scalars and arrays become plain numbers/lists."""
    return json.dumps(obj, default=_default, sort_keys=True, allow_nan=False)


def utc_now() -> str:
    """Current time as an ISO 8601 UTC string (for ``created`` fields)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def encode_array(array: np.ndarray) -> dict:
    """JSON-able exact encoding of a float32 array (for e.g. a dark frame)."""
    import base64
    a = np.ascontiguousarray(array, dtype="<f4")
    return {"shape": list(a.shape), "dtype": "float32",
            "data_base64": base64.b64encode(a.tobytes()).decode("ascii")}


def decode_array(d: dict) -> np.ndarray:
    """Inverse of :func:`encode_array`; raises ValueError on a malformed dict."""
    import base64
    import binascii
    try:
        shape = tuple(int(n) for n in d["shape"])
        if d["dtype"] != "float32":
            raise ValueError(f"unsupported dtype {d['dtype']!r}")
        raw = base64.b64decode(d["data_base64"], validate=True)
    except (KeyError, TypeError, binascii.Error) as exc:
        raise ValueError(f"malformed encoded array ({exc})") from None
    a = np.frombuffer(raw, dtype="<f4")
    if a.size != int(np.prod(shape)):
        raise ValueError(f"encoded array holds {a.size} values, shape {shape} needs "
                         f"{int(np.prod(shape))}")
    return a.reshape(shape).astype(np.float32)
