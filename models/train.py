"""Train the CNN reconstructor on a chunked dataset (single process or DDP).

Usage::

    python -m models.train --data DIR --out DIR --epochs 30
    torchrun --nproc_per_node=2 -m models.train --data DIR --out DIR ...   # DDP
    python -m models.train --data DIR --out DIR --resume                  # continue
    python -m models.train --data DIR --out FAINT --init RUN/model.pt \\
        --magnitude-range 0 10                                            # "faint" model

Training follows the paper: relative loss (eps 2 nm), Adam lr 0.003 decayed
by 0.96 per epoch, batch 32, L2 1e-5 on the weights of the final (fully
connected) layer as an explicit penalty ``l2 * sum(W**2)`` added to the loss,
60/15/25 split by a seeded permutation.

Photon noise (``--magnitude-range MIN MAX``): for every sample a magnitude m
is drawn uniformly in [MIN, MAX] and the frame is replaced by a Poisson draw
at ``10**(-0.4 m)`` times the training flux (the chunks' ``flux``, photons per
frame, is magnitude 0); see :func:`models.dataset.photon_noise`. The draw
is seeded by (seed, epoch, sample), so a resumed run sees the same noise. A set
whose flux is in camera counts (``flux_units`` in its dataset.json) is refused.

A set recorded on the instrument against a dark (``dark`` in its dataset.json,
``rtcctl dataset``) puts that dark into the model's preprocessing, so the exported
model subtracts it from the raw frames as the training did (with ``--init`` too, whose
crops and normalisation are kept); sets of other darks are not mixed.

Fine-tuning the large-amplitude end (``--init RUN/model.pt --freeze-last
--emphasis 150 0.5``): the last layer stays as ``--init`` has it (e.g. after
:mod:`models.refit`) and only the U-net trains, on batches half of which are
drawn from the training screens of 150 nm RMS and more (:func:`emphasis_batches`,
seeded by (seed, epoch, rank), so ``--resume`` draws the same batches).

Files written to ``--out`` (rank 0 only):

``checkpoint.pt``
    model, optimizer, scheduler, epoch, batch within the epoch, RNG states
    of every rank, history; written every ``--checkpoint-every`` batches and
    at the end of each epoch. ``--resume`` continues from it, also in the
    middle of an epoch.
``model.pt``
    the model with the lowest validation loss so far (:func:`models.cnn.load_model`).
``history.json``, ``losses.png``
    loss curves (PNG when matplotlib is installed).
``test.json``
    test-set loss and RMS of ``model.pt``.
``model.onnx``
    the exported model with its metadata (unless ``--no-export``).

Under ``torchrun`` each process trains on its ``DistributedSampler`` share
with ``--batch-size`` samples per step (gloo on CPU, nccl with CUDA on
``cuda:LOCAL_RANK``): N processes step on N x ``--batch-size`` samples at the
same ``--lr``. Only rank 0 reads ``--out``: the others get the checkpoint and
the best model from it, so the machines of a multi-node run need not share it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import time

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from .cnn import (UNetReconstructor, load_initial_model, load_model, relative_loss,
                  save_model)
from .dataset import (ChunkedDataset, check_photon_flux, em_gain_of, magnitude_to_flux_scale,
                      open_dataset, photon_noise, split_dataset, with_dataset_dark)
from .metadata import mode_description, utc_now
from .preprocess import (PreprocessParams, Preprocessor, pupil_mask_from_images,
                         suggest_norm_constant)

CHECKPOINT_FORMAT = "rtcd.train-checkpoint"
CHECKPOINT_VERSION = 1

# Arguments that define the run: on --resume the checkpoint's values are used.
_RUN_ARGS = ("batch_size", "lr", "lr_decay", "l2_last", "eps_nm", "seed", "split_seed",
             "magnitude_range", "channels", "all_pixels", "init", "init_lr_factor", "dropout",
             "fresh_params", "freeze_last", "emphasis")


_SETUP_ARGS = ("crop_size", "crop_centres", "norm_constant", "basis", "m2c")
"""Options that shape the preprocessing and the mode description of a new run only."""


# --------------------------------------------------------------------- data
class FrameDataset(Dataset):
    """(image4, coeffs) pairs of a subset of a :class:`ChunkedDataset`.

    Images come from the one :class:`models.preprocess.Preprocessor`; with a
    magnitude range, photon noise is drawn first with a generator seeded by
    (seed, epoch, frame index).
    """

    def __init__(self, data: ChunkedDataset, indices, params: PreprocessParams,
                 magnitude_range=None, seed: int = 0):
        self.data = data
        self.indices = np.asarray(indices, dtype=np.int64)
        self.preprocessor = Preprocessor(params, data.frame_shape)
        self.dark = params.dark
        self.magnitude_range = magnitude_range
        self.seed = int(seed)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i):
        index = int(self.indices[i])
        frame = self.data.frame(index)
        if self.magnitude_range is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            magnitude = rng.uniform(*self.magnitude_range)
            frame = photon_noise(frame, self.data.flux[index], magnitude_to_flux_scale(magnitude),
                                 rng, dark=self.dark, em_gain=em_gain_of(self.data, index))
        image = self.preprocessor(frame)
        return torch.from_numpy(image), torch.from_numpy(self.data.coeffs[index].copy())


# ---------------------------------------------------------------- arguments
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m models.train", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, action="append",
                   help="directory of *.npz chunks; repeat it to mix datasets of the same "
                        "bench, each split 60/15/25 on its own")
    p.add_argument("--out", required=True, help="output directory (checkpoints, model, curves)")
    p.add_argument("--mixed-optics", action="store_true",
                   help="mix --data sets recorded with other bench optics (WFS band, "
                        "pupil sampling...; refused without it)")
    p.add_argument("--epochs", type=int, default=30, help="total number of epochs (default 30)")
    p.add_argument("--batch-size", type=int, default=32, help="samples per step per process")
    p.add_argument("--lr", type=float, default=3e-3, help="initial Adam learning rate")
    p.add_argument("--lr-decay", type=float, default=0.96, help="lr factor per epoch")
    p.add_argument("--l2-last", type=float, default=1e-5,
                   help="L2 penalty on the final layer's weights")
    p.add_argument("--eps-nm", type=float, default=2.0, help="epsilon of the relative loss, nm")
    p.add_argument("--seed", type=int, default=0, help="seed of init, shuffling and noise")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 60/15/25 split")
    p.add_argument("--channels", type=int, nargs="+", metavar="C",
                   help="U-net channels per level, one number per level (default 8 16 32); "
                        "with --init, a longer list that starts with the initial model's "
                        "channels adds levels below it (UNetReconstructor.deepened)")
    p.add_argument("--dropout", type=float, nargs=3, metavar=("D1", "D2", "FC"),
                   help="dropout after the first and second convolutions and before the "
                        "fully connected layer (default: the paper's 0.1 0.1 0.3, or the "
                        "--init model's); dropout before a linear layer shrinks its output "
                        "like a ridge penalty, so fine-tune after models.refit with FC 0")
    p.add_argument("--all-pixels", action="store_true",
                   help="feed every crop pixel to the final layer, not only pupil pixels")
    p.add_argument("--crop-size", type=int, default=64, help="crop side in pixels")
    p.add_argument("--crop-centres", type=float, nargs=8, metavar="RC",
                   help="4 pupil centres r c ... (default: from the data's geometry)")
    p.add_argument("--norm-constant", type=float,
                   help="normalisation constant (default: from the training frames)")
    p.add_argument("--magnitude-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="add photon noise at magnitudes uniform in [MIN, MAX] "
                        "(0 = training flux)")
    p.add_argument("--init", help="model.pt or exported .onnx (fp32, fp16, int8 or int4) to start "
                   "from: transfer learning, fine-tuning a shipped model")
    p.add_argument("--init-lr-factor", type=float, default=1.0, metavar="F",
                   help="with --init: the weights taken from the initial model learn at F x "
                        "--lr, the levels --channels adds (and the decoder that reads them) "
                        "at --lr; e.g. 0.1 when deepening, so the trained weights stay "
                        "near their optimum (default 1)")
    p.add_argument("--freeze-last", action="store_true",
                   help="with --init: keep its fully connected layer as it is and train only "
                        "the U-net (e.g. after models.refit, so the convolutions learn to "
                        "feed the refitted read-out)")
    p.add_argument("--emphasis", type=float, nargs=2, metavar=("NM", "FRACTION"),
                   help="draw FRACTION of every batch from the training screens whose modal "
                        "RMS is at least NM nm and the rest from the others (an epoch keeps "
                        "its number of batches); e.g. 150 0.5 for the large-amplitude end")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start again in an OUT that holds a run (its checkpoint and model "
                        "are replaced); without it such an OUT is refused")
    p.set_defaults(fresh_params=None)     # set by --init (names of the added weights)
    p.add_argument("--checkpoint-every", type=int, default=500, metavar="K",
                   help="also checkpoint every K batches (default 500)")
    p.add_argument("--stop-after-batches", type=int, metavar="K",
                   help="checkpoint and stop after K batches in this run (tests, time slots)")
    p.add_argument("--log-every", type=int, default=50, metavar="N",
                   help="progress line every N batches")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch intra-op threads per process")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--basis", help="mode basis name (default: from the data's geometry)")
    p.add_argument("--m2c", help=".npy mode-to-command matrix whose sha256 goes in the model")
    p.add_argument("--no-export", action="store_true", help="do not write model.onnx")
    return p


# ------------------------------------------------------------- distributed
def cuda_index(local_rank: int, visible: int) -> int:
    """The CUDA device of the process of ``local_rank`` among the ``visible`` ones: its
    local rank where each process sees all the node's GPUs (torchrun), the one it sees
    where a scheduler gives each process its own (SLURM's --gpus-per-task=1 leaves one
    visible device, and cuda:LOCAL_RANK would not exist on ranks above 0)."""
    if visible < 1:
        raise SystemExit("--device cuda: no CUDA device is visible to this process")
    if visible == 1:
        return 0
    if local_rank >= visible:
        raise SystemExit(f"LOCAL_RANK {local_rank}: this process sees {visible} CUDA devices "
                         f"(0-{visible - 1}); start at most {visible} processes a machine "
                         "(torchrun --nproc_per_node) or give each its own device")
    return local_rank


class _Dist:
    """Rank, world size and collective helpers; trivial in a single process."""

    def __init__(self, device_arg: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() if device_arg == "auto" else device_arg == "cuda"
        if use_cuda and not torch.cuda.is_available():
            raise SystemExit("--device cuda: CUDA is not available")
        if use_cuda:
            index = cuda_index(self.local_rank, torch.cuda.device_count())
            torch.cuda.set_device(index)
            self.device = torch.device("cuda", index)
        else:
            self.device = torch.device("cpu")
        self.enabled = self.world > 1
        if self.enabled:
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def sum(self, values: list[float]) -> list[float]:
        if not self.enabled:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return t.tolist()

    def gather(self, obj):
        if not self.enabled:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def from_main(self, read):
        """``read()`` run by rank 0 alone, its result (or the error it raised) given to
        every rank: only rank 0 reads ``--out``, so the ranks of another machine need
        not see the same folder, and all of them start from the one checkpoint."""
        result = error = None
        if self.main:
            try:
                result = read()
            except (Exception, SystemExit) as exc:    # raised again on every rank below
                error = exc
        if self.enabled:
            box = [(result, None if error is None else (type(error), str(error)))]
            dist.broadcast_object_list(box, src=0)
            if not self.main:
                result, sent = box[0]
                if sent is not None:
                    try:
                        error = sent[0](sent[1])
                    except Exception:  # noqa: BLE001 - a type not built from its message
                        error = RuntimeError(f"rank 0: {sent[0].__name__}: {sent[1]}")
        if error is not None:
            raise error
        return result

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled:
            dist.destroy_process_group()


def _log(d: _Dist, msg: str) -> None:
    if d.main:
        print(msg, flush=True)


# ------------------------------------------------------------------ states
def _rng_state(device: torch.device) -> dict:
    """The generators' states; of CUDA, the training device's alone (all the machine's
    GPUs' states were saved, which started a CUDA context on each for a CPU run and made
    a resume on a machine with fewer GPUs fail)."""
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": [v.tolist() if isinstance(v, np.ndarray) else v
                       for v in np.random.get_state()]}
    if device.type == "cuda":
        state["cuda_device"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    npy = state["numpy"]
    np.random.set_state((npy[0], np.asarray(npy[1], dtype=np.uint32), *npy[2:]))
    if device.type == "cuda":
        if "cuda_device" in state:
            torch.cuda.set_rng_state(state["cuda_device"], device)
        elif "cuda" in state and device.index is not None \
                and device.index < len(state["cuda"]):     # a checkpoint of before
            torch.cuda.set_rng_state(state["cuda"][device.index], device)


def _atomic_save(obj, path: str) -> None:
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_history(out_dir: str, history: dict) -> None:
    with open(os.path.join(out_dir, "history.json.tmp"), "w") as f:
        json.dump(history, f, indent=1)
    os.replace(os.path.join(out_dir, "history.json.tmp"), os.path.join(out_dir, "history.json"))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    epochs = np.arange(1, len(history["train_loss"]) + 1)
    ax.plot(epochs, history["train_loss"], "o-", label="train")
    ax.plot(epochs, history["val_loss"], "s-", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"relative loss (eps {history['eps_nm']} nm)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "losses.png"), dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------- training
def _evaluate(model, dataset: FrameDataset, d: _Dist, args, batch: int = 256):
    """Mean relative loss and RMS residual (nm) over a dataset, shared by ranks."""
    module = model.module if hasattr(model, "module") else model
    module.eval()
    shard = list(range(d.rank, len(dataset), d.world))
    loss_sum = sq_sum = 0.0
    with torch.no_grad():
        for start in range(0, len(shard), batch):
            items = [dataset[i] for i in shard[start:start + batch]]
            x = torch.stack([it[0] for it in items]).to(d.device)
            y = torch.stack([it[1] for it in items]).to(d.device)
            pred = module(x)
            loss_sum += relative_loss(y, pred, args.eps_nm).item() * len(items)
            sq_sum += torch.sum((y - pred) ** 2).item()
    loss_sum, sq_sum = d.sum([loss_sum, sq_sum])
    n = max(1, len(dataset))
    return loss_sum / n, math.sqrt(sq_sum / n)


def _param_groups(model, args):
    """One group at --lr, or, after --init, the fresh weights at --lr and the initial
    model's at --init-lr-factor x --lr (the same grouping on resume)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    fresh = getattr(args, "fresh_params", None)
    if fresh is None or args.init_lr_factor == 1.0:
        return [{"params": [p for _, p in named], "lr": args.lr}]
    fresh = set(fresh)
    new = [p for n, p in named if n in fresh]
    old = [p for n, p in named if n not in fresh]
    return [g for g in ({"params": new, "lr": args.lr},
                        {"params": old, "lr": args.lr * args.init_lr_factor}) if g["params"]]


