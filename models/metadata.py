"""Descriptions shared by every reconstructor file: mode basis and provenance.

A reconstructor file (linear ``.npz`` or CNN ``.onnx``) names the modal basis
its coefficients refer to, so the loop can refuse a model whose modes do not
match its mode-to-command matrix. The basis is described by a plain dict::

    {"basis": "fourier", "n_modes": 1000, "units": "nm",
     "m2c_sha256": "9f2c...",            # optional
     "m2c_fingerprint": [[...], ...]}    # optional: n_modes x 4 projections

The SHA-256 identifies one matrix exactly, but the same basis built two ways
(e.g. the first 1000 rows of a 1600-mode basis and a 1000-mode one) differs in
the last bits and hashes differently. The fingerprint is what the loop
compares: each mode's projections on four fixed pseudo-random actuator
patterns, equal within a relative 1e-4 for the same basis and far apart for
another one (other modes, another order, another normalisation).

``units`` is always ``"nm"``: coefficients are nm RMS of wavefront per mode.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json

import numpy as np

__all__ = ["MODE_UNITS", "file_sha256", "matrix_sha256", "basis_fingerprint", "fingerprint_mismatch",
           "fingerprints_mismatch", "basis_identity_mismatch", "without_basis_identity",
           "mode_description", "check_mode_description",
           "encode_array", "decode_array",
           "to_json", "utc_now"]

#: Units of every modal coefficient produced or consumed by rtcd models.
MODE_UNITS = "nm"


def file_sha256(path) -> str | None:
    """The sha256 of a file's bytes (hex), None when it cannot be read."""
    try:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()
    except OSError:
        return None


def load_npy_sha256(path) -> tuple[np.ndarray, str]:
    """``(array, sha256 hex of the file)`` of a .npy file, both from one read of its
    bytes (so the digest names the very array loaded, even if the file is replaced in
    between). OSError / ValueError as ``open`` and ``numpy.load`` raise them."""
    import io
    with open(path, "rb") as f:
        raw = f.read()
    return np.load(io.BytesIO(raw), allow_pickle=False), hashlib.sha256(raw).hexdigest()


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


FINGERPRINT_PROBES = 4
FINGERPRINT_SEED = 20261216
FINGERPRINT_RTOL = 1e-4


def _probes(n_actuators: int) -> np.ndarray:
    return np.random.default_rng(FINGERPRINT_SEED).standard_normal(
        (n_actuators, FINGERPRINT_PROBES))


def basis_fingerprint(m2c: np.ndarray) -> list:
    """Per mode, the projections of its row of ``m2c`` (modes x actuators) on
    :data:`FINGERPRINT_PROBES` fixed pseudo-random actuator patterns: a list of
    ``n_modes`` lists, rounded to 7 significant digits."""
    m = np.asarray(m2c, dtype=np.float64)
    if m.ndim != 2:
        raise ValueError(f"m2c must be 2-D (modes, actuators), got shape {m.shape}")
    p = m @ _probes(m.shape[1])
    return [[float(f"{v:.7g}") for v in row] for row in p]


def fingerprint_mismatch(fingerprint, m2c: np.ndarray) -> str | None:
    """None when ``fingerprint`` (from :func:`basis_fingerprint`) describes the same
    modes as ``m2c``; else a sentence saying how they differ."""
    m = np.asarray(m2c, dtype=np.float64)
    return _fingerprints_differ(fingerprint, m @ _probes(m.shape[1]), "the model's",
                                "the loop's m2c has", "the loop's")


def fingerprints_mismatch(fingerprint, other) -> str | None:
    """None when two fingerprints (from :func:`basis_fingerprint`) describe the same
    modes, to :data:`FINGERPRINT_RTOL` of the largest projection (two builds of one
    basis, rounded differently by another numpy or BLAS, hash differently but match
    here); else a sentence saying how they differ."""
    try:
        ours = np.asarray(other, dtype=np.float64)
    except (TypeError, ValueError):
        return "the other m2c_fingerprint is not a table of numbers"
    if ours.ndim != 2 or ours.shape[1] != FINGERPRINT_PROBES:
        return "the other m2c_fingerprint is not a table of numbers"
    return _fingerprints_differ(fingerprint, ours, "one", "the other covers", "the other's")


