"""Reading training data: chunked ``.npz`` files of WFS frames and coefficients.

A dataset is a directory of chunk files (sorted by name), each holding

``frames``
    (n, H, W) uint16 or float32, camera counts.
``coeffs``
    (n, n_modes) float32, applied modal coefficients in nm.
``flux``
    scalar or (n,) float, photons per frame at the training flux (the
    magnitude-0 reference of the photon-noise option); camera counts where the
    set's ``dataset.json`` says ``flux_units: "counts"``.
``seed``
    integer, the seed the chunk was generated with (provenance only).
``geometry``
    JSON string: ``frame_shape`` and optionally ``crop_centres`` (4 (row,
    col)), ``pupil_separation_px``, ``pupil_diameter_px``, ``basis``,
    ``m2c_sha256``.

A folder's ``dataset.json`` (``rtcd dataset``) or its chunks' ``condition``
(``rtcd loop-dataset``) may record the simulated bench's optics as ``bench``;
sets whose optics differ in :data:`MIX_KEYS` are not mixed unless asked.
An instrument's set (``rtcctl dataset``) records in its ``dataset.json`` the dark
its raw frames were recorded against (``dark``: the file in the folder and its
sha256, or null), which the models trained on it subtract (:func:`with_dataset_dark`;
sets of other darks are not mixed), and ``flux_units``: ``photons``, or ``counts``
when the camera's conversion was not configured, on which photon noise is refused
(:func:`check_photon_flux`). A set without the record is photons without a dark (the
simulated bench's), or counts for an instrument set of a version before it.

Chunks written uncompressed (``np.savez``) are memory-mapped; compressed ones
are read whole on first use and a few are kept in memory. Numpy only.
"""

from __future__ import annotations

import glob
import hashlib
import io
import json
import os
import struct
import zipfile
from collections import OrderedDict

import numpy as np

from .metadata import basis_identity_mismatch, without_basis_identity

__all__ = ["ChunkedDataset", "ConcatDataset", "open_dataset", "check_same_optics", "MIX_KEYS",
           "training_optics", "model_optics_differences", "split_dataset", "split_indices", "photon_noise", "magnitude_to_flux_scale",
           "check_same_dark", "check_photon_flux", "with_dataset_dark", "em_gain_of"]

_LOCAL_HEADER = struct.Struct("<4s5H3L2H")  # zip local file header, 30 bytes

MIX_KEYS = ("pupil_pixels", "wavelength_wfs", "wfs_bandwidth", "wfs_wavelengths", "q",
            "field_stop", "pyramid_edge_rounding", "static_aberration_nm_rms")
"""The recorded bench settings that change the noise-free frame of a wavefront: sets
that differ in one are not mixed without ``mixed_optics`` (their flux and noise
settings may differ: that is a set of other noise, not of other optics)."""


