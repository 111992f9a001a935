"""Make an ONNX network built elsewhere into an rtcd reconstructor file.

A researcher's own network (trained in any framework and exported to ONNX)
runs in rtcd's reconstructor process once it carries the metadata that the
process needs to feed it and to read it (see :mod:`models.onnx_backend`):
the preprocessing (crop centres and size, normalisation, dark frame) and
the mode basis of its outputs. ``python -m models.stamp SRC DST --like REF``
copies those from a reconstructor of the same loop (an rtcd ``.onnx`` or
linear ``.npz``, e.g. the shipped one or the loop's calibration), checks
that the network fits them (one float32 input ``(1 or batch, 4, S, S)``
with S the crop size, one float32 output ``(1 or batch, n_modes)`` in nm),
writes DST and loads it back the way the loop does, running it once on a
flat image: a network that does not load, or gives a non-finite or
mis-shaped output, is refused and nothing is written. With a linear REF the
network's response to small known wavefronts is compared with REF's
(:func:`measure_gain`): a gain outside :data:`MIN_GAIN`-:data:`MAX_GAIN`
(outputs in um for nm, say) is refused unless ``allow_gain_mismatch``.

``--m2c M2C.npy`` describes the modes by the loop's mode-to-command matrix
instead (its basis fingerprint, which rtcd compares with
``controller.m2c`` at start and on a swap), for a network with another
number of modes than REF. The network's own metadata properties are kept,
except those of rtcd (``rtcd.*``), which are replaced.

``python -m models.stamp R.npy DST.npz --like REF.npz`` makes a reconstruction
matrix of one's own (nm of each mode per unit of normalised intensity, one row
per valid pixel of the linear model REF) into a linear model of the loop
(:func:`stamp_linear`).
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile

import numpy as np

from .errors import ModelError, check_out_file
from .metadata import fingerprints_mismatch, mode_description, to_json, utc_now
from .onnx_backend import check_output

__all__ = ["stamp_onnx", "stamp_linear"]


def _network_io(model) -> tuple[list, list]:
    """The graph's real inputs (not initialisers) and its outputs, as (name, elem_type,
    dims) with a dim given as an int or as its symbolic name."""
    init = {t.name for t in model.graph.initializer}

    def describe(v):
        t = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
                for d in t.shape.dim]
        return v.name, t.elem_type, dims

    inputs = [describe(v) for v in model.graph.input if v.name not in init]
    outputs = [describe(v) for v in model.graph.output]
    return _with_runtime_dims(model, inputs), _with_runtime_dims(model, outputs, False)


def _with_runtime_dims(model, described: list, inputs: bool = True) -> list:
    """``described`` with each tensor's dims as onnxruntime (which runs it in the loop)
    sees them, where the file leaves them out or symbolic: a converter's output declared
    without a shape, or ``(batch, 'unk__1')``, has ``(batch, n_modes)`` by onnxruntime's
    shape inference and runs in the loop, but was refused here."""
    def complete(dims):
        return bool(dims) and all(isinstance(d, int) for d in dims[1:])

    if all(complete(d) for _, _, d in described):
        return described
    try:
        import onnxruntime
        session = onnxruntime.InferenceSession(model.SerializeToString(),
                                               providers=["CPUExecutionProvider"])
    except Exception:  # noqa: BLE001 - not loadable: the load after stamping names why
        return described
    seen = {v.name: [d if isinstance(d, int) else (d or "?") for d in v.shape]
            for v in (session.get_inputs() if inputs else session.get_outputs())}
    return [(n, t, seen.get(n, d) if not complete(d) else d) for n, t, d in described]


def _check_network(src: str, model, crop_size: int) -> int:
    """The network's number of modes; ModelError naming what does not fit rtcd."""
    from onnx import TensorProto
    inputs, outputs = _network_io(model)
    if len(inputs) != 1 or len(outputs) != 1:
        raise ModelError(f"{src}: rtcd feeds one input and reads one output; this network "
                         f"has inputs {[i[0] for i in inputs]} and outputs "
                         f"{[o[0] for o in outputs]}")
    (iname, itype, idims), (oname, otype, odims) = inputs[0], outputs[0]
    for what, name, t in (("input", iname, itype), ("output", oname, otype)):
        if t != TensorProto.FLOAT:
            raise ModelError(f"{src}: {what} {name!r} is {TensorProto.DataType.Name(t)}; rtcd "
                             "needs float32 (export the network in float32; models.compact can "
                             "then store its weights smaller)")

    def batch_ok(d):
        return d == 1 or isinstance(d, str)

    if len(idims) != 4 or not batch_ok(idims[0]) or idims[1:] != [4, crop_size, crop_size]:
        raise ModelError(f"{src}: input {iname!r} has shape {idims}; rtcd feeds (1 or batch, "
                         f"4, {crop_size}, {crop_size}): the four pupil crops of the reference "
                         "model's crop size")
    if len(odims) != 2 or not batch_ok(odims[0]) or not isinstance(odims[1], int) \
            or odims[1] < 1:
        raise ModelError(f"{src}: output {oname!r} has shape {odims}; rtcd reads (1 or batch, "
                         "n_modes) with a fixed number of modes")
    return int(odims[1])


