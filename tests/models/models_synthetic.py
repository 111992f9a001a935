"""Synthetic PWFS-like frames with a known, mildly nonlinear response.

Not physics: four uniform discs (56 px across, 60 px apart, in a 120 x 120
frame) whose pixels respond to the modal coefficients through fixed random
patterns plus a small quadratic term, so a linear fit works for small
coefficients and a CNN has something nonlinear to learn.
"""

import json
import os

import numpy as np

from models.preprocess import make_crop_centres

FRAME_SHAPE = (120, 120)
PUPIL_DIAMETER_PX = 56


def pupil_masks(frame_shape=FRAME_SHAPE, diameter=PUPIL_DIAMETER_PX):
    """Bool array (4, H, W): the four discs in pupil order."""
    rows, cols = np.indices(frame_shape)
    return np.array([(rows - r) ** 2 + (cols - c) ** 2 <= (diameter / 2) ** 2
                     for r, c in make_crop_centres(frame_shape)])


class SyntheticWFS:
    """Map modal coefficients (nm) to frames (photons)."""

    def __init__(self, n_modes=6, flux=2.0e6, seed=0, nonlinearity=0.3, scale_nm=50.0):
        rng = np.random.default_rng(seed)
        self.masks = pupil_masks()
        self.n_modes = n_modes
        self.flux = flux
        self.scale_nm = scale_nm
        self.nonlinearity = nonlinearity
        n_pix = int(self.masks.sum())
        # smooth-ish random response patterns on the pupil pixels
        self.patterns = rng.normal(size=(n_modes, n_pix)) * 0.3
        self.mix = rng.normal(size=(n_modes, n_modes)) * 0.5

    def frames(self, coeffs):
        """Noise-free frames (N, 120, 120) float32 for coeffs (N, n_modes) in nm."""
        c = np.atleast_2d(coeffs) / self.scale_nm
        lin = c @ self.patterns
        quad = self.nonlinearity * ((c @ self.mix) ** 2) @ self.patterns
        level = np.clip(1.0 + lin + quad, 0.05, None)
        out = np.zeros((len(c),) + FRAME_SHAPE, dtype=np.float64)
        pupil_any = self.masks.any(axis=0)
        out[:, pupil_any] = level  # pupils do not overlap: same pixel order
        total = out.sum(axis=(1, 2), keepdims=True)
        return (out * (self.flux / total)).astype(np.float32)


def random_coeffs(n, n_modes, seed, rms_range_nm=(1.0, 60.0)):
    """Coefficients (n, n_modes) nm, RMS log-uniform in a range."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, n_modes))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    rms = np.exp(rng.uniform(np.log(rms_range_nm[0]), np.log(rms_range_nm[1]), size=n))
    return (direction * rms[:, None]).astype(np.float32)


def write_dataset(directory, n_frames, n_modes=6, chunk=100, seed=0, dtype=np.float32):
    """Write chunked .npz files as the simulated bench would; return the WFS."""
    os.makedirs(directory, exist_ok=True)
    wfs = SyntheticWFS(n_modes=n_modes, seed=seed)
    coeffs = random_coeffs(n_frames, n_modes, seed + 1)
    geometry = json.dumps({"frame_shape": list(FRAME_SHAPE),
                           "crop_centres": [list(c) for c in make_crop_centres()],
                           "pupil_diameter_px": PUPIL_DIAMETER_PX, "basis": "synthetic"})
    for k, start in enumerate(range(0, n_frames, chunk)):
        c = coeffs[start:start + chunk]
        frames = wfs.frames(c)
        if dtype == np.uint16:
            frames = np.round(frames).astype(np.uint16)
        np.savez(os.path.join(directory, f"chunk_{k:04d}.npz"), frames=frames, coeffs=c,
                 flux=np.float64(wfs.flux), seed=np.int64(seed + k), geometry=np.array(geometry))
    return wfs, coeffs


def write_instrument_dataset(directory, n_frames, dark_level, flux_units="photons", **kwargs):
    """:func:`write_dataset` as ``rtcctl dataset`` records an instrument: the frames raw,
    ``dark_level`` counts of bias above the photons, and the dark in the folder with its
    sha256 in dataset.json (``flux_units`` as given). Returns the dark frame."""
    import hashlib
    write_dataset(directory, n_frames, **kwargs)
    for name in sorted(os.listdir(directory)):
        if name.endswith(".npz"):
            path = os.path.join(directory, name)
            with np.load(path) as z:
                chunk = {k: z[k] for k in z.files}
            chunk["frames"] = chunk["frames"] + np.float32(dark_level)
            np.savez(path, **chunk)
    dark = np.full(FRAME_SHAPE, dark_level, np.float32)
    np.save(os.path.join(directory, "dark.npy"), dark)
    with open(os.path.join(directory, "dark.npy"), "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    with open(os.path.join(directory, "dataset.json"), "w") as f:
        json.dump({"frames": n_frames, "flux_units": flux_units,
                   "dark": {"file": "dark.npy", "sha256": sha, "source": "test"}}, f)
    return dark
