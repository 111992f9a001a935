"""Synthetic assets for a replay run: frame cube, linear model, mode-to-command matrix.

Not optics: four annular pupils (56 px across, 60 px apart, in a 120 x 120
frame, the MagAO-X geometry) whose pixels respond linearly to modal
coefficients through fixed random patterns. Good for exercising the whole
daemon (camera, reconstructor, controller, DMs) and timing it, on any
machine; the simulated bench gives the physical version.

    python -m rtc.demo OUT_DIR [--modes 50] [--frames 200] [--fit]
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from models.linear import LinearModel, fit
from models.metadata import mode_description
from models.preprocess import PreprocessParams, Preprocessor, make_crop_centres

FRAME_SHAPE = (120, 120)
PUPIL_DIAMETER_PX = 56
OBSCURATION = 0.29          # central obscuration, fraction of the pupil diameter


def pupil_masks(frame_shape=FRAME_SHAPE, diameter=PUPIL_DIAMETER_PX,
                obscuration=OBSCURATION) -> np.ndarray:
    """Bool (4, rows, cols): the four annular pupils in pupil order."""
    rows, cols = np.indices(frame_shape)
    out = []
    for r, c in make_crop_centres(frame_shape):
        rr = np.hypot(rows - r, cols - c)
        out.append((rr <= diameter / 2) & (rr >= obscuration * diameter / 2))
    return np.array(out)


class SyntheticSensor:
    """Frames (photons) from modal coefficients (nm), linear in the coefficients."""

    def __init__(self, n_modes: int, flux: float = 1e7, seed: int = 0, scale_nm: float = 100.0):
        rng = np.random.default_rng(seed)
        self.masks = pupil_masks()
        self.pixels = self.masks.any(axis=0)
        self.n_modes = n_modes
        self.flux = flux
        self.scale_nm = scale_nm
        self.patterns = rng.normal(size=(n_modes, int(self.pixels.sum()))) * 0.2

    def frames(self, coeffs: np.ndarray) -> np.ndarray:
        c = np.atleast_2d(coeffs) / self.scale_nm
        level = np.clip(1.0 + c @ self.patterns, 0.05, None)
        out = np.zeros((len(c),) + FRAME_SHAPE)
        out[:, self.pixels] = level
        out *= self.flux / out.sum(axis=(1, 2), keepdims=True)
        return out


def preprocess_params() -> PreprocessParams:
    return PreprocessParams(crop_centres=make_crop_centres(FRAME_SHAPE, 60.0), crop_size=64,
                            norm_constant=4 * 2000.0)


def make_assets(out_dir, n_modes: int = 50, n_frames: int = 200, seed: int = 0,
                fit_model: bool = True, n_actuators=(50, 50)) -> dict:
    """Write cube.npy, linear.npz and m2c.npy to ``out_dir``; return their paths.

    With ``fit_model`` the linear reconstructor is a regularised least-squares
    fit on 4 x n_modes synthetic frames (as the paper's section 2.4); without,
    R is random (enough for timing a 1000-mode MVM).
    """
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(seed)
    sensor = SyntheticSensor(n_modes, seed=seed)
    params = preprocess_params()
    pre = Preprocessor(params, FRAME_SHAPE)
    # cube: a slowly drifting aberration, as a replay of a turbulent sequence
    walk = np.cumsum(rng.normal(size=(n_frames, n_modes)), axis=0)
    walk *= 20.0 / max(walk.std(), 1e-9)
    cube = rng.poisson(sensor.frames(walk)).astype(np.uint16)
    np.save(os.path.join(out_dir, "cube.npy"), cube)
    reference = pre(sensor.frames(np.zeros(n_modes))[0].astype(np.float32)).copy()
    mask = pupil_valid_mask(reference)
    m2c = (rng.normal(size=(n_modes, int(np.prod(n_actuators)))) * 1e-3).astype(np.float32)
    np.save(os.path.join(out_dir, "m2c.npy"), m2c)
    modes = mode_description("synthetic", n_modes, m2c=m2c)
    if fit_model:
        n_train = 4 * n_modes
        y = rng.normal(size=(n_train + n_modes, n_modes)).astype(np.float32) * 5.0
        x = np.stack([pre(f.astype(np.float32)).copy() for f in sensor.frames(y)])
        model, rho, rms = fit(x[:n_train], y[:n_train], [1e-8, 1e-6, 1e-4], x[n_train:],
                              y[n_train:], reference=reference, valid_mask=mask,
                              preprocess_params=params, modes=modes)
    else:
        n_valid = int(mask.sum())
        R = (rng.normal(size=(n_valid, n_modes)) * 1e3).astype(np.float32)
        model = LinearModel(R, reference, mask, params, modes,
                            metadata={"note": "random matrix, for timing only"})
    model.save(os.path.join(out_dir, "linear.npz"))
    info = {"cube": os.path.join(out_dir, "cube.npy"),
            "model": os.path.join(out_dir, "linear.npz"),
            "m2c": os.path.join(out_dir, "m2c.npy"), "n_modes": n_modes,
            "n_valid_pixels": int(mask.sum()), "frames": n_frames}
    with open(os.path.join(out_dir, "assets.json"), "w") as f:
        json.dump(info, f, indent=1)
    return info


def pupil_valid_mask(reference: np.ndarray, rel: float = 0.1) -> np.ndarray:
    """Pixels of a preprocessed flat image brighter than ``rel`` of its median pupil level."""
    level = np.median(reference[reference > 0])
    return reference > rel * level


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="write synthetic replay assets")
    ap.add_argument("out")
    ap.add_argument("--modes", type=int, default=50)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random-matrix", action="store_true",
                    help="random R instead of a fit (fast, for timing)")
    args = ap.parse_args(argv)
    info = make_assets(args.out, args.modes, args.frames, args.seed,
                       fit_model=not args.random_matrix)
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