def _modes(src: str, what: str, like: str, reference, n_modes: int, m2c, basis) -> dict:
    """The mode description of ``src``'s ``n_modes`` outputs: ``like``'s, or the m2c's."""
    ref_modes = dict(reference.modes)
    if m2c is not None:
        m2c = np.asarray(m2c)
        if not np.issubdtype(m2c.dtype, np.number) or np.iscomplexobj(m2c) \
                or not np.all(np.isfinite(m2c)) or not np.any(m2c):
            raise ModelError(f"the m2c must hold finite real numbers, not all zero (dtype "
                             f"{m2c.dtype})")
        if m2c.ndim != 2 or m2c.shape[0] != n_modes:
            raise ModelError(f"{src}: {what} has {n_modes} outputs; --m2c has shape "
                             f"{m2c.shape}, expected ({n_modes}, n_actuators)")
        return mode_description(basis or ref_modes.get("basis", "unknown"), n_modes, m2c=m2c)
    if n_modes != reference.n_modes:
        raise ModelError(f"{src}: {what} has {n_modes} outputs and {like} "
                         f"reconstructs {reference.n_modes} modes; give the loop's "
                         f"mode-to-command matrix (--m2c) for {what} of other modes")
    if basis:
        ref_modes["basis"] = basis
    return ref_modes


def stamp_linear(src: str, dst: str, like: str, *, m2c: np.ndarray | None = None,
                 basis: str | None = None, extra: dict | None = None,
                 allow_gain_mismatch: bool = False) -> dict:
    """Write ``dst`` (.npz): the reconstruction matrix of ``src`` (.npy, nm of each mode per
    unit of normalised intensity, one row per valid pixel of ``like``, a linear model of
    the loop) with ``like``'s reference frame, valid pixels, preprocessing and modes (or
    ``m2c``'s). Its gain is checked against ``like``'s as a network's is
    (:func:`measure_gain`; a matrix in um for nm is refused unless
    ``allow_gain_mismatch``). Raises ModelError naming what does not fit; nothing is
    written then."""
    from rtc.config import ConfigError, _load_npy

    from .linear import LinearModel
    from .onnx_backend import load_reconstructor
    check_out_file(dst, src, like)
    reference = load_reconstructor(like)
    if reference.kind != "linear":
        raise ModelError(f"{like}: a matrix takes the reference frame and the valid pixels of "
                         "a linear model (.npz) of the loop, e.g. its calibration's linear.npz")
    try:
        R = _load_npy(src, src)
    except ConfigError as exc:
        raise ModelError(f"{src}: {exc.expected}") from None
    n_valid = reference.n_valid_pixels
    if R.ndim != 2 or n_valid not in R.shape:
        raise ModelError(f"{src}: a matrix of shape {R.shape}; expected ({n_valid}, n_modes): "
                         f"one row per valid pixel of {like} (in the order of its valid_mask, "
                         "as rtcd calibrate's interaction.npy has them as columns)")
    if R.shape[0] != n_valid:
        raise ModelError(f"{src}: a matrix of shape {R.shape}, the transpose of what rtcd "
                         f"applies: ({n_valid} valid pixels, n_modes); save its transpose")
    if not np.issubdtype(R.dtype, np.floating):
        raise ModelError(f"{src}: the matrix is {R.dtype}; it must hold floating-point numbers")
    if not np.all(np.isfinite(R)):
        raise ModelError(f"{src}: {int(np.sum(~np.isfinite(R)))} of the matrix's values are "
                         "NaN or infinite")
    modes = _modes(src, "the matrix", like, reference, R.shape[1], m2c, basis)
    try:
        model = LinearModel(R, reference.reference, reference.valid_mask,
                            reference.preprocess_params, modes,
                            {**(extra or {}), "stamped_from": os.path.basename(src),
                             "metadata_like": os.path.basename(like), "created": utc_now()})
    except ValueError as exc:
        raise ModelError(f"{src}: {exc} (nothing written to {dst})") from None
    gain = _checked_gain(model, reference, modes, src, like, allow_gain_mismatch)
    model.save(dst)
    return {"out": dst, "n_modes": model.n_modes, "n_valid_pixels": n_valid,
            "basis": modes.get("basis"), "fingerprint": "m2c_fingerprint" in modes,
            **_gain_summary(gain)}


