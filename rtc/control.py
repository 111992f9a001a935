"""The control law as plain functions, testable without shared memory.

Leaky integrator per mode (the paper's section 4)::

    c[t+1] = (1 - leak) * c[t] + gain * modal_gain * y[t]

with ``y`` the reconstructed residual in nm, then ``c`` clipped to
``+-limit``; the DM command is ``-(c @ m2c)``: the mirror takes the opposite
of the integrated wavefront. Everything works in place on preallocated
float32 arrays.
"""

from __future__ import annotations

import numpy as np


def integrate(c: np.ndarray, y: np.ndarray, gy: np.ndarray, keep: float, limit: float,
              scratch: np.ndarray) -> None:
    """One leaky-integrator step in place.

    Parameters
    ----------
    c : ndarray (n,) float32
        Integrated command, nm; updated in place.
    y : ndarray (n,) float32
        Reconstructed residual of this frame, nm.
    gy : ndarray (n,) float32
        ``gain * modal_gain`` per mode.
    keep : float
        ``1 - leak``.
    limit : float
        Clip of each coefficient, nm.
    scratch : ndarray (n,) float32
        Work space.
    """
    np.multiply(gy, y, out=scratch)
    np.multiply(c, np.float32(keep), out=c)
    np.add(c, scratch, out=c)
    np.clip(c, -limit, limit, out=c)


def project(c: np.ndarray, m2c: np.ndarray, out: np.ndarray) -> np.ndarray:
    """DM command ``-(c @ m2c)`` into ``out`` (flat, actuators), no allocation."""
    np.dot(c, m2c, out=out)
    np.negative(out, out=out)
    return out


def woofer_ramps(shape) -> np.ndarray:
    """Default woofer tip and tilt shapes (2, rows*cols): ramps of +-1 um at the edges.

    Tip varies along the rows (top-bottom), tilt along the columns
    (left-right), matching the pupil-flux signals of
    :func:`models.preprocess.tip_tilt_signals`.
    """
    rows, cols = shape
    y = np.linspace(-1.0, 1.0, rows)[:, None] * np.ones((1, cols))
    x = np.ones((rows, 1)) * np.linspace(-1.0, 1.0, cols)[None, :]
    return np.stack([y.ravel(), x.ravel()]).astype(np.float32)


def reference_loop(ys: np.ndarray, gains: np.ndarray, leaks: np.ndarray, modal_gains: np.ndarray,
                   limit: float, m2c: np.ndarray, closed: np.ndarray) -> np.ndarray:
    """The DM commands a loop produces for a sequence of residuals (for tests).

    ``ys`` (T, n); ``gains``, ``leaks``, ``closed`` (T,) per frame. Frames with
    the loop open leave the command unchanged. Returns (T, n_act) float32.
    """
    n = ys.shape[1]
    c = np.zeros(n, np.float32)
    scratch = np.empty(n, np.float32)
    out = np.empty((len(ys), m2c.shape[1]), np.float32)
    cmd = np.zeros(m2c.shape[1], np.float32)
    for t, y in enumerate(ys):
        if closed[t]:
            gy = (np.float32(gains[t]) * modal_gains).astype(np.float32)
            integrate(c, y.astype(np.float32), gy, 1.0 - float(leaks[t]), limit, scratch)
            project(c, m2c, cmd)
        out[t] = cmd
    return out