def _fingerprints_differ(fingerprint, ours: np.ndarray, whose: str, other_has: str,
                         others: str) -> str | None:
    try:
        fp = np.asarray(fingerprint, dtype=np.float64)
    except (TypeError, ValueError):
        return f"{whose} m2c_fingerprint is not a table of numbers"
    if fp.ndim != 2 or fp.shape != ours.shape:
        return (f"{whose} fingerprint covers {fp.shape[0] if fp.ndim else 0} modes, "
                f"{other_has} {ours.shape[0]}")
    scale = max(float(np.abs(ours).max()) if ours.size else 0.0, 1e-30)
    err = np.abs(fp - ours).max(axis=1) / scale
    bad = np.flatnonzero(err > FINGERPRINT_RTOL)
    if bad.size == 0:
        return None
    return (f"{bad.size} of its {ours.shape[0]} modes are not {others} (the first is mode "
            f"{bad[0]}, off by {err[bad[0]]:.2g} of the largest projection)")


def basis_identity_mismatch(a: dict, b: dict) -> str | None:
    """Whether two descriptions (a dataset chunk's geometry, a model's modes) name the
    same modes: by their ``m2c_fingerprint`` where both have one (tolerant to
    rounding), else by their ``m2c_sha256``. None when they match, else why not."""
    fa, fb = a.get("m2c_fingerprint"), b.get("m2c_fingerprint")
    if fa is not None and fb is not None:
        return fingerprints_mismatch(fa, fb)
    if a.get("m2c_sha256") != b.get("m2c_sha256"):
        return "their m2c hashes differ (and one has no fingerprint to compare)"
    return None


def without_basis_identity(description: dict) -> dict:
    """``description`` less its basis identity (``m2c_sha256``, ``m2c_fingerprint``),
    which :func:`basis_identity_mismatch` compares apart: two builds of one basis may
    round differently and hash differently."""
    return {k: v for k, v in description.items() if k not in ("m2c_sha256", "m2c_fingerprint")}


def mode_description(basis: str, n_modes: int, m2c: np.ndarray | None = None,
                     m2c_sha256: str | None = None, m2c_fingerprint=None) -> dict:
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
    m2c_fingerprint : list, optional
        A :func:`basis_fingerprint` computed beforehand (ignored when ``m2c``
        is given).
    """
    d = {"basis": str(basis), "n_modes": int(n_modes), "units": MODE_UNITS}
    if m2c is not None:
        d["m2c_sha256"] = matrix_sha256(m2c)
        d["m2c_fingerprint"] = basis_fingerprint(m2c)
    else:
        if m2c_sha256 is not None:
            d["m2c_sha256"] = str(m2c_sha256)
        if m2c_fingerprint is not None:
            d["m2c_fingerprint"] = m2c_fingerprint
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


def frame_shape_problem(frame_shape, shape) -> str | None:
    """Why a model trained on ``frame_shape`` frames (its metadata; None when unknown)
    should not read frames of ``shape``, or None."""
    if frame_shape is None:
        return None
    if [int(n) for n in frame_shape] != [int(n) for n in shape]:
        return (f"it was trained on {[int(n) for n in frame_shape]} frames, these are "
                f"{[int(n) for n in shape]} (its crops would fall on other pixels)")
    return None


def model_data_mismatch(modes: dict | None, frame_shape, data_shape,
                        geometry: dict | None) -> str | None:
    """Why a model (its mode description and training frame shape) and a dataset (its
    frame shape and geometry) do not go together, or None; what either side does not
    record is not compared."""
    problem = frame_shape_problem(frame_shape, data_shape)
    if problem:
        return problem
    modes, geometry = modes or {}, geometry or {}

    def known(b):
        return b not in (None, "", "unknown")
    if known(modes.get("basis")) and known(geometry.get("basis")) \
            and modes["basis"] != geometry["basis"]:
        return (f"its modes are {modes['basis']!r}, the data's {geometry['basis']!r}")
    ours, theirs = modes.get("m2c_fingerprint"), geometry.get("m2c_fingerprint")
    if ours is not None and theirs is not None:
        a, b = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
        scale = max(float(np.abs(b).max(initial=0.0)), 1e-30)
        if a.shape != b.shape or float(np.abs(a - b).max(initial=0.0)) / scale > FINGERPRINT_RTOL:
            return "its modes are not the data's (their m2c fingerprints differ)"
    return None