MAX_FLAT_WAVEFRONT_NM = 50.0
"""The most wavefront RMS (nm) a network may give on the flat-wavefront image: the
shipped CNN gives 2.5 nm there, the linear model 0."""


def _has_reference_image(reference) -> bool:
    ref = getattr(reference, "reference", None)
    size = reference.preprocess_params.crop_size
    return ref is not None and np.shape(ref) == (4, size, size)


def _flat_image(reference) -> np.ndarray:
    """A flat-wavefront-like input for the check run: the linear model's reference image,
    or uniform crops normalised as the loop normalises a frame."""
    ref = getattr(reference, "reference", None)
    shape = (4, reference.preprocess_params.crop_size, reference.preprocess_params.crop_size)
    if ref is not None and np.shape(ref) == shape:
        return np.asarray(ref, np.float32)
    p = reference.preprocess_params
    value = (p.norm_constant / np.prod(shape)) if p.flux_normalise else 1.0
    return np.full(shape, value, np.float32)


GAIN_PROBE_MODES = 10
"""The gain check's wavefronts are in the reference's lowest modes: the ones every
network reads best (a network regularised for faint stars, as the shipped faint CNN,
reads its high modes at a few percent of their size, which is no units error)."""
GAIN_PROBE_RMS_NM = 10.0
"""RMS of wavefront (nm) of each of the gain check's wavefronts: within the linear
range of the pyramid (the optical gain is 0.98 at 25 nm) and well above the noise."""
GAIN_PROBES = 8
"""Number of the gain check's wavefronts, each applied with both signs."""
MIN_GAIN, MAX_GAIN = 0.2, 5.0
"""The band of gains (the network's response over the reference's) that is accepted.
Networks in nm of wavefront read 0.5-1 there (the shipped CNN 0.73, the faint one 0.55,
the linear model itself 1); a unit error is a factor of 1000 (um or pm for nm) or about
100-1000 (radians or waves of phase), and a loop at its usual gains does not run
beyond this band (5 times its gain is unstable, a fifth of it barely corrects)."""


