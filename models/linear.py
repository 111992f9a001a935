"""Linear reconstructor: regularised least squares on reduced intensities.

The reduced intensities of a preprocessed image (see
:mod:`models.preprocess`) are its valid (pupil) pixels minus those of the
flat-wavefront reference. The reconstruction matrix (paper eq. 2) is

    R = (X^T X + rho I)^-1 X^T Y

with X the reduced intensities (one sample per row) and Y the applied modal
coefficients in nm; it is computed from one SVD of X, so many values of rho
are tried cheaply and the one with the lowest RMS error on held-out data is
kept. A model is stored in one ``.npz`` file (see :meth:`LinearModel.save`).
"""

from __future__ import annotations

import json
import os
import zipfile
from typing import Sequence

import numpy as np

from .errors import ModelError
from .metadata import check_mode_description, to_json, utc_now
from .preprocess import PreprocessParams

__all__ = ["LinearModel", "fit", "estimate_reference", "reconstruction_rms", "FORMAT_NAME",
           "FORMAT_VERSION"]

FORMAT_NAME = "rtcd.linear"
FORMAT_VERSION = 1

_REQUIRED_KEYS = ("format", "format_version", "R", "reference", "valid_mask", "preprocess",
                  "modes", "metadata")


def reconstruction_rms(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """RMS wavefront error of a set of reconstructions, in nm.

    ``sqrt(mean over samples of sum over modes (y_true - y_pred)**2)``: the
    RMS wavefront residual when each mode has unit RMS (coefficients in nm).
    """
    diff = np.asarray(y_true, dtype=np.float64) - np.asarray(y_pred, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


class LinearModel:
    """A linear reconstructor ready to run.

    Parameters
    ----------
    R : ndarray of shape (n_valid_pixels, n_modes)
        Reconstruction matrix, nm per unit of normalised intensity (stored
        float32).
    reference : ndarray of shape (4, S, S)
        Preprocessed image of a flat wavefront.
    valid_mask : ndarray of shape (4, S, S) bool
        Pupil pixels used by the reconstruction, in C order.
    preprocess_params : PreprocessParams
        The preprocessing the images must have gone through.
    modes : dict
        Mode description (see :mod:`models.metadata`), units ``"nm"``.
    metadata : dict, optional
        Free-form JSON-serialisable provenance (rho, rho scan, data used...).

    Raises
    ------
    ValueError
        If shapes, dtypes or values are inconsistent or not finite.
    """

    kind = "linear"

    def __init__(self, R: np.ndarray, reference: np.ndarray, valid_mask: np.ndarray,
                 preprocess_params: PreprocessParams, modes: dict,
                 metadata: dict | None = None):
        size = preprocess_params.crop_size
        shape = (4, size, size)
        R = np.asarray(R)
        reference = np.asarray(reference)
        valid_mask = np.asarray(valid_mask)
        if valid_mask.dtype != np.bool_ or valid_mask.shape != shape:
            raise ValueError(f"valid_mask must be bool of shape {shape}, "
                             f"got {valid_mask.dtype} {valid_mask.shape}")
        n_valid = int(valid_mask.sum())
        if n_valid == 0:
            raise ValueError("valid_mask selects no pixel")
        if reference.shape != shape:
            raise ValueError(f"reference must have shape {shape}, got {reference.shape}")
        if R.ndim != 2 or R.shape[0] != n_valid or R.shape[1] < 1:
            raise ValueError(f"R must have shape (n_valid_pixels={n_valid}, n_modes), "
                             f"got {R.shape}")
        for name, arr in (("R", R), ("reference", reference)):
            if not np.issubdtype(arr.dtype, np.floating):
                raise ValueError(f"{name} must be floating point, got {arr.dtype}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains non-finite values")
        check_mode_description(modes, R.shape[1])
        self.R = np.ascontiguousarray(R, dtype=np.float32)
        self.reference = np.ascontiguousarray(reference, dtype=np.float32)
        self.valid_mask = np.ascontiguousarray(valid_mask)
        self.preprocess_params = preprocess_params
        self.modes = dict(modes)
        self.metadata = dict(metadata or {})
        self._indices = np.flatnonzero(self.valid_mask)
        self._reference_valid = self.reference.reshape(-1)[self._indices]
        # (n_modes, n_valid), rows contiguous, for the float32 product; made when first
        # needed: at int8 it is never made (a 36 MB transposing copy, 70 ms of a swap's load)
        self._R_t = None
        self._reduced = np.empty(n_valid, dtype=np.float32)
        self._int8 = None
        self.precision = "float32"
        self._image_shape = shape
        self.path: str | None = None  # set by load()

    @property
    def n_modes(self) -> int:
        """Number of modal coefficients produced."""
        return self.R.shape[1]

    @property
    def n_valid_pixels(self) -> int:
        """Number of pupil pixels used."""
        return self.R.shape[0]

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """Shape of the preprocessed image expected by :meth:`apply`."""
        return self._image_shape

    def apply(self, image4: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Reconstruct one preprocessed image (no allocation when ``out`` given).

        Parameters
        ----------
        image4 : ndarray of shape (4, S, S) float32, C-contiguous
            Output of :class:`models.preprocess.Preprocessor`.
        out : ndarray of shape (n_modes,) float32, optional

        Returns
        -------
        ndarray of shape (n_modes,) float32
            Modal coefficients in nm.
        """
        if image4.shape != self._image_shape:
            raise ValueError(f"image shape {image4.shape} differs from {self._image_shape}")
        if out is None:
            out = np.empty(self.n_modes, dtype=np.float32)
        np.take(image4.reshape(-1), self._indices, out=self._reduced, mode="clip")
        np.subtract(self._reduced, self._reference_valid, out=self._reduced)
        if self._int8 is not None:
            return self._int8.run(out)      # self._reduced is its bound input
        if self._R_t is None:               # once (set_precision makes it beforehand)
            self._R_t = np.ascontiguousarray(self.R.T)
        np.dot(self._R_t, self._reduced, out=out)
        return out

    def set_precision(self, precision: str, threads: int = 1) -> None:
        """Run the MVM in 'float32' (numpy) or 'int8' (:mod:`models.quantized`).

        Raises
        ------
        ValueError
            Unknown precision.
        """
        if precision == "float32":
            self._int8 = None
            self._reduced = np.empty(self.n_valid_pixels, dtype=np.float32)
            if self._R_t is None:           # here, not in the first frame's apply
                self._R_t = np.ascontiguousarray(self.R.T)
        elif precision == "int8":
            from .quantized import Int8MatVec
            self._int8 = Int8MatVec(self.R, threads)
            self._reduced = self._int8.input
            self._R_t = None
        else:
            raise ValueError(f"precision must be 'float32' or 'int8', got {precision!r}")
        self.precision = precision

    def reduced_intensities(self, images: np.ndarray) -> np.ndarray:
        """Valid pixels minus reference for a stack (N, 4, S, S) -> (N, n_valid) float64."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[1:] != self._image_shape:
            raise ValueError(f"images must have shape (N,) + {self._image_shape}, "
                             f"got {images.shape}")
        return _reduce(images, self.reference, self.valid_mask)

    def predict(self, images: np.ndarray) -> np.ndarray:
        """Reconstruct a stack of images (N, 4, S, S) -> (N, n_modes) float32 (allocates)."""
        x = self.reduced_intensities(images).astype(np.float32)
        return x @ self.R

    def warmup(self, n: int = 10) -> None:
        """Run :meth:`apply` ``n`` times on the reference (touches the matrix pages)."""
        out = np.empty(self.n_modes, dtype=np.float32)
        for _ in range(int(n)):
            self.apply(self.reference, out)

    def describe(self) -> dict:
        """Summary for logs and status replies."""
        return {
            "kind": self.kind,
            "path": self.path,
            "n_modes": self.n_modes,
            "n_valid_pixels": self.n_valid_pixels,
            "precision": self.precision,
            "preprocess": self.preprocess_params.to_dict(),
            "dark": self.preprocess_params.dark is not None,
            "modes": dict(self.modes),
            "metadata": dict(self.metadata),
        }

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike, matrix_dtype=np.float32) -> None:
        """Write the model to one uncompressed ``.npz`` file (atomically).

        Keys: ``format`` ("rtcd.linear"), ``format_version``, ``R``,
        ``reference``, ``valid_mask``, ``preprocess`` (JSON), ``dark``
        (only when a dark frame is part of the preprocessing), ``modes``
        (JSON), ``metadata`` (JSON). ``matrix_dtype=np.float16`` stores R
        compact (half the size; :meth:`load` reads it back as float32).
        """
        path = os.fspath(path)
        arrays = {
            "format": np.array(FORMAT_NAME),
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "R": self.R.astype(matrix_dtype),
            "reference": self.reference,
            "valid_mask": self.valid_mask,
            "preprocess": np.array(to_json(self.preprocess_params.to_dict())),
            "modes": np.array(to_json(self.modes)),
            "metadata": np.array(to_json(self.metadata)),
        }
        if self.preprocess_params.dark is not None:
            arrays["dark"] = self.preprocess_params.dark
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LinearModel":
        """Read and validate a model written by :meth:`save`.

        Raises
        ------
        ModelError
            Naming the file and the problem: unreadable or truncated file,
            wrong format, missing key, bad shape or dtype, non-finite values.
        """
        path = os.fspath(path)
        if os.path.isdir(path):
            raise ModelError(f"{path}: a directory, not a linear model file")
        try:
            f = open(path, "rb")
        except FileNotFoundError:
            raise ModelError(f"{path}: no such file") from None
        except OSError as exc:
            raise ModelError(f"{path}: cannot be read ({exc.strerror})") from None
        # the file is ours to close: numpy leaves the one it opens open when the zip
        # directory cannot be read (a truncated file)
        with f:
            magic = f.read(4)
            if magic[:2] != b"PK" and magic != b"\x93NUM":
                raise ModelError(f"{path}: not a readable .npz file (no zip header): not a "
                                 "linear model file")
            f.seek(0)
            try:
                archive = np.load(f, allow_pickle=False)
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                raise ModelError(f"{path}: not a readable .npz file ({exc})") from None
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise ModelError(f"{path}: a single .npy array, not an .npz linear model")
            with archive:
                missing = [k for k in _REQUIRED_KEYS if k not in archive.files]
                if missing:
                    raise ModelError(f"{path}: missing keys {missing} (has {archive.files})")
                try:
                    data = {k: archive[k] for k in archive.files}
                except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                    raise ModelError(f"{path}: corrupt or truncated array data "
                                     f"({exc})") from None
        if str(data["format"]) != FORMAT_NAME:
            raise ModelError(f"{path}: format is {str(data['format'])!r}, "
                             f"expected {FORMAT_NAME!r}")
        version = int(data["format_version"])
        if version != FORMAT_VERSION:
            raise ModelError(f"{path}: format_version {version} is not supported "
                             f"(this code reads {FORMAT_VERSION})")
        if data["R"].dtype == np.float16:      # stored compact (models.compact)
            data["R"] = data["R"].astype(np.float32)
        for key, dtype in (("R", np.float32), ("reference", np.float32),
                           ("valid_mask", np.bool_)):
            if data[key].dtype != dtype:
                raise ModelError(f"{path}: {key} has dtype {data[key].dtype}, expected "
                                 f"{np.dtype(dtype)}")
        try:
            preprocess = json.loads(str(data["preprocess"]))
            modes = json.loads(str(data["modes"]))
            metadata = json.loads(str(data["metadata"]))
        except json.JSONDecodeError as exc:
            raise ModelError(f"{path}: invalid JSON in a description key ({exc})") from None
        try:
            params = PreprocessParams.from_dict(preprocess, dark=data.get("dark"))
            model = cls(data["R"], data["reference"], data["valid_mask"], params, modes,
                        metadata)
        except (ValueError, TypeError) as exc:
            raise ModelError(f"{path}: {exc}") from None
        model.path = path
        return model


def _reduce(images: np.ndarray, reference: np.ndarray, valid_mask: np.ndarray) -> np.ndarray:
    """Reduced intensities (N, n_valid) float64 of images (N, 4, S, S)."""
    flat = np.asarray(images).reshape(len(images), -1)
    idx = np.flatnonzero(valid_mask)
    return flat[:, idx].astype(np.float64) - reference.reshape(-1)[idx].astype(np.float64)


def fit(X_images: np.ndarray, Y_modes: np.ndarray, rhos: Sequence[float],
        X_val: np.ndarray, Y_val: np.ndarray, *, reference: np.ndarray,
        valid_mask: np.ndarray, preprocess_params: PreprocessParams, modes: dict,
        metadata: dict | None = None) -> tuple[LinearModel, float, float]:
    """Fit a linear reconstructor, choosing rho on held-out data.

    Parameters
    ----------
    X_images : ndarray of shape (N, 4, S, S)
        Preprocessed training images (the paper uses screens under 20 nm RMS).
    Y_modes : ndarray of shape (N, n_modes)
        Applied modal coefficients in nm.
    rhos : sequence of float or None
        Candidate regularisation values (>= 0), in units of the squared
        reduced intensities. None tries ``s_max**2 * 10**k`` for k = -12 to
        0 in steps of 0.5, with ``s_max`` the largest singular value of X.
    X_val, Y_val : ndarray
        Held-out images and coefficients used to choose rho.
    reference : ndarray of shape (4, S, S)
        Preprocessed flat-wavefront image.
    valid_mask : ndarray of shape (4, S, S) bool
        Pupil pixels to use.
    preprocess_params : PreprocessParams
        The preprocessing that produced the images (stored in the model).
    modes : dict
        Mode description (:func:`models.metadata.mode_description`).
    metadata : dict, optional
        Extra provenance stored in the model.

    Returns
    -------
    model : LinearModel
    rho : float
        The chosen regularisation.
    val_rms : float
        Its held-out reconstruction RMS in nm (:func:`reconstruction_rms`).
    """
    X_images = np.asarray(X_images)
    Y = np.asarray(Y_modes, dtype=np.float64)
    Yv = np.asarray(Y_val, dtype=np.float64)
    if Y.ndim != 2 or len(Y) != len(X_images):
        raise ValueError(f"Y_modes must have shape (N={len(X_images)}, n_modes), got {Y.shape}")
    if Yv.ndim != 2 or len(Yv) != len(X_val) or Yv.shape[1] != Y.shape[1]:
        raise ValueError(f"Y_val must have shape ({len(X_val)}, {Y.shape[1]}), got {Yv.shape}")
    if rhos is not None:
        rhos = [float(r) for r in rhos]
        if not rhos or any(not (r >= 0) for r in rhos):
            raise ValueError(f"rhos must be a non-empty list of values >= 0, got {rhos}")
    mask = np.asarray(valid_mask, dtype=bool)
    reference = np.asarray(reference, dtype=np.float32)
    X = _reduce(X_images, reference, mask)
    Xv = _reduce(np.asarray(X_val), reference, mask)
    U, s, Vt = np.linalg.svd(X, full_matrices=False)
    if rhos is None:
        rhos = [float(s.max() ** 2 * 10.0 ** k) for k in np.arange(-12.0, 0.25, 0.5)]
    UtY = U.T @ Y
    XvV = Xv @ Vt.T
    tol = s.max() * max(X.shape) * np.finfo(np.float64).eps if s.size else 0.0
    scan = []
    for rho in rhos:
        filt = np.where(s > tol, s / (s * s + rho), 0.0) if rho == 0 else s / (s * s + rho)
        scan.append(reconstruction_rms(Yv, XvV @ (filt[:, None] * UtY)))
    best = int(np.argmin(scan))
    rho = rhos[best]
    filt = np.where(s > tol, s / (s * s + rho), 0.0) if rho == 0 else s / (s * s + rho)
    R = Vt.T @ (filt[:, None] * UtY)
    meta = {"rho": rho, "val_rms_nm": scan[best], "rho_scan": rhos, "val_rms_scan_nm": scan,
            "rho_at_scan_edge": best in (0, len(rhos) - 1) and len(rhos) > 1,
            "n_train": int(len(X)), "n_val": int(len(Xv)), "created": utc_now()}
    meta.update(metadata or {})
    model = LinearModel(R.astype(np.float32), reference, mask, preprocess_params, modes, meta)
    return model, rho, scan[best]


def estimate_reference(images: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """Flat-wavefront image estimated from aberrated ones.

    The intercept of the least-squares affine fit ``image = reference +
    coeffs @ A`` over the given samples (use small aberrations, where the
    response is close to linear), for when no frame was taken with a flat
    wavefront.

    Parameters
    ----------
    images : ndarray of shape (N, 4, S, S)
        Preprocessed images.
    coeffs : ndarray of shape (N, n_modes)
        Their modal coefficients in nm (N > n_modes + 1).

    Returns
    -------
    ndarray of shape (4, S, S) float32
    """
    images = np.asarray(images)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    n = len(images)
    if coeffs.shape[0] != n or n <= coeffs.shape[1] + 1:
        raise ValueError(f"need more samples ({n}) than modes + 1 ({coeffs.shape[1] + 1}) "
                         "with matching coefficients")
    design = np.hstack([np.ones((n, 1)), coeffs])
    solution, *_ = np.linalg.lstsq(design, images.reshape(n, -1).astype(np.float64), rcond=None)
    return solution[0].reshape(images.shape[1:]).astype(np.float32)
