"""Export a trained CNN to ONNX with the metadata the running loop needs.

The file carries everything :class:`models.onnx_backend.OnnxReconstructor`
needs to prepare frames for it: metadata properties ``rtcd.<key>`` holding
JSON (keys listed in :data:`models.onnx_backend.METADATA_KEYS`).
"""

from __future__ import annotations

import copy
import os
import warnings

import numpy as np
import torch

from .compact import gather_as_elements
from .errors import ModelError
from .metadata import encode_array, mode_description, to_json, utc_now
from .onnx_backend import METADATA_PREFIX, ONNX_FORMAT_VERSION

__all__ = ["export_onnx", "INPUT_NAME", "OUTPUT_NAME"]

INPUT_NAME = "image4"
OUTPUT_NAME = "modes_nm"

_METADATA_ARGS = {"basis", "m2c", "m2c_sha256", "m2c_fingerprint", "training_flux_photons",
                  "training_magnitude_range", "training_optics", "frame_shape", "extra",
                  "created"}


def _metadata_props(module, preprocess_params, metadata: dict) -> dict:
    unknown = sorted(set(metadata) - _METADATA_ARGS)
    if unknown:
        raise ValueError(f"unknown metadata key(s) {unknown}; known: {sorted(_METADATA_ARGS)}")
    if "basis" not in metadata:
        raise ValueError("metadata must name the mode 'basis' (e.g. 'fourier')")
    if preprocess_params.crop_size != module.config["crop_size"]:
        raise ValueError(f"preprocess crop_size {preprocess_params.crop_size} differs from the "
                         f"model's {module.config['crop_size']}")
    modes = mode_description(metadata["basis"], module.n_modes, m2c=metadata.get("m2c"),
                             m2c_sha256=metadata.get("m2c_sha256"),
                             m2c_fingerprint=metadata.get("m2c_fingerprint"))
    magnitudes = metadata.get("training_magnitude_range")
    flux = metadata.get("training_flux_photons")
    frame_shape = metadata.get("frame_shape")
    props = {
        "format_version": ONNX_FORMAT_VERSION,
        **preprocess_params.to_dict(),
        "modes": modes,
        "units": modes["units"],
        "output_scale": module.output_scale.detach().cpu().numpy().astype(float),
        "training_flux_photons": None if flux is None else float(flux),
        "training_magnitude_range": None if magnitudes is None else
        [float(magnitudes[0]), float(magnitudes[1])],
        "frame_shape": None if frame_shape is None else [int(n) for n in frame_shape],
        # the simulated bench's settings of the training data (models.dataset.MIX_KEYS),
        # None for a real instrument's or an unrecorded set
        "training_optics": metadata.get("training_optics"),
        "architecture": dict(module.config, valid_pixels_only=module.valid_index is not None),
        "created": metadata.get("created") or utc_now(),
        "extra": dict(metadata.get("extra") or {}),
    }
    if preprocess_params.dark is not None:
        props["dark"] = encode_array(preprocess_params.dark)
    return {METADATA_PREFIX + k: to_json(v) for k, v in props.items()}


def export_onnx(model, path, preprocess_params, metadata: dict, *, opset: int = 17,
                exporter: str = "torchscript", verify: bool = True) -> str:
    """Export ``model`` (eval mode, CPU) to an ONNX file with rtcd metadata.

    Parameters
    ----------
    model : UNetReconstructor (or a DDP wrapper of one)
        The trained network; it is copied, the original is left untouched.
    path : str or PathLike
        Output ``.onnx`` file (written atomically, weights inside the file).
    preprocess_params : PreprocessParams
        The preprocessing the model was trained with.
    metadata : dict
        ``basis`` (str, required), ``m2c`` (mode-to-command matrix, hashed
        and fingerprinted) or ``m2c_sha256`` and ``m2c_fingerprint``,
        ``training_flux_photons`` (photons per frame),
        ``training_magnitude_range`` ((min, max) or None), ``frame_shape``,
        ``created`` (defaults to now), ``extra`` (free-form dict).
    opset : int
        ONNX opset version (>= 17).
    exporter : {'torchscript', 'dynamo'}
        torch exporter; 'dynamo' needs the ``onnxscript`` package.
    verify : bool
        Load the file with onnxruntime and compare with torch on a random
        image (relative tolerance 1e-4).

    Returns
    -------
    str
        The path written.

    Raises
    ------
    ValueError
        On bad arguments (unknown metadata key, opset < 17, crop size mismatch).
    ModelError
        If verification finds the ONNX output differs from torch.
    """
    import onnx

    if opset < 17:
        raise ValueError(f"opset must be >= 17, got {opset}")
    if exporter not in ("torchscript", "dynamo"):
        raise ValueError(f"exporter must be 'torchscript' or 'dynamo', got {exporter!r}")
    module = model.module if hasattr(model, "module") else model
    module = copy.deepcopy(module).cpu().eval()
    props = _metadata_props(module, preprocess_params, metadata)
    size = module.config["crop_size"]
    example = torch.zeros(1, 4, size, size)
    path = os.fspath(path)
    tmp = path + ".tmp.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=".*feature will be removed.*")
        warnings.filterwarnings("ignore", message=".*LeafSpec.*is deprecated.*")
        if exporter == "torchscript":
            torch.onnx.export(module, (example,), tmp, dynamo=False, opset_version=opset,
                              input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                              dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
                              do_constant_folding=True)
            proto = onnx.load(tmp)
        else:
            batch = torch.export.Dim("batch", min=1, max=4096)
            program = torch.onnx.export(module, (example,), dynamo=True, opset_version=opset,
                                        input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                        dynamic_shapes=({0: batch},), verbose=False)
            proto = program.model_proto
    gather_as_elements(proto)
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save_model(proto, tmp, save_as_external_data=False)
    os.replace(tmp, path)
    if verify:
        _verify(module, path)
    return path


def _verify(module, path: str) -> None:
    from .onnx_backend import OnnxReconstructor
    size = module.config["crop_size"]
    rng = np.random.default_rng(0)
    image = rng.uniform(0.0, 1.0, size=(4, size, size)).astype(np.float32)
    with torch.no_grad():
        expected = module(torch.from_numpy(image[None]))[0].numpy()
    got = OnnxReconstructor(path).apply(image)
    scale = max(float(np.max(np.abs(expected))), 1e-12)
    err = float(np.max(np.abs(got - expected))) / scale
    if not np.isfinite(err) or err > 1e-4:
        raise ModelError(f"{path}: ONNX output differs from torch by {err:.2e} (relative)")