def _adam(parameters, lr: float):
    """Adam, with the fused kernel where this torch build has it (3-5x faster on CPU)."""
    parameters = list(parameters)
    try:
        return torch.optim.Adam(parameters, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(parameters, lr=lr)


def _setup(args, data: ChunkedDataset, train_idx, checkpoint):
    """Preprocessing params, model, modes, training info for a new or resumed run."""
    if args.freeze_last and not args.init:
        raise SystemExit("--freeze-last keeps the --init model's last layer: give --init")
    params, model, modes = _build(args, data, train_idx, checkpoint)
    if checkpoint is None and args.dropout is not None:
        try:
            model.set_dropout(args.dropout)
        except ValueError as exc:
            raise SystemExit(f"--dropout: {exc}") from None
    if args.freeze_last:
        model.fc.weight.requires_grad_(False)
        model.fc.bias.requires_grad_(False)
    return params, model, modes


def emphasis_pools(coeffs: np.ndarray, threshold_nm: float, fraction: float):
    """Positions (into the training subset) of the screens at and above, and below,
    ``threshold_nm`` of modal RMS, for ``--emphasis``; SystemExit naming a bad value."""
    if not (threshold_nm > 0 and 0 < fraction < 1):
        raise SystemExit(f"--emphasis: need NM > 0 and 0 < FRACTION < 1, got {threshold_nm} "
                         f"{fraction}")
    size = np.linalg.norm(np.asarray(coeffs, dtype=np.float64), axis=1)
    large, small = np.flatnonzero(size >= threshold_nm), np.flatnonzero(size < threshold_nm)
    if len(large) == 0 or len(small) == 0:
        raise SystemExit(f"--emphasis {threshold_nm:g}: {len(large)} training screens at or "
                         f"above it and {len(small)} below; both must be non-empty")
    return large, small


def emphasis_batches(large, small, fraction: float, batch_size: int, n_batches: int,
                     seed: int, epoch: int, rank: int = 0, world: int = 1):
    """``n_batches`` batches of ``batch_size`` positions, ``round(fraction * batch_size)``
    of each from ``large`` and the rest from ``small``; each pool is gone through in
    fresh random orders (no repeat until it is used up). Seeded by (seed, epoch), so a
    resumed run draws the same batches. Under DDP every rank draws the same
    ``world * n_batches`` batches and keeps every ``world``-th from ``rank``: the ranks
    share out the pools rather than drawing the same screens."""
    # the 0 is where the rank was: one process draws what it drew before the ranks shared
    rng = np.random.default_rng([seed, epoch, 0, 7])
    k_large = min(batch_size - 1, max(1, int(round(fraction * batch_size))))
    n_all = n_batches * world

    def stream(pool, count):
        reps = -(-count // len(pool))
        return np.concatenate([rng.permutation(pool) for _ in range(reps)])[:count]

    a = stream(large, k_large * n_all).reshape(n_all, k_large)
    b = stream(small, (batch_size - k_large) * n_all).reshape(n_all, -1)
    rows = np.concatenate([a, b], axis=1)[rank::world]
    return [sorted(int(i) for i in row) for row in rows]


def _build(args, data: ChunkedDataset, train_idx, checkpoint):
    """:func:`_setup` before the ``--dropout`` override."""
    if checkpoint is not None:
        dark = checkpoint.get("dark")
        params = PreprocessParams.from_dict(checkpoint["preprocess"],
                                            dark=None if dark is None else dark.numpy())
        model = UNetReconstructor.from_config(checkpoint["model_config"],
                                              checkpoint["state_dict"])
        return params, model, checkpoint["modes"]
    args.fresh_params = None          # every weight is new: one learning rate
    geometry = data.geometry
    basis = args.basis or geometry.get("basis", "unknown")
    m2c = np.load(args.m2c) if args.m2c else None
    if m2c is not None and (m2c.ndim != 2 or m2c.shape[0] != data.n_modes):
        raise ValueError(f"--m2c {args.m2c}: shape {m2c.shape}; the data's modes need "
                         f"({data.n_modes}, n_actuators), one row per mode")
    modes = mode_description(basis, data.n_modes, m2c=m2c,
                             m2c_sha256=geometry.get("m2c_sha256"),
                             m2c_fingerprint=geometry.get("m2c_fingerprint"))
    if args.init:
        model, info = load_initial_model(args.init, data, _data_name(args))
        # the normalisation and crops of --init, the dark of the frames trained on
        params = with_dataset_dark(info["preprocess_params"], data)
        have = model.config["channels"]
        if args.channels and list(args.channels) != have:
            if len(args.channels) <= len(have) or list(args.channels[:len(have)]) != have:
                raise SystemExit(f"--init {args.init} has channels {have}; --channels "
                                 f"{list(args.channels)} must repeat them and add levels")
            old = set(model.state_dict())
            deepest = f"dec{model.levels}."
            model = model.deepened(args.channels[len(have):])
            args.fresh_params = sorted(n for n, _ in model.named_parameters()
                                       if n not in old or n.startswith(deepest))
        else:
            args.fresh_params = []
        args.channels = model.config["channels"]
        return params, model, info["modes"]
    centres = (list(zip(args.crop_centres[0::2], args.crop_centres[1::2]))
               if args.crop_centres else data.crop_centres())
    sample = train_idx[:256]
    frames = data.frames(sample)
    norm = args.norm_constant or suggest_norm_constant(frames, centres, args.crop_size,
                                                       dark=data.dark)
    params = PreprocessParams(crop_centres=centres, crop_size=args.crop_size, norm_constant=norm,
                              dark=data.dark)
    images = Preprocessor(params, data.frame_shape).batch(frames)
    mask = None if args.all_pixels else pupil_mask_from_images(images, rel_threshold=0.05)
    std = data.coeffs[train_idx].astype(np.float64).std(axis=0)
    std = np.maximum(std, 1e-3 * max(std.mean(), 1e-6))
    torch.manual_seed(args.seed)
    args.channels = list(args.channels or (8, 16, 32))
    model = UNetReconstructor(data.n_modes, args.crop_size, args.channels, valid_mask=mask,
                              output_scale=std)
    return params, model, modes


def _data_name(args) -> str:
    return " --data ".join(args.data)


def _data_paths(args):
    """The absolute --data folder (a list of them when several are mixed)."""
    paths = [os.path.abspath(d) for d in args.data]
    return paths[0] if len(paths) == 1 else paths


def dataset_identity(data: ChunkedDataset) -> dict:
    """What a resumed run must find again: the chunks (names and sizes), the screens (a
    hash of every frame's mode coefficients and flux), the frames' shape, the geometry
    and each folder's recorded bench optics (the same screens imaged by other optics
    have the same coefficients and chunk sizes), and the sha256 of the dark the frames
    were recorded against when there is one (a set without keeps the identity it had
    before darks were recorded)."""
    import hashlib
    h = hashlib.sha256(np.ascontiguousarray(data.coeffs).data)
    h.update(np.ascontiguousarray(data.flux).data)
    parts = getattr(data, "parts", [data])
    identity = {"chunks": [[os.path.basename(f), os.path.getsize(f)] for f in data.files],
                "screens_sha256": h.hexdigest(),
                "n_modes": int(data.n_modes), "frame_shape": list(data.frame_shape),
                "geometry": json.loads(json.dumps(data.geometry, sort_keys=True, default=str)),
                "optics": [json.loads(json.dumps(p.optics, sort_keys=True, default=str))
                           for p in parts]}
    if data.dark is not None:
        identity["dark_sha256"] = (data.dark_record or {}).get("sha256")
    return identity


def _check_same_data_on_ranks(d, identity: dict, args) -> None:
    """ValueError on every rank unless all of them read the same dataset (each machine
    reads ``--data`` from its own disk: a copy short of a chunk, or of another
    recording, would make them train on other splits and wait for each other)."""
    import hashlib
    mine = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()
    digests = d.gather(mine)
    other = [r for r, h in enumerate(digests) if h != digests[0]]
    if other:
        raise ValueError(f"--data {_data_name(args)}: rank(s) {other} read another dataset "
                         f"than rank 0 (chunks, screens, geometry, optics or dark differ): "
                         f"give every machine the same copy")


def same_dataset(saved: dict, identity: dict) -> bool:
    """Whether a checkpoint's dataset identity is ``identity`` (one saved before the
    optics were part of it is compared without them)."""
    if "optics" not in saved:
        identity = {k: v for k, v in identity.items() if k != "optics"}
    return saved == identity


def _check_args(parser, args) -> None:
    """Refuse impossible numbers before any data is read."""
    def finite(v):
        return v is not None and math.isfinite(v)
    if not (finite(args.init_lr_factor) and args.init_lr_factor >= 0):
        parser.error(f"--init-lr-factor must be a finite number >= 0, got {args.init_lr_factor}")
    for name, v in (("--epochs", args.epochs), ("--batch-size", args.batch_size),
                    ("--crop-size", args.crop_size), ("--checkpoint-every", args.checkpoint_every),
                    ("--log-every", args.log_every)):
        if v < 1:
            parser.error(f"{name} must be >= 1, got {v}")
    if not (finite(args.lr) and args.lr > 0):
        parser.error(f"--lr must be a finite number > 0, got {args.lr}")
    if not (finite(args.lr_decay) and 0 < args.lr_decay <= 1):
        parser.error(f"--lr-decay must be in (0, 1], got {args.lr_decay}")
    if not (finite(args.eps_nm) and args.eps_nm > 0):
        parser.error(f"--eps-nm must be a finite number > 0, got {args.eps_nm}")
    if not (finite(args.l2_last) and args.l2_last >= 0):
        parser.error(f"--l2-last must be a finite number >= 0, got {args.l2_last}")
    if args.channels and any(c < 1 for c in args.channels):
        parser.error(f"--channels must all be >= 1, got {args.channels}")
    if args.norm_constant is not None and not (finite(args.norm_constant)
                                               and args.norm_constant > 0):
        parser.error(f"--norm-constant must be a finite number > 0, got {args.norm_constant}")
    if args.magnitude_range and not (all(map(finite, args.magnitude_range))
                                     and args.magnitude_range[0] <= args.magnitude_range[1]):
        parser.error(f"--magnitude-range needs finite MIN <= MAX, got {args.magnitude_range}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out {args.out}: exists and is not a folder")
    for folder in args.data:
        if not os.path.isdir(folder):
            parser.error(f"--data {folder}: no such folder of dataset chunks")


def train(argv=None) -> int:
    """Run the training CLI; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    if args.threads:
        torch.set_num_threads(args.threads)
    d = _Dist(args.device)
    try:
        return _train(args, d)
    finally:
        d.close()


def _read_out(args, ckpt_path: str):
    """Rank 0's look at ``--out``: refuse one that holds a run (without ``--resume`` or
    ``--overwrite``), make it, and read the checkpoint to resume from (None if none)."""
    if not args.resume and not args.overwrite:
        held = [f for f in ("checkpoint.pt", "model.pt") if
                os.path.exists(os.path.join(args.out, f))]
        if held:
            raise ValueError(f"--out {args.out} holds a training run ({', '.join(held)}): "
                             f"--resume continues it, --overwrite starts again there, or "
                             f"choose another --out")
    os.makedirs(args.out, exist_ok=True)
    if not (args.resume and os.path.exists(ckpt_path)):
        return None
    try:
        checkpoint = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - truncated, garbage, another format
        raise ValueError(f"{ckpt_path}: cannot read the checkpoint ({type(exc).__name__}"
                         f": {str(exc)[:200]}); restore it, delete it to start "
                         f"again, or train without --resume") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise SystemExit(f"{ckpt_path}: not an rtcd training checkpoint")
    return checkpoint


def _train(args, d: _Dist) -> int:
    ckpt_path = os.path.join(args.out, "checkpoint.pt")
    # rank 0 reads --out and every rank resumes from what it read: under torchrun on
    # several machines their folders may differ (node-local, or a stale earlier run)
    checkpoint = d.from_main(lambda: _read_out(args, ckpt_path))
    if d.enabled:       # which machine that is (torchrun's c10d rendezvous picks it)
        import socket
        _log(d, f"{d.world} processes ({dist.get_backend()}): rank 0, on "
                f"{socket.gethostname()}, reads and writes {os.path.abspath(args.out)}")
    if args.resume:
        if checkpoint is not None:
            for key in _RUN_ARGS:
                saved = checkpoint["args"].get(key, getattr(args, key))
                if getattr(args, key) not in (None, saved):
                    _log(d, f"resume: using the checkpoint's {key}={saved!r} "
                            f"(command line {getattr(args, key)!r})")
                setattr(args, key, saved)
            defaults = build_parser()
            for key in _SETUP_ARGS:       # made the checkpoint's preprocessing and modes
                if getattr(args, key) != defaults.get_default(key):
                    _log(d, f"resume: --{key.replace('_', '-')} {getattr(args, key)!r} is "
                            f"not used: the checkpoint's preprocessing and modes are kept")
        else:
            _log(d, f"resume: no checkpoint in {args.out}, starting from scratch")
    data = open_dataset(args.data, mixed_optics=args.mixed_optics)
    if args.magnitude_range:
        check_photon_flux(data, "--magnitude-range")
    train_idx, val_idx, test_idx = split_dataset(data, seed=args.split_seed)
    if min(len(train_idx), len(val_idx), len(test_idx)) == 0:
        raise ValueError(f"--data {_data_name(args)}: {len(data)} frames split into {len(train_idx)} "
                         f"training, {len(val_idx)} validation and {len(test_idx)} test "
                         f"frames; each needs at least one (give at least 4 frames)")
    identity = dataset_identity(data)
    _check_same_data_on_ranks(d, identity, args)
    if checkpoint is not None:
        saved = checkpoint["data"]
        if saved["n_frames"] != len(data):
            raise SystemExit(f"resume: checkpoint was made on {saved['n_frames']} "
                             f"frames, {_data_name(args)} has {len(data)}")
        if "identity" in saved and not same_dataset(saved["identity"], identity):
            raise ValueError(f"resume: the checkpoint was made on another dataset "
                             f"({saved.get('path')}) than --data {_data_name(args)}: its chunks, "
                             f"seeds, modes, geometry, bench optics or dark differ")
        if checkpoint["batch"] and len(checkpoint["ranks"]) != d.world:
            raise ValueError(f"resume: the checkpoint stopped inside an epoch with "
                             f"{len(checkpoint['ranks'])} process(es); resume it with as many "
                             f"(the rest of that epoch is shared out by process)")
    params, model, modes = _setup(args, data, train_idx, checkpoint)
    magnitudes = tuple(args.magnitude_range) if args.magnitude_range else None
    train_set = FrameDataset(data, train_idx, params, magnitudes, seed=args.seed)
    val_set = FrameDataset(data, val_idx, params, magnitudes, seed=args.seed + 1)
    test_set = FrameDataset(data, test_idx, params, magnitudes, seed=args.seed + 2)
    pools = (emphasis_pools(data.coeffs[train_idx], *args.emphasis)
             if args.emphasis else None)

    model.to(d.device)
    net = (torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[d.local_rank] if d.device.type == "cuda" else None)
        if d.enabled else model)
    optimizer = _adam(_param_groups(model, args), args.lr)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=args.lr_decay)
    epoch, batch_start, step = 0, 0, 0
    history = {"epoch": [], "train_loss": [], "val_loss": [], "val_rms_nm": [], "lr": [],
               "eps_nm": args.eps_nm}
    best = math.inf
    partial = [0.0, 0]  # this rank's loss sum and sample count in the current epoch
    if checkpoint is not None:
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        epoch, batch_start, step = checkpoint["epoch"], checkpoint["batch"], checkpoint["step"]
        history, best = checkpoint["history"], checkpoint["best_val_loss"]
        states = checkpoint["ranks"]
        if len(states) == d.world:
            _set_rng_state(states[d.rank]["rng"], d.device)
            partial = list(states[d.rank]["partial"])
        else:
            _log(d, f"resume: checkpoint from {len(states)} processes, running {d.world}: "
                    "RNG streams restart")
            torch.manual_seed(args.seed + 1000 * d.rank + step)
        _log(d, f"resumed from {ckpt_path}: epoch {epoch + 1}, batch {batch_start}, "
                f"step {step}")
    else:
        torch.manual_seed(args.seed + 1000 * d.rank)
    training_info = {"data": _data_paths(args), "n_train": len(train_set),
                     "n_val": len(val_set), "n_test": len(test_set),
                     "training_flux_photons": float(np.mean(data.flux)),
                     "magnitude_range": list(magnitudes) if magnitudes else None,
                     "init": args.init, "world_size": d.world,
                     "args": {k: getattr(args, k) for k in _RUN_ARGS}}
    if d.main:
        with open(os.path.join(args.out, "config.json"), "w") as f:
            json.dump({"preprocess": params.to_dict(), "modes": modes,
                       "model": model.config, "training": training_info}, f, indent=1)

    stop = {"signal": False, "signum": None}

    def _on_signal(signum, frame):  # checkpoint at the next batch boundary
        stop["signal"] = True
        stop["signum"] = signum

    def stopped_code() -> int:
        # 128 + the signal, as a shell reports it: `train && compact` must not pack the
        # model.onnx of an earlier epoch (a rank the signal did not reach says SIGTERM)
        return 128 + int(stop["signum"] or signal.SIGTERM)

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def save_checkpoint(next_epoch, next_batch, loss_partial):
        states = d.gather({"rng": _rng_state(d.device), "partial": loss_partial})
        if d.main:
            _atomic_save({
                "format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
                "model_config": model.config,
                "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "epoch": next_epoch, "batch": next_batch, "step": step,
                "history": history, "best_val_loss": best, "ranks": states,
                "args": {k: getattr(args, k) for k in _RUN_ARGS},
                "preprocess": params.to_dict(),
                "dark": None if params.dark is None else torch.from_numpy(params.dark),
                "modes": modes, "saved": utc_now(),
                "data": {"n_frames": len(data), "identity": identity,
                         "path": _data_paths(args)},
            }, ckpt_path)
        d.barrier()

    batches_run = 0
    try:
        while epoch < args.epochs:
            train_set.epoch = epoch
            if pools is not None:
                n = -(-len(train_set) // (args.batch_size * d.world))
                batches = emphasis_batches(*pools, args.emphasis[1], args.batch_size, n,
                                           args.seed, epoch, d.rank, d.world)
            else:
                sampler = DistributedSampler(train_set, num_replicas=d.world, rank=d.rank,
                                             shuffle=True, seed=args.seed, drop_last=False)
                sampler.set_epoch(epoch)
                order = list(sampler)
                batches = [order[i:i + args.batch_size]
                           for i in range(0, len(order), args.batch_size)]
            # own generator: creating the iterator must not draw from the global
            # RNG, or a resumed run would diverge from an uninterrupted one
            loader = DataLoader(train_set, batch_sampler=batches[batch_start:],
                                num_workers=args.num_workers,
                                generator=torch.Generator().manual_seed(args.seed + epoch))
            net.train()
            loss_sum, loss_n = partial
            partial = [0.0, 0]
            t0 = time.perf_counter()
            for b, (x, y) in enumerate(loader, start=batch_start):
                x, y = x.to(d.device), y.to(d.device)
                optimizer.zero_grad(set_to_none=True)
                loss = relative_loss(y, net(x), args.eps_nm)
                loss.backward()
                # L2 penalty l2 * sum(W**2) on the last layer, added as its
                # gradient 2 * l2 * W in place (the same on every rank, so
                # after DDP's all-reduce): much cheaper than a 9M-element
                # term in the autograd graph
                if model.fc.weight.grad is not None:        # None under --freeze-last
                    model.fc.weight.grad.add_(model.fc.weight.detach(),
                                              alpha=2.0 * args.l2_last)
                optimizer.step()
                step += 1
                batches_run += 1
                batch_loss = loss.item() * len(x)
                loss_sum += batch_loss
                loss_n += len(x)
                # one all-reduce: whether a rank was signalled, and the loss of the batch
                # of all ranks (what one process stepping on them all would print)
                signalled, batch_loss, batch_n = d.sum([1.0 if stop["signal"] else 0.0,
                                                        batch_loss, float(len(x))])
                if d.main and ((b + 1) % args.log_every == 0 or b + 1 == len(batches)):
                    rate = (time.perf_counter() - t0) / max(1, b + 1 - batch_start)
                    print(f"epoch {epoch + 1}/{args.epochs} batch {b + 1}/{len(batches)} "
                          f"loss {batch_loss / batch_n:.4f} lr {scheduler.get_last_lr()[0]:.3e} "
                          f"{1e3 * rate:.1f} ms/batch", flush=True)
                requested = (args.stop_after_batches is not None
                             and batches_run >= args.stop_after_batches)
                interrupted = signalled > 0
                if b + 1 < len(batches) and (requested or interrupted
                                             or (b + 1) % args.checkpoint_every == 0):
                    save_checkpoint(epoch, b + 1, [loss_sum, loss_n])
                    if requested or interrupted:
                        why = "signal" if interrupted else f"--stop-after-batches {batches_run}"
                        _log(d, f"stopped at epoch {epoch + 1} batch {b + 1} ({why}); "
                                f"checkpoint {ckpt_path}; continue with --resume")
                        return stopped_code() if interrupted else 0
            train_loss = d.sum([loss_sum, loss_n])
            train_loss = train_loss[0] / max(1.0, train_loss[1])
            val_loss, val_rms = _evaluate(net, val_set, d, args)
            history["epoch"].append(epoch + 1)
            history["train_loss"].append(train_loss)
            history["val_loss"].append(val_loss)
            history["val_rms_nm"].append(val_rms)
            history["lr"].append(scheduler.get_last_lr()[0])
            _log(d, f"epoch {epoch + 1}/{args.epochs} done: train loss {train_loss:.4f} "
                    f"val loss {val_loss:.4f} val RMS {val_rms:.2f} nm")
            if not (math.isfinite(train_loss) and math.isfinite(val_loss)):
                raise SystemExit(f"epoch {epoch + 1}: the {'training' if not math.isfinite(train_loss) else 'validation'} "
                                 f"loss is not finite: the weights diverged (a smaller --lr?) "
                                 f"or a frame holds NaN/Inf; nothing of this epoch is kept")
            if val_loss < best and d.main:
                save_model(os.path.join(args.out, "model.pt"), model, params, modes,
                           dict(training_info, epoch=epoch + 1, val_loss=val_loss,
                                val_rms_nm=val_rms))
            best = min(best, val_loss)
            scheduler.step()
            epoch += 1
            batch_start = 0
            save_checkpoint(epoch, 0, [0.0, 0])
            if d.main:
                _write_history(args.out, history)
            if (args.stop_after_batches is not None and batches_run >= args.stop_after_batches
                    and epoch < args.epochs):
                _log(d, f"stopped after epoch {epoch} (--stop-after-batches); "
                        "continue with --resume")
                return 0
            # a signal during the epoch's last batch or its validation: honoured here, not
            # after one more batch (with one batch an epoch, never)
            if d.sum([1.0 if stop["signal"] else 0.0])[0] > 0 and epoch < args.epochs:
                _log(d, f"stopped after epoch {epoch} (signal); checkpoint {ckpt_path}; "
                        "continue with --resume")
                return stopped_code()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)

    _finish(args, d, test_set, modes, training_info)
    return 0


def _finish(args, d: _Dist, test_set: FrameDataset, modes: dict, training_info: dict) -> None:
    """Test-set score of the best model and its ONNX export."""
    best_path = os.path.join(args.out, "model.pt")
    held = {}

    def read_best():        # rank 0's model.pt, sent to the ranks of other machines
        held["model"], held["info"] = load_model(best_path)
        return (held["model"].config, held["model"].state_dict(),
                held["info"]["training"].get("epoch"))

    config, state, best_epoch = d.from_main(read_best)
    model = held["model"] if "model" in held else UNetReconstructor.from_config(config, state)
    model.to(d.device)      # where _evaluate puts the test frames (cuda:LOCAL_RANK)
    test_loss, test_rms = _evaluate(model, test_set, d, args)
    _log(d, f"test: loss {test_loss:.4f} RMS {test_rms:.2f} nm ({len(test_set)} samples, "
            f"best epoch {best_epoch})")
    if d.main:
        _write_results(args, model, held["info"], test_set, modes, training_info, test_loss,
                       test_rms)
    # every rank leaves together: a rank that tears its process group down while rank 0
    # is still exporting aborts in gloo's threads
    d.barrier()


def _write_results(args, model, info, test_set, modes, training_info, test_loss,
                   test_rms) -> None:
    with open(os.path.join(args.out, "test.json"), "w") as f:
        json.dump({"test_loss": test_loss, "test_rms_nm": test_rms,
                   "n_test": len(test_set), "model": os.path.join(args.out, "model.pt"),
                   "epoch": info["training"].get("epoch")}, f, indent=1)
    if not args.no_export:
        from .dataset import training_optics
        from .export import export_onnx
        magnitudes = training_info["magnitude_range"]
        path = export_onnx(model.cpu(), os.path.join(args.out, "model.onnx"),
                           info["preprocess_params"], {
                               "basis": modes["basis"], "m2c_sha256": modes.get("m2c_sha256"),
                               "m2c_fingerprint": modes.get("m2c_fingerprint"),
                               "training_flux_photons": training_info["training_flux_photons"],
                               "training_magnitude_range": magnitudes,
                               "training_optics": training_optics(test_set.data),
                               "frame_shape": test_set.data.frame_shape,
                               "extra": {"test_loss": test_loss, "test_rms_nm": test_rms,
                                         "init": args.init}})
        print(f"exported {path}", flush=True)


def main() -> None:
    from .errors import run_cli
    sys.exit(run_cli(train, "models.train"))


if __name__ == "__main__":
    main()
