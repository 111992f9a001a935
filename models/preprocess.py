"""The one preprocessing function: WFS frame -> four normalised pupil crops.

Training, calibration and the running loop all call :class:`Preprocessor`
(or :func:`preprocess_batch`, which runs the very same per-frame code), so a
reconstructor never sees an image prepared in a different way from the ones
it was fitted on.

Steps, per frame of shape ``(H, W)`` in camera counts (photons after dark):

1. subtract the dark frame, if any;
2. copy into a zero-padded buffer, so a crop may run past the frame edge
   (in a 120 x 120 OCAM2K 2x2-binned frame with 56 px pupils 60 px apart
   the pupil centres sit 30 px from the frame centre and a 64 px crop runs
   2 px past each edge);
3. take the four ``crop_size`` x ``crop_size`` crops around the pupil centres;
4. divide by the total flux of the (dark-subtracted) frame and multiply by
   ``norm_constant`` so that pixel values are roughly 0..1.

Coordinates
-----------
Pixel ``(i, j)`` of a frame is row ``i``, column ``j`` and its centre is at
``(i, j)``; the centre of a 120 x 120 frame is ``(59.5, 59.5)``. A crop of
even size ``S`` around centre ``c`` starts at row
``floor(c - (S - 1) / 2 + 0.5)``, so ``c = 29.5, S = 64`` starts at row -2.

Pupil order
-----------
``crop_centres`` and the first axis of every preprocessed image follow one
convention: pupil 0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right,
"top" meaning the smallest row index (row 0 of the frame array) and "left"
the smallest column index. With normalised pupil fluxes A, B, C, D in that
order, :func:`tip_tilt_signals` gives tip = A + B - C - D (top minus bottom,
along rows) and tilt = A + C - B - D (left minus right, along columns).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = [
    "PUPIL_ORDER",
    "PreprocessParams",
    "Preprocessor",
    "make_crop_centres",
    "preprocess_batch",
    "pupil_fluxes",
    "tip_tilt_signals",
    "suggest_norm_constant",
    "pupil_mask_from_images",
]

#: Names of the four pupils in the order used everywhere in rtcd.
PUPIL_ORDER = ("top-left", "top-right", "bottom-left", "bottom-right")


@dataclass(kw_only=True, eq=False)
class PreprocessParams:
    """Parameters of the preprocessing, carried inside every reconstructor.

    Parameters
    ----------
    crop_centres : sequence of 4 (row, col)
        Pupil centres in frame pixels (floats allowed: the crop start is
        rounded), in the order of :data:`PUPIL_ORDER`.
    crop_size : int
        Side of each square crop in pixels (64 in the paper).
    norm_constant : float
        Factor applied after dividing by the total flux of the frame, chosen
        so that the normalised pixel values are roughly 0..1
        (see :func:`suggest_norm_constant`).
    dark : ndarray of shape (H, W), optional
        Dark frame in camera counts, subtracted before anything else.
    flux_normalise : bool
        Divide by the frame's total flux (True, the paper's preprocessing).
        False for input that is already normalised, such as CACAO's
        reference-subtracted ``aol1_imWFS2``, whose total is near zero: the
        crops are then only multiplied by ``norm_constant``.
    """

    crop_centres: Sequence[tuple[float, float]]
    crop_size: int = 64
    norm_constant: float
    dark: np.ndarray | None = None
    flux_normalise: bool = True

    def __post_init__(self) -> None:
        centres = list(self.crop_centres)
        if len(centres) != 4:
            raise ValueError(
                f"crop_centres must hold 4 (row, col) pupil centres, got {len(centres)}: "
                f"{self.crop_centres!r}")
        parsed = []
        for k, centre in enumerate(centres):
            try:
                row, col = (float(v) for v in centre)
            except (TypeError, ValueError):
                raise ValueError(
                    f"crop_centres[{k}] must be a (row, col) pair of numbers, got {centre!r}"
                ) from None
            if not (math.isfinite(row) and math.isfinite(col)):
                raise ValueError(f"crop_centres[{k}] must be finite, got {centre!r}")
            parsed.append((row, col))
        (r0, c0), (r1, c1), (r2, c2), (r3, c3) = parsed
        if not (r0 < r2 and r1 < r3 and c0 < c1 and c2 < c3):
            raise ValueError(
                "crop_centres must be ordered top-left, top-right, bottom-left, "
                f"bottom-right (row 0 at the top, column 0 at the left), got {parsed}")
        self.crop_centres = parsed
        if isinstance(self.crop_size, bool) or int(self.crop_size) != self.crop_size \
                or self.crop_size < 1:
            raise ValueError(f"crop_size must be a positive integer, got {self.crop_size!r}")
        self.crop_size = int(self.crop_size)
        norm = float(self.norm_constant)
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"norm_constant must be finite and > 0, got {self.norm_constant!r}")
        self.norm_constant = norm
        if self.dark is not None:
            dark = np.asarray(self.dark, dtype=np.float32)
            if dark.ndim != 2:
                raise ValueError(f"dark must be a 2-D frame, got shape {dark.shape}")
            if not np.all(np.isfinite(dark)):
                raise ValueError("dark frame contains non-finite values")
            self.dark = dark

    def crop_origins(self) -> list[tuple[int, int]]:
        """Return the (row, col) of the first pixel of each crop, in frame pixels."""
        half = (self.crop_size - 1) / 2.0
        return [(math.floor(r - half + 0.5), math.floor(c - half + 0.5))
                for r, c in self.crop_centres]

    def to_dict(self) -> dict:
        """JSON-serialisable description (the dark frame is not included)."""
        return {
            "crop_centres": [[r, c] for r, c in self.crop_centres],
            "crop_size": self.crop_size,
            "norm_constant": self.norm_constant,
            "flux_normalise": bool(self.flux_normalise),
        }

    @classmethod
    def from_dict(cls, d: dict, dark: np.ndarray | None = None) -> "PreprocessParams":
        """Inverse of :meth:`to_dict`."""
        missing = {"crop_centres", "crop_size", "norm_constant"} - set(d)
        if missing:
            raise ValueError(f"preprocessing parameters lack {sorted(missing)}")
        return cls(crop_centres=[tuple(c) for c in d["crop_centres"]],
                   crop_size=d["crop_size"], norm_constant=d["norm_constant"], dark=dark,
                   flux_normalise=bool(d.get("flux_normalise", True)))

    def same_as(self, other: "PreprocessParams") -> bool:
        """True when both parameter sets prepare a frame identically."""
        if self.to_dict() != other.to_dict():
            return False
        if (self.dark is None) != (other.dark is None):
            return False
        return self.dark is None or np.array_equal(self.dark, other.dark)

    def replace(self, **changes) -> "PreprocessParams":
        """Copy with some fields changed (e.g. a new ``dark``)."""
        return dataclasses.replace(self, **changes)


def make_crop_centres(frame_shape: tuple[int, int] = (120, 120),
                      pupil_separation_px: float = 60.0) -> list[tuple[float, float]]:
    """Pupil centres of a PWFS image centred in the frame.

    Parameters
    ----------
    frame_shape : (int, int)
        Frame shape (rows, cols) in pixels.
    pupil_separation_px : float
        Distance between neighbouring pupil centres in pixels (60 for
        MagAO-X with OCAM2K 2x2 binning).

    Returns
    -------
    list of 4 (row, col)
        Centres in :data:`PUPIL_ORDER`, e.g. 29.5 and 89.5 for the default.
    """
    rc = (frame_shape[0] - 1) / 2.0
    cc = (frame_shape[1] - 1) / 2.0
    h = pupil_separation_px / 2.0
    return [(rc - h, cc - h), (rc - h, cc + h), (rc + h, cc - h), (rc + h, cc + h)]


class Preprocessor:
    """Preallocated preprocessing for one frame shape.

    Everything is allocated at construction; a call with ``out`` given
    allocates no array.

    Parameters
    ----------
    params : PreprocessParams
        Crop geometry, normalisation and optional dark.
    frame_shape : (int, int)
        Shape (rows, cols) of the camera frames in pixels.

    Raises
    ------
    ValueError
        If the frame shape is not 2-D positive, the dark frame has another
        shape, or a pupil centre lies outside the frame (its crop would fall
        entirely in the zero padding).
    """

    def __init__(self, params: PreprocessParams, frame_shape: tuple[int, int]):
        shape = tuple(int(n) for n in frame_shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"frame_shape must be (rows, cols) > 0, got {frame_shape!r}")
        rows, cols = shape
        if params.dark is not None and params.dark.shape != shape:
            raise ValueError(
                f"dark frame shape {params.dark.shape} differs from frame shape {shape}")
        size = params.crop_size
        origins = params.crop_origins()
        for k, (r, c) in enumerate(params.crop_centres):
            if not (-0.5 <= r <= rows - 0.5 and -0.5 <= c <= cols - 0.5):
                raise ValueError(
                    f"crop centre {k} ({PUPIL_ORDER[k]}) at (row {r}, col {c}) lies outside "
                    f"the {rows}x{cols} frame: its {size}x{size} crop would be padding only")
        pad = max(0, max(max(-r0, -c0, r0 + size - rows, c0 + size - cols)
                         for r0, c0 in origins))
        self.params = params
        self.frame_shape = shape
        self.crop_size = size
        self.pad = pad
        self._padded = np.zeros((rows + 2 * pad, cols + 2 * pad), dtype=np.float32)
        self._interior = self._padded[pad:pad + rows, pad:pad + cols]
        self._flat = self._padded.reshape(-1)
        padded_cols = cols + 2 * pad
        span = np.arange(size)
        idx = np.empty((4, size, size), dtype=np.intp)
        for k, (r0, c0) in enumerate(origins):
            idx[k] = (r0 + pad + span)[:, None] * padded_cols + (c0 + pad + span)[None, :]
        self._indices = idx
        if params.dark is None:
            self._dark_padded = None
        else:
            # Dark in a zero-padded buffer of the padded shape: subtracting it
            # over the whole contiguous buffer needs no ufunc scratch buffer.
            self._dark_padded = np.zeros_like(self._padded)
            self._dark_padded[pad:pad + rows, pad:pad + cols] = params.dark
        self._norm = float(params.norm_constant)
        self._flux_normalise = bool(params.flux_normalise)

    @property
    def output_shape(self) -> tuple[int, int, int]:
        """Shape of one preprocessed image, ``(4, crop_size, crop_size)``."""
        return (4, self.crop_size, self.crop_size)

    def _check_out(self, out: np.ndarray) -> None:
        if out.shape != self.output_shape or out.dtype != np.float32 \
                or not out.flags.c_contiguous:
            raise ValueError(
                f"out must be a C-contiguous float32 array of shape {self.output_shape}, "
                f"got {out.dtype} {out.shape}")

    def __call__(self, frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Preprocess one frame.

        Parameters
        ----------
        frame : ndarray of shape ``frame_shape``
            Raw frame in camera counts (any real dtype, e.g. uint16).
        out : ndarray of shape (4, S, S) float32, optional
            Where to write the result; no array is allocated when given.

        Returns
        -------
        ndarray of shape (4, S, S) float32
            The four pupil crops divided by the total flux of the
            dark-subtracted frame and multiplied by ``norm_constant``.

        Raises
        ------
        ValueError
            If the frame shape is wrong or its total flux is not positive.
        """
        if frame.shape != self.frame_shape:
            raise ValueError(
                f"frame shape {frame.shape} differs from the configured {self.frame_shape}")
        if out is None:
            out = np.empty(self.output_shape, dtype=np.float32)
        else:
            self._check_out(out)
        # The padding stays zero, so sums over the whole contiguous buffer
        # equal sums over the frame and need no scratch allocation.
        np.copyto(self._interior, frame, casting="unsafe")
        if self._dark_padded is not None:
            np.subtract(self._padded, self._dark_padded, out=self._padded)
        if not self._flux_normalise:
            np.take(self._flat, self._indices, out=out, mode="clip")
            np.multiply(out, np.float32(self._norm), out=out)
            return out
        flux = float(np.add.reduce(self._flat))
        if not flux > 0.0 or not math.isfinite(flux):
            raise ValueError(
                f"total flux of the frame after dark subtraction is {flux} counts: "
                "cannot normalise (shutter closed, wrong dark, or bad frame?)")
        np.take(self._flat, self._indices, out=out, mode="clip")
        np.multiply(out, np.float32(self._norm / flux), out=out)
        return out

    def batch(self, frames: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Preprocess a stack of frames with the per-frame code (bit-identical).

        Parameters
        ----------
        frames : ndarray of shape (N, H, W)
        out : ndarray of shape (N, 4, S, S) float32, optional

        Returns
        -------
        ndarray of shape (N, 4, S, S) float32
        """
        if frames.ndim != 3 or frames.shape[1:] != self.frame_shape:
            raise ValueError(
                f"frames must have shape (N, {self.frame_shape[0]}, {self.frame_shape[1]}), "
                f"got {frames.shape}")
        n = frames.shape[0]
        if out is None:
            out = np.empty((n,) + self.output_shape, dtype=np.float32)
        elif out.shape != (n,) + self.output_shape or out.dtype != np.float32 \
                or not out.flags.c_contiguous:
            raise ValueError(
                f"out must be a C-contiguous float32 array of shape {(n,) + self.output_shape}, "
                f"got {out.dtype} {out.shape}")
        for i in range(n):
            self(frames[i], out=out[i])
        return out


def preprocess_batch(frames: np.ndarray, params: PreprocessParams,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Preprocess ``frames`` of shape (N, H, W) into (N, 4, S, S) float32.

    Gives bit-identical results to calling :class:`Preprocessor` frame by
    frame, because it is the same code.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must have shape (N, H, W), got {frames.shape}")
    return Preprocessor(params, frames.shape[1:]).batch(frames, out=out)


def pupil_fluxes(image4: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Normalised flux of each pupil.

    Parameters
    ----------
    image4 : ndarray of shape (4, S, S) float32, C-contiguous
        A preprocessed image (pupils in :data:`PUPIL_ORDER`).
    out : ndarray of shape (4,) float32, optional
        Where to write the result; no array is allocated when given.

    Returns
    -------
    ndarray of shape (4,) float32
        Each crop's summed intensity divided by the sum over the four crops,
        so the values add up to 1 (dimensionless).
    """
    if image4.ndim != 3 or image4.shape[0] != 4:
        raise ValueError(f"image4 must have shape (4, S, S), got {image4.shape}")
    if out is None:
        out = np.empty(4, dtype=np.float32)
    np.add.reduce(image4.reshape(4, -1), axis=1, out=out)
    total = float(out[0]) + float(out[1]) + float(out[2]) + float(out[3])
    if not total > 0.0:
        raise ValueError(f"summed pupil flux is {total}: cannot normalise")
    np.multiply(out, np.float32(1.0 / total), out=out)
    return out


def tip_tilt_signals(fluxes: np.ndarray) -> tuple[float, float]:
    """Tip and tilt signals from normalised pupil fluxes.

    Parameters
    ----------
    fluxes : ndarray of shape (4,)
        Normalised pupil fluxes A, B, C, D in :data:`PUPIL_ORDER`
        (see :func:`pupil_fluxes`).

    Returns
    -------
    tip, tilt : float
        ``A + B - C - D`` (top minus bottom) and ``A + C - B - D``
        (left minus right), dimensionless, zero for equal pupils.
    """
    a, b, c, d = float(fluxes[0]), float(fluxes[1]), float(fluxes[2]), float(fluxes[3])
    return a + b - c - d, a + c - b - d


def suggest_norm_constant(frames: np.ndarray, crop_centres, crop_size: int = 64,
                          dark: np.ndarray | None = None,
                          percentile: float = 99.9) -> float:
    """Normalisation constant that maps the bright pupil pixels to about 1.

    Parameters
    ----------
    frames : ndarray of shape (N, H, W)
        Representative frames (a few hundred are enough).
    crop_centres, crop_size, dark
        As in :class:`PreprocessParams`.
    percentile : float
        Percentile of the flux-normalised pixel values that becomes 1.

    Returns
    -------
    float
        ``1 / percentile(pixel / total_flux)``.
    """
    params = PreprocessParams(crop_centres=crop_centres, crop_size=crop_size,
                              norm_constant=1.0, dark=dark)
    images = preprocess_batch(np.asarray(frames), params)
    level = float(np.percentile(images, percentile))
    if not level > 0.0:
        raise ValueError(f"the {percentile} percentile of the normalised pixels is {level}")
    return 1.0 / level


def pupil_mask_from_images(images: np.ndarray, rel_threshold: float = 0.1) -> np.ndarray:
    """Valid-pixel mask: pixels whose mean intensity is significant.

    Parameters
    ----------
    images : ndarray of shape (N, 4, S, S) or (4, S, S)
        Preprocessed images (e.g. the flat-wavefront reference, or a sample
        of training images).
    rel_threshold : float
        A pixel is valid when its mean exceeds ``rel_threshold`` times the
        99th percentile of the mean image.

    Returns
    -------
    ndarray of shape (4, S, S) bool
    """
    images = np.asarray(images, dtype=np.float64)
    mean = images if images.ndim == 3 else images.mean(axis=0)
    if mean.ndim != 3 or mean.shape[0] != 4:
        raise ValueError(f"images must have shape (N, 4, S, S) or (4, S, S), got {images.shape}")
    level = np.percentile(mean, 99.0)
    mask = mean > rel_threshold * level
    if not mask.any():
        raise ValueError("no pixel passes the threshold: images are empty")
    return mask