def _member_memmap(path: str, info: zipfile.ZipInfo) -> np.ndarray:
    """Memory-map an uncompressed .npy member of a zip archive."""
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        fields = _LOCAL_HEADER.unpack(f.read(_LOCAL_HEADER.size))
        if fields[0] != b"PK\x03\x04":
            raise ValueError(f"{path}: bad zip local header for {info.filename}")
        name_len, extra_len = fields[-2], fields[-1]
        f.seek(info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: {info.filename} holds Python objects")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                     order="F" if fortran else "C")


def _member_header(zf: zipfile.ZipFile, name: str):
    with zf.open(name) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(f)
        return np.lib.format.read_array_header_2_0(f)


class ChunkedDataset:
    """All chunk files of a directory seen as one indexable dataset.

    Parameters
    ----------
    directory : str or PathLike
        Folder of ``*.npz`` chunks.
    cache_chunks : int
        How many compressed chunks to keep in memory.

    Raises
    ------
    FileNotFoundError
        If the directory has no chunk.
    ValueError
        If a chunk lacks a key or disagrees with the others (frame shape,
        number of modes, geometry), naming the file.
    """

    def __init__(self, directory, cache_chunks: int = 4):
        directory = os.fspath(directory)
        files = sorted(f for f in glob.glob(os.path.join(directory, "*.npz"))
                       if not f.endswith(".tmp.npz"))     # a writer's unfinished chunk
        if not files:
            raise FileNotFoundError(f"no *.npz chunk in {directory}" if os.path.isdir(directory)
                                    else f"{directory}: no such folder of dataset chunks")
        self.directory = directory
        self.files = files
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._cache_size = max(1, int(cache_chunks))
        self._frames: list[np.ndarray | None] = []
        self._coeffs: list[np.ndarray] = []
        self._flux: list[np.ndarray] = []
        counts = []
        frame_shape = n_modes = geometry = None
        for path in files:
            n, shape, modes, flux, geom, frames_map = self._scan(path)
            if frame_shape is None:
                frame_shape, n_modes, geometry = shape, modes, geom
            elif problem := _mismatch((shape, modes, geom), (frame_shape, n_modes, geometry),
                                      files[0]):
                raise ValueError(f"{path}: {problem}")
            elif "m2c_fingerprint" not in geom:
                geometry = _without_fingerprint(geometry)   # chunks of an older version too
            counts.append(n)
            self._frames.append(frames_map)
            self._flux.append(np.broadcast_to(flux, (n,)))
        self.frame_shape = frame_shape
        self.n_modes = n_modes
        self.geometry = geometry
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.n_frames = int(self._starts[-1])
        self.coeffs = np.concatenate(self._coeffs).astype(np.float32, copy=False)
        self.flux = np.concatenate(self._flux).astype(np.float64)
        record = _read_record(directory)     # dataset.json, read once for all below
        self.optics = _recorded_optics(record, files[0])
        """The simulated bench's recorded settings (``bench``), or None if not recorded."""
        self.dark, self.dark_record, self.flux_units = _recorded_dark(directory, record)
        """The dark the raw frames were recorded against (float32 (H, W), or None), its
        ``dark`` record in dataset.json, and the unit of ``flux``."""
        self.em_gain = np.full(self.n_frames, _recorded_em_gain(record, self.optics))
        """Per frame, the EM gain the camera recorded it at (the instrument's record,
        the simulated bench's ``emccd_gain``; 1 where not recorded): > 1 puts the EM
        register's excess noise into :func:`photon_noise`."""
        if self.dark is not None and self.dark.shape != tuple(frame_shape):
            raise ValueError(f"{directory}: its dark is {list(self.dark.shape)} pixels, its "
                             f"frames {list(frame_shape)}")
        _check_recorded_frames(directory, record, files, self.n_frames)

    def _scan(self, path: str):
        try:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                missing = [k for k in ("frames", "coeffs", "flux", "geometry")
                           if k + ".npy" not in names]
                if missing:
                    raise ValueError(f"{path}: chunk lacks {missing}")
                shape, _, dtype = _member_header(zf, "frames.npy")
                info = zf.getinfo("frames.npy")
                stored = info.compress_type == zipfile.ZIP_STORED
        except zipfile.BadZipFile as exc:
            raise ValueError(f"{path}: not a readable .npz chunk ({exc})") from None
        if len(shape) != 3:
            raise ValueError(f"{path}: frames must be (n, H, W), got {shape}")
        if dtype not in (np.dtype(np.uint16), np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"{path}: frames dtype {dtype} (expected uint16 or float32)")
        with np.load(path, allow_pickle=False) as z:
            coeffs = np.asarray(z["coeffs"], dtype=np.float32)
            flux = np.asarray(z["flux"], dtype=np.float64)
            geometry = json.loads(str(z["geometry"]))
        n = shape[0]
        if coeffs.ndim != 2 or coeffs.shape[0] != n:
            raise ValueError(f"{path}: coeffs shape {coeffs.shape} does not match {n} frames")
        if flux.shape not in ((), (n,)):
            raise ValueError(f"{path}: flux must be a scalar or ({n},), got {flux.shape}")
        if not np.isfinite(coeffs).all():
            row = int(np.argwhere(~np.isfinite(coeffs))[0][0])
            raise ValueError(f"{path}: frame {row}'s mode coefficients hold NaN or Inf")
        bad = ~(np.isfinite(flux) & (flux > 0))
        if bad.any():
            row = int(np.argwhere(np.atleast_1d(bad))[0][0])
            raise ValueError(f"{path}: frame {row}'s flux is {float(np.atleast_1d(flux)[row])}, "
                             f"not a positive number of photons")
        self._coeffs.append(coeffs)
        frames_map = _member_memmap(path, info) if stored else None
        return n, tuple(shape[1:]), coeffs.shape[1], flux, geometry, frames_map

    def __len__(self) -> int:
        return self.n_frames

    def locate(self, index: int) -> tuple[int, int]:
        """(chunk number, index inside the chunk) of a global frame index."""
        return _locate(self._starts, index)

    def _chunk_frames(self, k: int) -> np.ndarray:
        if self._frames[k] is not None:
            return self._frames[k]
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        try:
            with np.load(self.files[k], allow_pickle=False) as z:
                frames = z["frames"]
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise ValueError(f"{self.files[k]}: the frames cannot be read ({exc}): a "
                             f"corrupt chunk; write it again (rtcd dataset --resume after "
                             f"deleting it)") from None
        self._cache[k] = frames
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return frames

    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` (H, W) in camera counts (a read-only view)."""
        k, j = self.locate(int(index))
        return self._chunk_frames(k)[j]

    def frames(self, indices) -> np.ndarray:
        """Stack of frames (len(indices), H, W), in the stored dtype."""
        return np.stack([self.frame(i) for i in indices])

    def crop_centres(self):
        """Pupil centres from the geometry (``crop_centres`` or the separation)."""
        from .preprocess import make_crop_centres
        g = self.geometry
        if "crop_centres" in g:
            return [tuple(c) for c in g["crop_centres"]]
        if "pupil_separation_px" in g:
            return make_crop_centres(self.frame_shape, float(g["pupil_separation_px"]))
        raise ValueError(f"{self.directory}: geometry has neither crop_centres nor "
                         "pupil_separation_px; give the centres explicitly")


class ConcatDataset:
    """Several datasets of the same bench seen as one (``--data A --data B``).

    It has the interface of :class:`ChunkedDataset` (global indices run through
    the parts in order). :func:`split_dataset` splits each part on its own, so a
    frame held out of one dataset stays held out when it is mixed with another.

    Raises
    ------
    ValueError
        If the parts disagree on frame shape, number of modes or geometry (the
        camera, pupil layout and modes must be the same), naming both folders;
        or, without ``mixed_optics``, on the recorded bench's :data:`MIX_KEYS`.
    """

    def __init__(self, parts, mixed_optics: bool = False):
        self.parts = list(parts)
        if not self.parts:
            raise ValueError("no dataset given")
        first = self.parts[0]
        for p in self.parts[1:]:
            problem = _mismatch((p.frame_shape, p.n_modes, p.geometry),
                                (first.frame_shape, first.n_modes, first.geometry),
                                first.directory)
            if problem:
                raise ValueError(f"{p.directory}: {problem}")
        if not mixed_optics:
            check_same_optics(self.parts)
        check_same_dark(self.parts)          # one model subtracts one dark: never mixed
        self.directory = ",".join(p.directory for p in self.parts)
        self.files = [f for p in self.parts for f in p.files]
        self.frame_shape = first.frame_shape
        self.n_modes = first.n_modes
        self.geometry = first.geometry
        sizes = [len(p) for p in self.parts]
        self._starts = np.concatenate([[0], np.cumsum(sizes)])
        self.n_frames = int(self._starts[-1])
        self.part_of = np.repeat(np.arange(len(self.parts)), sizes)
        """Which part (``--data``, in order) each frame comes from."""
        self.coeffs = np.concatenate([p.coeffs for p in self.parts])
        self.flux = np.concatenate([p.flux for p in self.parts])
        self.dark, self.dark_record = first.dark, first.dark_record
        self.em_gain = np.concatenate([p.em_gain for p in self.parts])

    def __len__(self) -> int:
        return self.n_frames

    def locate(self, index: int) -> tuple[int, int]:
        """(part number, index inside the part) of a global frame index."""
        return _locate(self._starts, index)

    def frame(self, index: int) -> np.ndarray:
        k, j = self.locate(int(index))
        return self.parts[k].frame(j)

    def frames(self, indices) -> np.ndarray:
        return np.stack([self.frame(i) for i in indices])

    def crop_centres(self):
        return self.parts[0].crop_centres()


def open_dataset(directories, cache_chunks: int = 4, mixed_optics: bool = False):
    """A :class:`ChunkedDataset` of one folder, a :class:`ConcatDataset` of several
    (``mixed_optics``: also of sets recorded with other bench optics)."""
    if isinstance(directories, (str, os.PathLike)):
        directories = [directories]
    parts = [ChunkedDataset(d, cache_chunks) for d in directories]
    return parts[0] if len(parts) == 1 else ConcatDataset(parts, mixed_optics)


def training_optics(data) -> dict | None:
    """The :data:`MIX_KEYS` settings of the bench that recorded ``data`` (a
    :class:`ChunkedDataset` or :class:`ConcatDataset`): what a model trained on it
    records as ``training_optics``. None when a part has no record or the parts differ
    (``--mixed-optics``)."""
    records = [p.optics for p in getattr(data, "parts", [data])]
    if not records or any(not isinstance(r, dict) for r in records):
        return None
    keyed = [{k: r[k] for k in MIX_KEYS if k in r} for r in records]
    return keyed[0] if all(k == keyed[0] for k in keyed) else None


def model_optics_differences(model_optics, bench: dict | None) -> list:
    """``"camera.sim.K A in its training, B here"`` for each :data:`MIX_KEYS` setting in
    which a model's recorded ``training_optics`` and a bench's settings differ; empty
    when either is unknown (a model made before the record, a real instrument)."""
    if not isinstance(model_optics, dict) or not isinstance(bench, dict):
        return []
    return [f"camera.sim.{k} {model_optics[k]!r} in its training, {bench[k]!r} here"
            for k in MIX_KEYS if k in model_optics and k in bench
            and model_optics[k] != bench[k]]


def check_same_optics(parts) -> None:
    """ValueError naming the folders and each :data:`MIX_KEYS` setting in which two
    sets' recorded benches differ; a set without the record is not compared."""
    known = [p for p in parts if p.optics is not None]
    for p in known[1:]:
        first = known[0]
        differ = [f"{k} {p.optics[k]!r} there, {first.optics[k]!r} in {first.directory}"
                  for k in MIX_KEYS if k in p.optics and k in first.optics
                  and p.optics[k] != first.optics[k]]
        if differ:
            raise ValueError(f"{p.directory} was recorded with other bench optics "
                             f"(camera.sim.{'; camera.sim.'.join(differ)}): mixing them "
                             f"trains one model for two benches; --mixed-optics if that "
                             f"is meant")


def check_same_dark(parts) -> None:
    """ValueError naming both folders when two sets were recorded against other darks
    (or one against a dark, the other without): a model subtracts one dark from every
    frame, so the frames of one of them would be off by the difference (their zero
    level, and the flux they are normalised by)."""
    first = parts[0]
    for p in parts[1:]:
        if p.dark is None and first.dark is None:
            continue
        if p.dark is not None and first.dark is not None and np.array_equal(p.dark, first.dark):
            continue
        raise ValueError(f"{p.directory} was recorded against {_dark_name(p)}, "
                         f"{first.directory} against {_dark_name(first)}: a model subtracts "
                         "one dark from all its frames; train on sets of one dark (record "
                         "them again against the same dark)")


def _dark_name(data) -> str:
    if data.dark is None:
        return "no dark"
    rec = data.dark_record or {}
    return f"the dark {rec.get('file')} (sha256 {str(rec.get('sha256'))[:12]}...)"


def check_photon_flux(data, what: str) -> None:
    """ValueError when photon noise (``what``: the option that asks for it) is asked of a
    set whose flux is in camera counts: the Poisson draw would be made as if each count
    were a photon, wrong by the camera's gain (an EMCCD's counts are photo-electrons
    times its EM gain over its e-/ADU), and the noise, the faint model and the
    magnitudes' figures with it."""
    for p in getattr(data, "parts", [data]):
        if p.flux_units != "photons":
            raise ValueError(
                f"{p.directory}: its flux is in camera {p.flux_units}, not photons "
                f"(dataset.json's flux_units), so {what} would draw the wrong photon noise; "
                "set camera.photons_per_count (photo-electrons per count at the camera's "
                "EM gain) in rtcd's configuration and record the set again with rtcctl "
                "dataset")


def with_dataset_dark(params, data):
    """``params`` (a :class:`models.preprocess.PreprocessParams`) with the dark the
    dataset's raw frames were recorded against, the one a model trained on them must
    subtract; ``params`` as they are for a set without one (the simulated bench's, whose
    frames are photo-electrons)."""
    if data.dark is None:
        return params
    return params.replace(dark=data.dark)


def em_gain_of(data, index: int) -> float:
    """The EM gain frame ``index`` of ``data`` was recorded at (1 for data that does not
    say: a set of another kind, or a test's stand-in)."""
    gains = getattr(data, "em_gain", None)
    return 1.0 if gains is None else float(gains[index])


def _read_record(directory: str) -> dict | None:
    """A set's ``dataset.json`` as a dict, or None (none, unreadable, not an object)."""
    try:
        with open(os.path.join(directory, "dataset.json")) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _recorded_em_gain(record: dict | None, optics: dict | None) -> float:
    """The EM gain a set's frames were recorded at: its dataset.json's ``camera``
    record's ``em_gain`` (``rtcctl dataset``, as the OCAM2K's driver reported it), else
    the simulated bench's recorded ``emccd_gain``, else 1 (unknown: no excess noise)."""
    camera = (record or {}).get("camera")
    gain = camera.get("em_gain") if isinstance(camera, dict) else None
    if gain is None and isinstance(optics, dict):
        gain = optics.get("emccd_gain")
    try:
        gain = float(gain)
    except (TypeError, ValueError):
        return 1.0
    return gain if np.isfinite(gain) and gain > 0 else 1.0


def _recorded_dark(directory: str, record: dict | None):
    """(dark or None, its record, flux units) from a set's ``dataset.json``:
    :data:`rtc.dataset.DARK_FILE`'s frame when ``dark`` names it (its sha256 checked),
    and ``flux_units``; without the record, photons (the simulated bench's), or counts
    for ``rtcctl dataset``'s record of a version before it (its ``flux`` and ``settle``,
    no ``bench``)."""
    if record is None:
        return None, None, "photons"
    units = record.get("flux_units")
    if units is None:
        older = "flux" in record and "settle" in record and "bench" not in record \
            and "format" not in record
        units = "counts" if older else "photons"
    dark = record.get("dark")
    if not isinstance(dark, dict):
        return None, None, units
    path = os.path.join(directory, str(dark.get("file")))
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise ValueError(f"{directory}: its dataset.json records the dark {dark.get('file')}, "
                         f"which cannot be read ({exc.strerror}): the frames are raw and "
                         "need it; put it back") from None
    if hashlib.sha256(raw).hexdigest() != dark.get("sha256"):
        raise ValueError(f"{path}: not the dark the set was recorded against (its sha256 "
                         f"differs from dataset.json's {str(dark.get('sha256'))[:12]}...); "
                         "put that one back")
    frame = np.load(io.BytesIO(raw), allow_pickle=False)
    return np.asarray(frame, np.float32), dark, units


def _check_recorded_frames(directory: str, record: dict | None, files: list,
                           n_frames: int) -> None:
    """ValueError when the chunks hold fewer frames than the set's ``dataset.json`` says
    it was made with: a chunk lost or deleted. The 60/15/25 split depends on the number
    of frames, so frames once held out would be trained on and scored as held out. More
    frames than recorded (a set being extended by a later run) are taken."""
    frames = (record or {}).get("frames")
    if isinstance(frames, bool) or not isinstance(frames, int) or n_frames >= frames:
        return
    missing = ""
    chunk = record.get("chunk")
    have = {os.path.basename(f) for f in files}
    if isinstance(chunk, int) and not isinstance(chunk, bool) and chunk > 0 and all(
            len(h) == 15 and h.startswith("chunk_") and h[6:11].isdigit() for h in have):
        # rtcd dataset's chunk_NNNNN.npz: chunk i holds frames i * chunk on
        gone = [f"chunk_{i:05d}.npz" for i in range(-(-frames // chunk))
                if f"chunk_{i:05d}.npz" not in have]
        if gone:
            missing = (" (missing: " + ", ".join(gone[:5])
                       + (f" and {len(gone) - 5} more" if len(gone) > 5 else "") + ")")
    raise ValueError(f"{directory}: its chunks hold {n_frames} frames, its dataset.json "
                     f"records {frames}{missing}: the 60/15/25 split depends on the number "
                     "of frames, so frames held out before would now be trained on; run the "
                     "command that made the set again to finish it (it resumes), or move "
                     "dataset.json away to use the chunks as they are")


def _recorded_optics(record: dict | None, first_chunk: str) -> dict | None:
    """The ``bench`` record of a set: its ``dataset.json``'s (``rtcd dataset``), else
    its first chunk's ``condition``'s (``rtcd loop-dataset``), else None."""
    bench = (record or {}).get("bench")
    if isinstance(bench, dict):
        return bench
    try:
        with np.load(first_chunk, allow_pickle=False) as z:
            if "condition" not in z.files:
                return None
            bench = json.loads(str(z["condition"])).get("bench")
    except (OSError, ValueError, AttributeError, EOFError):
        return None
    return bench if isinstance(bench, dict) else None


def split_dataset(data, seed: int = 0, fractions=(0.60, 0.15, 0.25)):
    """:func:`split_indices` of a dataset; of a :class:`ConcatDataset`, each part split
    on its own (the same as its folder alone) and the global indices joined."""
    if not isinstance(data, ConcatDataset):
        return split_indices(len(data), seed, fractions)
    out = ([], [], [])
    for start, part in zip(data._starts, data.parts):
        for got, idx in zip(out, split_indices(len(part), seed, fractions)):
            got.append(idx + int(start))
    return tuple(np.concatenate(g).astype(np.int64) for g in out)


def _mismatch(got, want, want_name: str) -> str | None:
    """Why a chunk or dataset (frame shape, number of modes, geometry) is not of the
    same bench as ``want`` (named ``want_name``), or None."""
    shape, modes, geom = got
    want_shape, want_modes, want_geom = want
    if shape != want_shape or modes != want_modes:
        return (f"frames {shape} x {modes} modes differ from {want_name}: {want_shape} x "
                f"{want_modes} modes")
    if without_basis_identity(geom) != without_basis_identity(want_geom):
        return (f"geometry {without_basis_identity(geom)} differs from {want_name}: "
                f"{without_basis_identity(want_geom)}")
    why = basis_identity_mismatch(geom, want_geom)
    return f"its modes are not those of {want_name}: {why}" if why else None


def _locate(starts: np.ndarray, index: int) -> tuple[int, int]:
    """(piece, index inside it) of global frame ``index``; ``starts`` the pieces' first
    indices, then the total."""
    if not 0 <= index < starts[-1]:
        raise IndexError(f"frame index {index} outside 0..{int(starts[-1]) - 1}")
    k = int(np.searchsorted(starts, index, side="right") - 1)
    return k, int(index - starts[k])


def split_indices(n: int, seed: int = 0, fractions=(0.60, 0.15, 0.25)):
    """Seeded random split of ``range(n)`` into train, validation and test.

    Returns
    -------
    train, val, test : ndarray of int64
        Each sorted (for locality of memory-mapped reads); sizes
        ``round(0.60 n)``, ``round(0.15 n)`` and the rest.
    """
    if len(fractions) != 3 or abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) < 0:
        raise ValueError(f"fractions must be 3 values >= 0 adding up to 1, got {fractions}")
    perm = np.random.default_rng(seed).permutation(n)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    return (np.sort(perm[:n_train]), np.sort(perm[n_train:n_train + n_val]),
            np.sort(perm[n_train + n_val:]))


def magnitude_to_flux_scale(magnitude: float) -> float:
    """Flux relative to the training flux (magnitude 0): ``10 ** (-0.4 m)``."""
    return 10.0 ** (-0.4 * magnitude)


def photon_noise(frame: np.ndarray, flux_photons: float, flux_scale: float,
                 rng: np.random.Generator, dark: np.ndarray | None = None,
                 em_gain: float = 1.0) -> np.ndarray:
    """A noisy copy of a frame as seen at ``flux_scale`` times the training flux.

    The dark-subtracted frame is scaled to expected photons so that its
    total is ``flux_photons * flux_scale``, Poisson noise is drawn, and the
    result is brought back to the frame's count scale (plus the dark), so it
    goes through the usual preprocessing unchanged. Read noise is ignored
    (photon noise dominates for EMCCDs), as in the paper. With ``em_gain`` > 1
    (the camera's electron multiplication on, as the set records it:
    :attr:`ChunkedDataset.em_gain`) each pixel's photo-electrons go through the
    EM register as the simulated bench's camera does (a gamma draw of shape n,
    mean n), which doubles the variance: the excess-noise factor sqrt(2) of an
    EMCCD at high gain, without which the augmented frames would be less noisy
    than the camera's at that flux.

    Parameters
    ----------
    frame : ndarray (H, W)
        Noise-free (or high-flux) frame in camera counts.
    flux_photons : float
        Photons per frame at the training flux (magnitude 0).
    flux_scale : float
        Relative flux, e.g. :func:`magnitude_to_flux_scale`.
    rng : numpy.random.Generator
    dark : ndarray (H, W), optional
        Dark frame in counts included in ``frame``.
    em_gain : float
        The EM gain the frames were recorded at; > 1 adds the EM register's excess
        noise (its value only switches it on: the output is in the frame's counts).

    Returns
    -------
    ndarray (H, W) float32
    """
    signal = np.asarray(frame, dtype=np.float64)
    if dark is not None:
        signal = signal - dark
    signal = np.clip(signal, 0.0, None)
    total = signal.sum()
    if not total > 0:
        raise ValueError("frame has no signal to add photon noise to")
    photons_per_count = flux_photons * flux_scale / total
    electrons = rng.poisson(signal * photons_per_count)
    if em_gain > 1:
        electrons = np.where(electrons > 0, rng.gamma(np.maximum(electrons, 1e-30)), 0.0)
    noisy = electrons / photons_per_count
    if dark is not None:
        noisy = noisy + dark
    return noisy.astype(np.float32)


def _without_fingerprint(geometry: dict) -> dict:
    """The geometry less its basis fingerprint (which chunks written by versions
    before it lack: they still belong to one dataset)."""
    return {k: v for k, v in geometry.items() if k != "m2c_fingerprint"}
