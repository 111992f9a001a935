"""The CNN reconstructor of Landman et al. 2024 (a small U-net), in torch.

Architecture (for the default ``crop_size=64``, ``channels=(8, 16, 32)``)::

    image4 (N,4,64,64) -conv s2-> e1 (c1,32,32) -conv s2-> e2 (c2,16,16) -conv s2-> e3 (c3,8,8)
                       (dropout 10%)            (dropout 10%)
    e3 -tconv s2-> d3 (c2,16,16); [d3, e2] -tconv s2-> d2 (c1,32,32);
    [d2, e1] -tconv s2-> correction (4,64,64)       ([a, b]: channel concatenation, skip)
    y = image4 + correction -> [valid pixels] -> dropout 30% -> fully connected
      -> x output_scale -> modes (nm)

Every layer of the nonlinear part uses a leaky ReLU except the last
transposed convolution, whose output is the (signed) correction added to
the input image. The direct path image -> fully connected layer lets the
network mimic a linear reconstructor. The output is multiplied by a fixed
``output_scale`` buffer (the training set's modal standard deviation, nm), so
the fully connected layer works with values of order 1.

``channels`` may have any length L >= 1 (the crop side a multiple of
2**L): each level halves the resolution, so deeper levels see more of the
pupil (receptive field of the deepest encoder ~ 2**(L+1) px, 15 px for 3
levels, 63 px for 5) at little cost, since they work on 4x4 or 2x2 pixels.
:meth:`UNetReconstructor.deepened` adds levels under a trained model without
changing its output, so a trained model can be grown and fine-tuned.

The fully connected layer dominates the cost: with ``valid_mask`` it reads
only the pupil pixels (about 9,900 of 16,384 for 56 px pupils).
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import nn

__all__ = ["UNetReconstructor", "relative_loss", "save_model", "load_model",
           "MODEL_FORMAT_NAME", "MODEL_FORMAT_VERSION"]

MODEL_FORMAT_NAME = "rtcd.cnn"
MODEL_FORMAT_VERSION = 1


def mask_from_index(index, crop_size: int) -> np.ndarray:
    """The (4, S, S) bool pupil mask whose flat (C-order) indices are ``index``."""
    mask = np.zeros(4 * crop_size * crop_size, dtype=bool)
    mask[np.asarray(index)] = True
    return mask.reshape(4, crop_size, crop_size)


class UNetReconstructor(nn.Module):
    """U-net reconstructor: (N, 4, S, S) normalised images -> (N, n_modes) nm.

    Parameters
    ----------
    n_modes : int
        Number of modal coefficients.
    crop_size : int
        Side S of each pupil crop in pixels (a multiple of 8).
    channels : sequence of int
        Feature channels of the encoder levels, top (64x64 -> 32x32) first;
        one level per entry (paper-like default: three).
    valid_mask : array of shape (4, S, S) bool, optional
        Pixels fed to the fully connected layer; all pixels when omitted.
    output_scale : float or array of shape (n_modes,)
        Fixed output scale in nm (the training set's modal standard deviation).
    negative_slope : float
        Slope of the leaky ReLU for negative inputs.
    dropout : (float, float, float)
        Dropout after the first and second convolutions and before the fully
        connected layer (paper: 0.1, 0.1, 0.3).
    """

    def __init__(self, n_modes: int, crop_size: int = 64, channels=(8, 16, 32),
                 valid_mask=None, output_scale=1.0, negative_slope: float = 0.01,
                 dropout=(0.1, 0.1, 0.3)):
        super().__init__()
        channels = [int(c) for c in channels]
        if not channels or min(channels) < 1:
            raise ValueError(f"channels must be one or more positive ints, got {channels!r}")
        levels = len(channels)
        if crop_size % (1 << levels):
            raise ValueError(f"crop_size must be a multiple of {1 << levels} for {levels} "
                             f"levels, got {crop_size}")
        if n_modes < 1:
            raise ValueError(f"n_modes must be >= 1, got {n_modes}")
        self.config = {"n_modes": int(n_modes), "crop_size": int(crop_size),
                       "channels": channels, "negative_slope": float(negative_slope),
                       "dropout": [float(d) for d in dropout]}
        self.levels = levels
        below = [4] + channels[:-1]          # channels entering each encoder level
        for k in range(1, levels + 1):       # enc1..encL, decL..dec1 (names kept stable)
            setattr(self, f"enc{k}", nn.Conv2d(below[k - 1], channels[k - 1], 3, stride=2,
                                               padding=1))
            c_in = channels[k - 1] * (1 if k == levels else 2)   # [decoded, skip]
            setattr(self, f"dec{k}", nn.ConvTranspose2d(c_in, below[k - 1], 4, stride=2,
                                                        padding=1))
        self.act = nn.LeakyReLU(negative_slope)
        self.drop1 = nn.Dropout(dropout[0])
        self.drop2 = nn.Dropout(dropout[1])
        self.drop_fc = nn.Dropout(dropout[2])
        n_pixels = 4 * crop_size * crop_size
        if valid_mask is None:
            self.register_buffer("valid_index", None)
            n_in = n_pixels
        else:
            mask = np.asarray(valid_mask, dtype=bool)
            if mask.shape != (4, crop_size, crop_size):
                raise ValueError(f"valid_mask must have shape (4, {crop_size}, {crop_size}), "
                                 f"got {mask.shape}")
            index = torch.as_tensor(np.flatnonzero(mask), dtype=torch.int64)
            if index.numel() == 0:
                raise ValueError("valid_mask selects no pixel")
            self.register_buffer("valid_index", index)
            n_in = index.numel()
        self.fc = nn.Linear(n_in, n_modes)
        scale = torch.as_tensor(np.broadcast_to(np.asarray(output_scale, dtype=np.float32),
                                                (n_modes,)).copy())
        if not torch.all(torch.isfinite(scale)) or torch.any(scale <= 0):
            raise ValueError("output_scale must be finite and > 0")
        self.register_buffer("output_scale", scale)

    @property
    def n_modes(self) -> int:
        """Number of modal coefficients produced."""
        return self.config["n_modes"]

    def valid_mask(self) -> np.ndarray | None:
        """The (4, S, S) bool mask of pixels used by the fully connected layer."""
        if self.valid_index is None:
            return None
        return mask_from_index(self.valid_index.cpu().numpy(), self.config["crop_size"])

    def forward(self, image4: torch.Tensor) -> torch.Tensor:
        """Map (N, 4, S, S) normalised images to (N, n_modes) coefficients in nm."""
        return self.fc(self.drop_fc(self.features(image4))) * self.output_scale

    def features(self, image4: torch.Tensor) -> torch.Tensor:
        """The fully connected layer's input (N, n_in): the corrected image's valid pixels.

        ``forward(x) == fc(features(x)) * output_scale`` in eval mode, so the last
        layer can be refitted in closed form on these (:mod:`models.refit`).
        """
        skips = []
        x = image4
        for k in range(1, self.levels + 1):
            x = self.act(getattr(self, f"enc{k}")(x))
            if k <= 2:
                x = (self.drop1 if k == 1 else self.drop2)(x)
            skips.append(x)
        x = skips.pop()
        for k in range(self.levels, 1, -1):
            x = self.act(getattr(self, f"dec{k}")(x))
            x = torch.cat([x, skips.pop()], dim=1)
        correction = self.dec1(x)
        flat = (image4 + correction).flatten(1)
        if self.valid_index is not None:
            flat = flat.index_select(1, self.valid_index)
        return flat

    def keep_features(self, positions) -> None:
        """Restrict the fully connected layer to some of its inputs, in place.

        ``positions`` index the current :meth:`features` (increasing, unique):
        the valid-pixel mask shrinks to those pixels and the layer keeps their
        weights (its bias unchanged). The U-net is untouched, so the model then
        computes what it did with the other pixels' weights set to zero; a
        closed-form refit (:mod:`models.refit` ``--pixels``) re-solves the kept
        weights. A smaller layer is a faster one: it dominates the model's cost.
        """
        positions = np.asarray(positions, dtype=np.int64).ravel()
        n_in = self.fc.in_features
        if positions.size == 0:
            raise ValueError("keep_features needs at least one input to keep")
        if positions.min() < 0 or positions.max() >= n_in or np.any(np.diff(positions) <= 0):
            raise ValueError(f"keep_features needs increasing, unique positions in "
                             f"[0, {n_in}), got {positions.size} positions from "
                             f"{positions.min()} to {positions.max()}")
        index = (torch.arange(n_in) if self.valid_index is None
                 else self.valid_index.detach().cpu())
        keep = torch.from_numpy(positions)
        fc = nn.Linear(positions.size, self.fc.out_features)
        with torch.no_grad():
            fc.weight.copy_(self.fc.weight.detach().cpu()[:, keep])
            fc.bias.copy_(self.fc.bias.detach().cpu())
        device = self.output_scale.device
        self.fc = fc.to(device)
        self.valid_index = index[keep].to(device)

    def set_dropout(self, rates) -> None:
        """Set the three dropout rates (after the first and second convolutions and
        before the fully connected layer), e.g. to fine-tune without the last one."""
        rates = [float(r) for r in rates]
        if len(rates) != 3 or not all(0.0 <= r < 1.0 for r in rates):
            raise ValueError(f"dropout must be three rates in [0, 1), got {rates}")
        for module, rate in zip((self.drop1, self.drop2, self.drop_fc), rates):
            module.p = rate
        self.config["dropout"] = rates

    def deepened(self, extra_channels) -> "UNetReconstructor":
        """A copy with more U-net levels below the current ones, same output at first.

        Every weight of this model is copied; the new levels start from a random
        init, and the weights by which the old deepest decoder reads the new
        levels start at zero, so the deepened model computes exactly what this
        one does until training moves them. Deeper levels see more of the pupil
        (the receptive field roughly doubles per level) at little cost: they
        work at 4x4 or 2x2 pixels.
        """
        extra = [int(c) for c in extra_channels]
        if not extra:
            raise ValueError("extra_channels is empty")
        cfg = self.config
        grown = UNetReconstructor(cfg["n_modes"], cfg["crop_size"], cfg["channels"] + extra,
                                  valid_mask=self.valid_mask(),
                                  output_scale=self.output_scale.detach().cpu().numpy(),
                                  negative_slope=cfg["negative_slope"], dropout=cfg["dropout"])
        state = grown.state_dict()
        deepest = f"dec{self.levels}.weight"
        for name, value in self.state_dict().items():
            if name == deepest:     # (c_in, c_out, 4, 4): new input channels come first
                w = torch.zeros_like(state[name])
                w[-value.shape[0]:] = value
                state[name] = w
            else:
                state[name] = value.detach().clone()
        grown.load_state_dict(state)
        grown.train(self.training)
        return grown

    @classmethod
    def from_config(cls, config: dict, state_dict: dict | None = None) -> "UNetReconstructor":
        """Rebuild a model from :attr:`config` and, optionally, a state dict."""
        valid_mask = None
        if state_dict is not None and state_dict.get("valid_index") is not None:
            valid_mask = mask_from_index(state_dict["valid_index"].cpu().numpy(),
                                         config["crop_size"])
        model = cls(config["n_modes"], config["crop_size"], config["channels"],
                    valid_mask=valid_mask, negative_slope=config["negative_slope"],
                    dropout=config["dropout"])
        if state_dict is not None:
            model.load_state_dict(state_dict)
        return model


def relative_loss(y_true: torch.Tensor, y_pred: torch.Tensor,
                  eps_nm: float = 2.0) -> torch.Tensor:
    """Relative reconstruction loss of the paper.

    ``mean over the batch of ||y_true - y_pred|| / (||y_true|| + eps_nm)``,
    norms over the modes.

    Parameters
    ----------
    y_true, y_pred : Tensor of shape (N, n_modes)
        True and predicted coefficients in nm.
    eps_nm : float
        Floor of the denominator in nm (2 nm in the paper), so tiny
        aberrations do not dominate.
    """
    residual = torch.linalg.vector_norm(y_true - y_pred, dim=1)
    size = torch.linalg.vector_norm(y_true, dim=1)
    return torch.mean(residual / (size + eps_nm))


def save_model(path, model: UNetReconstructor, preprocess_params, modes: dict,
               training: dict | None = None) -> None:
    """Write a trained model (architecture, weights, preprocessing, modes) to ``path``.

    The file is a torch checkpoint readable with ``weights_only=True``;
    :func:`load_model` rebuilds the model from it (e.g. for ``--init``).
    """
    module = model.module if hasattr(model, "module") else model
    dark = preprocess_params.dark
    payload = {
        "format": MODEL_FORMAT_NAME,
        "format_version": MODEL_FORMAT_VERSION,
        "config": dict(module.config),
        "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
        "preprocess": preprocess_params.to_dict(),
        "dark": None if dark is None else torch.from_numpy(np.asarray(dark, np.float32)),
        "modes": dict(modes),
        "training": dict(training or {}),
    }
    path = os.fspath(path)
    tmp = path + ".tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_model(path, map_location="cpu"):
    """Read a file written by :func:`save_model`.

    Returns
    -------
    model : UNetReconstructor
        In eval mode.
    info : dict
        ``preprocess_params`` (PreprocessParams), ``modes``, ``training``, ``config``.

    Raises
    ------
    ModelError
        Naming the file when it is not an rtcd CNN model.
    """
    from .errors import ModelError
    from .preprocess import PreprocessParams
    path = os.fspath(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        raise ModelError(f"{path}: cannot read torch model ({type(exc).__name__}: {exc})") \
            from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT_NAME:
        raise ModelError(f"{path}: not an {MODEL_FORMAT_NAME} model file")
    if payload.get("format_version") != MODEL_FORMAT_VERSION:
        raise ModelError(f"{path}: format_version {payload.get('format_version')!r} not "
                         f"supported (this code reads {MODEL_FORMAT_VERSION})")
    try:
        model = UNetReconstructor.from_config(payload["config"], payload["state_dict"])
        dark = payload.get("dark")
        params = PreprocessParams.from_dict(payload["preprocess"],
                                            dark=None if dark is None else dark.numpy())
    except (KeyError, ValueError, RuntimeError) as exc:
        raise ModelError(f"{path}: inconsistent model file ({exc})") from None
    model.eval()
    return model, {"preprocess_params": params, "modes": payload["modes"],
                   "training": payload.get("training", {}), "config": payload["config"]}


def load_initial_model(path, data, data_name: str):
    """The ``--init`` model of ``models.train`` and ``models.refit``, checked against the data.

    ``path`` is a ``model.pt`` or an exported ``.onnx`` (:func:`load_model`,
    :func:`load_onnx_model`); ``data`` the dataset it will be trained or
    refitted on (``n_modes``, ``frame_shape``, ``geometry``), ``data_name``
    how the command line named it. Returns ``(model, info)``.

    Raises
    ------
    ModelError
        The file cannot be read as an rtcd CNN, or it has another number of
        modes than the data (the message names the file; the commands'
        :func:`models.errors.run_cli` turns it into one line and exit 2).
    ValueError
        Its modes or frame geometry are not the data's (names both).
    """
    from .errors import ModelError
    from .metadata import model_data_mismatch
    loader = load_onnx_model if str(path).endswith(".onnx") else load_model
    try:
        model, info = loader(path)
    except ModelError as exc:
        raise ModelError(f"--init: {exc}") from None
    if model.n_modes != data.n_modes:
        raise ModelError(f"--init {path}: model has {model.n_modes} modes, the data "
                         f"{data.n_modes}")
    problem = model_data_mismatch(info.get("modes"), info.get("frame_shape"),
                                  data.frame_shape, data.geometry)
    if problem:
        raise ValueError(f"--init {path}: not a model of {data_name}: {problem}")
    return model, info


def load_onnx_model(path):
    """Rebuild a trainable model from an exported rtcd CNN (``.onnx``).

    The inverse of :func:`models.export.export_onnx`, for fine-tuning a shipped
    or deployed model (e.g. ``--init models/shipped/cnn.onnx`` on data newly
    recorded from the instrument). Weights stored as float16
    (``models.compact fp16``), int8 (``models.compact int8``: the fully
    connected layer, dequantised here as ``(q - zero_point) * scale``) or
    4-bit (``models.compact int4``, blockwise scales) come back as float32.

    Returns
    -------
    model, info
        As :func:`load_model`: the model in eval mode and its
        ``preprocess_params``, ``modes``, ``training`` and ``config``.

    Raises
    ------
    ModelError
        Naming the file when it is not an rtcd CNN or a weight is missing or
        has the wrong shape.
    """
    from .errors import ModelError
    from .onnx_backend import METADATA_PREFIX, _read_metadata, preprocess_params_from
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        raise ModelError(f"{path}: reading an ONNX model for training needs the onnx "
                         f"package (pip install onnx)") from None
    path = os.fspath(path)
    try:
        graph_model = onnx.load(path)
    except Exception as exc:  # onnx raises DecodeError and others for a bad file
        raise ModelError(f"{path}: cannot read ONNX model ({type(exc).__name__}: {exc})") \
            from None
    meta = _read_metadata(path, {p.key: p.value for p in graph_model.metadata_props})
    params = preprocess_params_from(path, meta)
    config = meta.get("architecture")
    if not isinstance(config, dict) or "channels" not in config:
        raise ModelError(f"{path}: {METADATA_PREFIX}architecture does not describe an rtcd CNN")
    weights = {i.name: numpy_helper.to_array(i) for i in graph_model.graph.initializer}
    for name, arr in list(weights.items()):          # models.compact fp16
        if name.endswith("_fp16"):
            weights[name[:-5]] = arr.astype(np.float32)
    if "fc.weight" not in weights and "fc.weight_nbits_q" in weights:   # models.compact int4
        from onnx import helper
        from .compact import dequantize_blockwise
        node = next((n for n in graph_model.graph.node
                     if n.op_type == "MatMulNBits" and n.input[1] == "fc.weight_nbits_q"), None)
        if node is None:
            raise ModelError(f"{path}: fc.weight_nbits_q is not the weight of a MatMulNBits node")
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        weights["fc.weight"] = dequantize_blockwise(
            weights["fc.weight_nbits_q"], weights["fc.weight_nbits_scales"],
            int(attrs["bits"]), int(attrs["K"]))
    if "fc.weight" not in weights and "fc.weight_Transposed_quantized" in weights:
        q = weights["fc.weight_Transposed_quantized"].astype(np.float32)
        zero = weights["fc.weight_Transposed_zero_point"].astype(np.float32)
        scale = weights["fc.weight_Transposed_scale"].astype(np.float32)
        weights["fc.weight"] = np.ascontiguousarray(((q - zero) * scale).T)
    try:
        valid_mask = (mask_from_index(weights["valid_index"].ravel(), int(config["crop_size"]))
                      if config.get("valid_pixels_only") else None)
        model = UNetReconstructor(int(config["n_modes"]), int(config["crop_size"]),
                                  config["channels"], valid_mask=valid_mask,
                                  output_scale=weights["output_scale"],
                                  negative_slope=float(config["negative_slope"]),
                                  dropout=config["dropout"])
        state = model.state_dict()
        missing = [k for k in state if k not in weights and k != "valid_index"]
        if missing:
            raise KeyError(f"weights {missing} not in the graph")
        loaded = {k: torch.from_numpy(np.array(weights[k], dtype=np.float32))
                  if k != "valid_index" else state[k] for k in state}
        model.load_state_dict(loaded)
    except (KeyError, ValueError, RuntimeError, IndexError) as exc:
        raise ModelError(f"{path}: cannot rebuild the CNN from this ONNX file ({exc})") from None
    model.eval()
    config = {k: v for k, v in config.items() if k != "valid_pixels_only"}
    return model, {"preprocess_params": params, "modes": meta["modes"],
                   "training": {"extra": meta.get("extra"), "from_onnx": path}, "config": config}