def _gain_probe_images(reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images that the linear model ``reference`` reads as known small wavefronts.

    For mode amplitudes A (:data:`GAIN_PROBES` random wavefronts of
    :data:`GAIN_PROBE_RMS_NM` nm RMS in the lowest :data:`GAIN_PROBE_MODES` modes), the
    intensity changes D = R (R^T R)^-1 A are the smallest ones that R^T reads as A: with
    R the regularised inverse of the loop's interaction matrix, about that matrix's
    response to A (the part of it that R reads). Returns (reference + D, reference - D, A^T),
    the images as (n, 4, S, S) float32."""
    R = reference.R
    n_modes = R.shape[1]
    k = min(GAIN_PROBE_MODES, n_modes)
    amplitudes = np.zeros((n_modes, GAIN_PROBES))
    amplitudes[:k] = np.random.default_rng(20240).standard_normal((k, GAIN_PROBES))
    amplitudes *= GAIN_PROBE_RMS_NM / np.linalg.norm(amplitudes, axis=0)
    gram = (R.T @ R).astype(np.float64)
    try:
        x = np.linalg.solve(gram, amplitudes)
    except np.linalg.LinAlgError:       # a rank-deficient R: the least-squares image
        x = np.linalg.lstsq(gram, amplitudes, rcond=None)[0]
    change = (R @ x.astype(np.float32)).T                       # (n, n_valid)
    flat = np.broadcast_to(reference.reference.reshape(1, -1),
                           (GAIN_PROBES, reference.reference.size))
    idx = np.flatnonzero(reference.valid_mask)
    images = []
    for sign in (1, -1):
        im = np.array(flat, np.float32)
        im[:, idx] += sign * change
        images.append(im.reshape((GAIN_PROBES,) + reference.reference.shape))
    return images[0], images[1], amplitudes.T


def _gain_cause(gain: float) -> str:
    """What a gain outside the band likely means, in words."""
    if not gain > 0:
        return ("it answers the wavefront with the opposite sign or not at all: its modes' "
                "signs are not the loop's, it reconstructs the correction instead of the "
                "wavefront, or it does not respond to these images")
    if gain < MIN_GAIN:
        return (f"its outputs are {1 / gain:.3g} times too small: um instead of nm (a factor "
                "1000), radians or waves of phase instead of nm, modes normalised otherwise "
                "than nm RMS, or a network made for other optics")
    return (f"its outputs are {gain:.3g} times too large: pm instead of nm (a factor 1000), "
            "modes normalised otherwise than nm RMS, or a network made for other optics")


def measure_gain(model, reference) -> dict:
    """The response of ``model`` to the linear model ``reference``'s probe images
    (:func:`_gain_probe_images`) relative to ``reference``'s own: the least-squares
    scale from the reference's modal response to the model's, push minus pull (so a
    constant offset, as on the flat image, and even-order terms cancel).

    Returns {"gain", "gain_range" (of the single wavefronts), "modes", "rms_nm",
    "wavefronts"}."""
    plus, minus, _ = _gain_probe_images(reference)
    ours = (np.asarray(reference.predict(plus), np.float64)
            - np.asarray(reference.predict(minus), np.float64)) / 2
    theirs = np.empty_like(ours)
    for i in range(len(plus)):      # one image at a time, as the loop runs it
        theirs[i] = (check_output(model, plus[i], "a gain-check image").astype(np.float64)
                     - check_output(model, minus[i], "a gain-check image")) / 2
    each = np.sum(theirs * ours, axis=1) / np.sum(ours * ours, axis=1)
    return {"gain": float(np.sum(theirs * ours) / np.sum(ours * ours)),
            "gain_range": [float(each.min()), float(each.max())],
            "modes": int(min(GAIN_PROBE_MODES, reference.n_modes)),
            "rms_nm": GAIN_PROBE_RMS_NM, "wavefronts": GAIN_PROBES}


def stamp_onnx(src: str, dst: str, like: str, *, m2c: np.ndarray | None = None,
               basis: str | None = None, training_flux_photons: float | None = None,
               extra: dict | None = None, allow_large_flat_output: bool = False,
               allow_gain_mismatch: bool = False) -> dict:
    """Write ``dst``: the network ``src`` with rtcd's metadata, taken from the
    reconstructor file ``like`` (see the module docstring). Returns a summary.

    Raises ModelError (or ValueError for arguments) naming what was wrong; on any
    error nothing is left at ``dst``.
    """
    import onnx

    from .onnx_backend import METADATA_PREFIX, ONNX_FORMAT_VERSION, load_reconstructor
    check_out_file(dst, src, like)
    if not os.path.isfile(src):
        raise ModelError(f"{src}: no such file")
    if training_flux_photons is not None and not (math.isfinite(training_flux_photons)
                                                  and training_flux_photons > 0):
        raise ValueError(f"training_flux_photons must be a finite number > 0, got "
                         f"{training_flux_photons!r}")
    reference = load_reconstructor(like)
    params = reference.preprocess_params
    try:
        model = onnx.load(src)
    except Exception as exc:  # noqa: BLE001 - protobuf, onnx and OS errors alike: named
        raise ModelError(f"{src}: not a readable ONNX model ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    n_modes = _check_network(src, model, params.crop_size)
    modes = _modes(src, "the network", like, reference, n_modes, m2c, basis)
    ref_meta = getattr(reference, "metadata", {}) or {}
    flux = training_flux_photons if training_flux_photons is not None else \
        ref_meta.get("training_flux_photons")
    props = {
        "format_version": ONNX_FORMAT_VERSION,
        **params.to_dict(),
        "modes": modes,
        "units": modes["units"],
        "training_flux_photons": None if flux is None else float(flux),
        "frame_shape": ref_meta.get("frame_shape"),
        "created": utc_now(),
        "extra": {**(extra or {}), "stamped_from": os.path.basename(src),
                  "metadata_like": os.path.basename(like)},
    }
    if params.dark is not None:
        from .metadata import encode_array
        props["dark"] = encode_array(params.dark)
    kept = [p for p in model.metadata_props if not p.key.startswith(METADATA_PREFIX)]
    replaced = sorted(p.key for p in model.metadata_props if p.key.startswith(METADATA_PREFIX))
    del model.metadata_props[:]
    for p in kept:
        model.metadata_props.add(key=p.key, value=p.value)
    for k, v in props.items():
        model.metadata_props.add(key=METADATA_PREFIX + k, value=to_json(v))
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(dst)),
                               prefix=f".{os.path.basename(dst)}.", suffix=".tmp.onnx")
    os.close(fd)
    try:
        try:
            onnx.save(model, tmp)
        except Exception as exc:  # noqa: BLE001 - e.g. over protobuf's 2 GB
            raise ModelError(f"{src}: cannot be written as one ONNX file ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''}); networks over "
                             "2 GB are not supported") from None
        stamped = load_reconstructor(tmp)
        out = check_output(stamped, _flat_image(reference), "a flat-wavefront image")
        if out.shape != (n_modes,):
            raise ModelError(f"{src}: gave {out.shape} on a flat image, expected ({n_modes},)")
        flat_nm = float(np.linalg.norm(out.astype(np.float64)))   # orthonormal modes
        if (flat_nm > MAX_FLAT_WAVEFRONT_NM and _has_reference_image(reference)
                and not allow_large_flat_output):
            raise ModelError(
                f"{src}: gives {flat_nm:.4g} nm RMS of wavefront on the loop's flat-wavefront "
                f"image (the reference frame of {like}; the loop's reconstructors give a "
                f"few nm there, over {MAX_FLAT_WAVEFRONT_NM:g} is refused): its output is not "
                "nm of wavefront in these modes, or it was made for other optics; "
                "--allow-large-flat-output writes it anyway")
        gain = _checked_gain(stamped, reference, modes, src, like, allow_gain_mismatch)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)   # as an ordinary new file (mkstemp's is 0600)
        os.replace(tmp, dst)
    except ModelError as exc:   # the loader names the temporary file: name the network
        raise ModelError(f"{str(exc).replace(tmp, src)} (nothing written to {dst})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"out": dst, "n_modes": n_modes, "crop_size": params.crop_size,
            "basis": modes.get("basis"), "fingerprint": "m2c_fingerprint" in modes,
            "replaced_rtcd_keys": replaced,
            "flat_image_output_rms_nm": float(np.sqrt(np.mean(out.astype(np.float64) ** 2))),
            "flat_image_wavefront_rms_nm": flat_nm, **_gain_summary(gain)}


def _checked_gain(model, reference, modes: dict, src: str, like: str,
                  allow_gain_mismatch: bool):
    """:func:`measure_gain` of ``model`` (a network or a matrix stamped from ``src``)
    against ``like``, a ModelError when outside :data:`MIN_GAIN`-:data:`MAX_GAIN` (unless
    ``allow_gain_mismatch``); the reason as a string when the check cannot be made."""
    skipped = _gain_check_skipped(reference, modes)
    if skipped is not None:
        return skipped
    gain = measure_gain(model, reference)
    g = gain["gain"]
    if not MIN_GAIN <= g <= MAX_GAIN and not allow_gain_mismatch:
        raise ModelError(
            f"{src}: answers small known wavefronts with {g:.3g} times the response "
            f"of {like} (the images its calibration implies for {gain['rms_nm']:g} nm "
            f"RMS in its lowest {gain['modes']} modes; reconstructors in nm of wavefront "
            f"read 0.5-1 there, outside {MIN_GAIN:g}-{MAX_GAIN:g} is refused): "
            f"{_gain_cause(g)}; --allow-gain-mismatch writes it anyway")
    return gain


def _gain_summary(gain) -> dict:
    """The summary's ``gain_vs_like`` and ``gain_check`` (the measurement, or why skipped)."""
    if isinstance(gain, str):
        return {"gain_vs_like": None, "gain_check": {"skipped": gain}}
    return {"gain_vs_like": gain["gain"], "gain_check": gain}


def _gain_check_skipped(reference, modes: dict) -> str | None:
    """Why the gain check cannot be made against ``reference`` for a network of
    ``modes``, or None when it can."""
    if not _has_reference_image(reference) or not hasattr(reference, "R"):
        return "--like is not a linear model: no known response to compare with"
    ref_fp = reference.modes.get("m2c_fingerprint")
    fp = modes.get("m2c_fingerprint")
    if fp is not ref_fp and (fp is None or ref_fp is None
                             or fingerprints_mismatch(fp, ref_fp) is not None):
        return "the network's modes (--m2c) are not those of --like"
    return None


def main(argv=None) -> int:
    """``python -m models.stamp SRC DST --like REF [--m2c M2C.npy]``."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m models.stamp",
                                description="give an ONNX network or a reconstruction matrix "
                                            "built elsewhere the metadata of an rtcd "
                                            "reconstructor (from --like), check it and write it")
    p.add_argument("src", help="the network (.onnx): input (1 or batch, 4, S, S) float32, "
                               "output (1 or batch, n_modes) float32 in nm; or a matrix (.npy, "
                               "n_valid_pixels x n_modes, nm per unit of normalised intensity) "
                               "for a linear --like")
    p.add_argument("dst", help="the rtcd reconstructor file to write (.onnx for a network, "
                               ".npz for a matrix)")
    p.add_argument("--like", required=True, metavar="REF",
                   help="a reconstructor of the same loop (.onnx or linear .npz) whose "
                        "preprocessing and modes the network uses")
    p.add_argument("--m2c", metavar="M2C.npy",
                   help="the loop's mode-to-command matrix: describe the outputs by it "
                        "(needed when the network has another number of modes than REF)")
    p.add_argument("--basis", help="name of the mode basis (default REF's)")
    p.add_argument("--training-flux-photons", type=float,
                   help="photons per frame of the network's training data (default REF's)")
    p.add_argument("--extra", metavar="JSON", help="free-form JSON object stored with it")
    p.add_argument("--allow-large-flat-output", action="store_true",
                   help=f"write a network that gives more than {MAX_FLAT_WAVEFRONT_NM:g} nm RMS "
                        "on the flat-wavefront image (refused by default)")
    p.add_argument("--allow-gain-mismatch", action="store_true",
                   help=f"write a network whose response to small wavefronts is not "
                        f"{MIN_GAIN:g}-{MAX_GAIN:g} times a linear --like's (refused by "
                        "default: other units than nm of wavefront)")
    args = p.parse_args(argv)
    matrix = args.src.endswith(".npy")
    if not args.dst.endswith(".npz" if matrix else ".onnx"):
        p.error(f"{args.dst}: the output must be an " + (".npz file (a linear model) for a "
                                                         "matrix" if matrix else ".onnx file"))
    if matrix and (args.training_flux_photons is not None or args.allow_large_flat_output):
        p.error("--training-flux-photons and --allow-large-flat-output are for a network")
    extra = None
    if args.extra:
        def no_constant(name):
            raise ValueError(f"{name} is not a JSON number")
        try:
            extra = json.loads(args.extra, parse_constant=no_constant)
        except ValueError as exc:
            p.error(f"--extra is not JSON: {exc}")
        if not isinstance(extra, dict):
            p.error("--extra must be a JSON object")
    if args.training_flux_photons is not None and not (
            math.isfinite(args.training_flux_photons) and args.training_flux_photons > 0):
        p.error(f"--training-flux-photons must be a finite number > 0, got "
                f"{args.training_flux_photons}")
    m2c = None
    if args.m2c:
        from rtc.config import ConfigError, _load_npy
        try:
            m2c = _load_npy("--m2c", args.m2c)
        except ConfigError as exc:
            p.error(f"--m2c {args.m2c}: {exc.expected}")
    if matrix:
        print(json.dumps(stamp_linear(args.src, args.dst, args.like, m2c=m2c, basis=args.basis,
                                      extra=extra,
                                      allow_gain_mismatch=args.allow_gain_mismatch)))
        return 0
    print(json.dumps(stamp_onnx(args.src, args.dst, args.like, m2c=m2c, basis=args.basis,
                                training_flux_photons=args.training_flux_photons,
                                extra=extra,
                                allow_large_flat_output=args.allow_large_flat_output,
                                allow_gain_mismatch=args.allow_gain_mismatch)))
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.stamp"))
