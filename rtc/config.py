"""The instrument configuration: schema, loading, semantic checks, --simulate.

One YAML file per instrument. :data:`SCHEMA` is the single definition of
every key (type, default, unit); :func:`load_config` validates a file against
it and then checks what depends on several keys or on files (the model's
crops inside the camera frame, the mode-to-command matrix against the model
and the tweeter). Every error is a :class:`ConfigError` naming the key, the
value and what was expected.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import yaml

from .schema import ConfigError, Field, Section, describe, validate

CAMERA_DRIVERS = ("replay", "stream", "sim", "ocam2k")
DM_DRIVERS = ("sim", "stream", "alpao", "bmc", "external")
HARDWARE_TWIN = {"ocam2k": "sim", "alpao": "sim", "bmc": "sim"}


def _process_section(doc: str) -> Section:
    return Section({
        "cpus": Field("cpus", None, "CPU affinity of the process (list of CPU numbers)",
                      nullable=True),
        "rt_priority": Field("int", 0, "SCHED_FIFO priority 1..99; 0 keeps the normal "
                             "scheduler", minimum=0, maximum=99),
        "threads": Field("int", 1, "BLAS / onnxruntime intra-op threads", minimum=1,
                         maximum=64),
        "mlock": Field("bool", False, "lock the process memory (mlockall)"),
        "spin_us": Field("float", 0.0, "poll the input stream this long before blocking, "
                         "microseconds (0: block at once)", minimum=0, maximum=10000),
    }, doc=doc)


def _finite_2x2(v) -> bool:
    def number(x):
        try:
            return not isinstance(x, bool) and isinstance(x, (int, float)) \
                and math.isfinite(float(x))
        except OverflowError:
            return False
    return (isinstance(v, (list, tuple)) and len(v) == 2
            and all(isinstance(r, (list, tuple)) and len(r) == 2 and all(map(number, r))
                    for r in v))


def _positive_shape_2d(v):
    return None if len(v) == 2 else "a 2-D shape [rows, cols]"


def _positive(v):
    return None if v > 0 else "a positive number"


def _ocam2k_section() -> Section:
    return Section({
        "descrambling_file": Field("path", None, "the vendor's descrambling table for this "
                                   "binning (required by the ocam2k driver)", nullable=True),
        "unit": Field("int", 0, "EDT frame-grabber unit", minimum=0, maximum=63),
        "channel": Field("int", 0, "EDT frame-grabber channel", minimum=0, maximum=63),
        "binning": Field("choice", 1, "1: 240x240 pixels; 2: 2x2 binning, 120x120 (the EDT "
                         "configuration loaded must match; camera.shape too)", choices=(1, 2)),
        "num_buffers": Field("int", 64, "frame-grabber ring buffers", minimum=1, maximum=1024),
        "fps": Field("int", None, "frame rate sent at start, frames/s (at most 2100 with "
                     "binning 1, 3700 with 2); null: leave the camera's", nullable=True,
                     minimum=1, maximum=3700),
        "em_gain": Field("int", None, "EM gain sent at start (1..600); null: leave the "
                         "camera's", nullable=True, minimum=1, maximum=600),
        "serial_timeout_s": Field("float", 1.0, "longest wait for a serial reply to begin, s",
                                  minimum=0.01, maximum=60),
        "serial_gap_s": Field("float", 0.05, "a serial reply ends at a pause this long, s",
                              minimum=0.001, maximum=5),
        "edt_devname": Field("str", "pdv", "EDT device name"),
    }, doc="OCAM2K driver options", optional=True)


def _vendor_section(brand: str, open_call: str, stroke_key: str, stroke_doc: str,
                    **more) -> Section:
    """A DM vendor driver's options: the serial, its calibration, and ``more``."""
    return Section({
        "serial": Field("str", doc=f"the DM's serial number ({open_call}(serial))"),
        stroke_key: Field("float", doc=stroke_doc, check=_positive),
        "volume_factor": Field("float", 1.0, "volume factor of this serial's calibration",
                               check=_positive),
        **more,
    }, doc=f"{brand} options", optional=True)


VENDOR_SECTIONS = {
    "alpao": lambda: _vendor_section(
        "ALPAO", "asdk.DM", "max_stroke_um",
        "displacement of a command of 1, um of surface (the calibration of this serial)"),
    "bmc": lambda: _vendor_section(
        "BMC", "BmcDm.open_dm", "act_gain_um",
        "displacement at full voltage, um of surface (displacement = act_gain_um * "
        "command^2)",
        map_file=Field("path", None, "mapping image (.npy, the DM's grid, 0-based actuator index of "
                       "each pixel, -1 for none); default the BMC 2K's 2040 of 50x50",
                       nullable=True)),
}


def _dm_section(which: str, name: str, shape: list, vendor: str) -> Section:
    return Section({
        "driver": Field("choice", "sim", f"{which} DM driver; 'external': the channels belong "
                        "to another program's DM app (MagAO-X), rtcd writes its loop channel "
                        "only", choices=DM_DRIVERS),
        "name": Field("str", name, "stream prefix: <name>disp, <name>disp00..11"),
        "shape": Field("shape", shape, "actuator grid", check=_positive_shape_2d),
        "target": Field("str", None, "stream driver: the foreign stream to write",
                        nullable=True),
        "flat": Field("path", None, f"flat (bias) written to <name>disp00 when the {which} "
                      "process starts (.npy of the DM's shape, um of surface; a BMC's "
                      "actuators only push, so without one every negative command clips); "
                      "null: the channel is left as it is", nullable=True),
        vendor: VENDOR_SECTIONS[vendor](),
        "process": _process_section(f"{which} combiner/driver process"),
    }, doc=f"the {which} DM")


SCHEMA = Section({
    "instance": Field("str", "rtcd", "name of this controller (sockets, logs)"),
    "loop": Field("str", "aol1", "loop name: prefix of the loop streams (<loop>_modevalWFS)"),
    "stream_dir": Field("path", None, "stream directory (default $MILK_SHM_DIR, /milk/shm, "
                        "/tmp)", nullable=True),
    "runtime_dir": Field("path", None, "directory of the command sockets (default "
                         "$RTCD_RUNTIME_DIR, $XDG_RUNTIME_DIR/rtcd, /tmp/rtcd-<uid>)",
                         nullable=True),
    "keep_streams": Field("bool", False, "leave the streams rtcd created in place on stop"),
    "simulation": Field("map", None, "values merged over this file when started with "
                       "--simulate (e.g. the simulated twin's calibration files)", nullable=True),
    "stream_mode": Field("int", 0o660, "permission bits of the stream files rtcd creates",
                         minimum=0, maximum=0o777),
    "stream_cb_frames": Field("int", 64, "circular-buffer frames of the loop streams rtcd "
                              "creates (modal output, tip-tilt, timing, acknowledgements, "
                              "DM channels and sums): a recorder that fell behind takes the "
                              "frames it missed from there; 0: none", minimum=0,
                              maximum=4096),
    "command": Section({
        "endpoint": Field("str", None, "request endpoint; default ipc://<runtime_dir>/"
                          "<instance>.ctl; tcp:// only when set here", nullable=True),
        "publish": Field("str", None, "status/event publish endpoint; default ipc://"
                         "<runtime_dir>/<instance>.pub", nullable=True),
    }, doc="the ZeroMQ command channel"),
    "camera": Section({
        "driver": Field("choice", "replay", "camera driver", choices=CAMERA_DRIVERS),
        "stream": Field("str", "camwfs", "WFS camera stream written (or, for driver "
                        "'stream', read)"),
        "shape": Field("shape", [120, 120], "frame shape [rows, cols], pixels",
                       check=_positive_shape_2d),
        "dtype": Field("choice", "uint16", "frame datatype",
                       choices=("uint16", "int16", "uint32", "float32")),
        "rate_hz": Field("float", 1000.0, "frame rate of replay / simulated cameras, Hz",
                         minimum=0.1, maximum=100000),
        "cbsize": Field("int", 0, "circular-buffer frames of the camera stream", minimum=0,
                        maximum=100000),
        "photons_per_count": Field("float", None, "photo-electrons (detected photons) per "
                                   "camera count above the dark, at the camera's EM gain and "
                                   "readout settings (e- per ADU / EM gain; measure it, and "
                                   "again when the EM gain changes): rtcctl dataset stores "
                                   "each set's flux in photons with it; null: in counts, "
                                   "and photon noise at other magnitudes is refused on "
                                   "such a set (the simulated bench's frames are "
                                   "photo-electrons: 1 there)", nullable=True,
                                   check=_positive),
        "saturation_counts": Field("float", None, "a frame with more than 1% of its pixels "
                                   "at or above this many counts is skipped as saturated "
                                   "(default: the largest value of an integer camera's "
                                   "dtype; none for a float camera)", nullable=True,
                                   minimum=0),
        "replay": Section({
            "file": Field("path", None, "cube of frames (.npy or .fits), (n, rows, cols)",
                          nullable=True),
        }, doc="replay driver", optional=True),
        "ocam2k": _ocam2k_section(),
        "sim": Section({}, doc="simulated bench options", optional=True, open_keys=True),
        "process": _process_section("camera process"),
    }, doc="wavefront sensor camera"),
    "reconstructor": Section({
        "model": Field("path", doc="reconstructor file: linear .npz or ONNX .onnx; null runs "
                       "only the camera and the DMs (for calibration)", nullable=True),
        "external": Field("bool", False, "another program is the reconstructor: it reads the "
                          "camera stream and writes the modal stream (reconstructor.output) "
                          "and, with the tip-tilt loop, <loop>_ttWFS; rtcd runs no "
                          "reconstructor process, the controller creates those streams and "
                          "integrates what that program writes (model must be null; see "
                          "rtc.external)"),
        "input": Field("str", None, "input stream (default: camera.stream)", nullable=True),
        "output": Field("str", None, "modal output stream (default <loop>_modevalWFS)",
                        nullable=True),
        "providers": Field("list", ["cpu"], "onnxruntime execution providers, in order: "
                           "cpu, cuda, tensorrt",
                           check=lambda v: None if v and all(p in ("cpu", "cuda", "tensorrt")
                                                             for p in v)
                           else "a non-empty list of 'cpu', 'cuda', 'tensorrt'"),
        "precision": Field("choice", "float32", "MVM precision of a linear model: float32, or "
                           "int8 (3x faster, ~1% relative error)", choices=("float32", "int8")),
        "dark": Field("path", None, "dark frame file (.npy), camera counts", nullable=True),
        "process": _process_section("reconstructor process"),
    }, doc="the reconstructor process"),
    "controller": Section({
        "enabled": Field("bool", True, "run the controller; false: the reconstructor alone "
                         "feeds another program's modal filter (CACAO drop-in)"),
        "gain": Field("float", 0.4, "loop gain of the leaky integrator", minimum=0, maximum=2),
        "leak": Field("float", 0.01, "leak: c <- (1 - leak) c + gain g y", minimum=0,
                      maximum=1),
        "modal_gains": Field("path", None, "per-mode gain file (.npy, n_modes)", nullable=True),
        "precision": Field("choice", "float32", "precision of the modal-to-actuator MVM: "
                           "float32, or int8 (faster, ~1% relative error on the command)",
                           choices=("float32", "int8")),
        "mode_limit_nm": Field("float", 2000.0, "clip of each modal command, nm RMS",
                               minimum=0),
        "m2c": Field("path", doc="mode-to-command matrix (.npy, n_modes x tweeter "
                     "actuators), micrometres of surface per nm of mode; may be null only "
                     "with reconstructor.model null", nullable=True),
        "closed_at_start": Field("bool", False, "close the loop when rtcd starts"),
        "tweeter_channel": Field("int", 3, "tweeter DM channel the loop writes", minimum=0,
                                 maximum=11),
        "tip_tilt": Section({
            "enabled": Field("bool", True, "run the tip-tilt loop on the woofer"),
            "gain": Field("float", 0.2, "tip-tilt loop gain", minimum=0, maximum=2),
            "leak": Field("float", 0.01, "tip-tilt leak", minimum=0, maximum=1),
            "matrix": Field("list", [[1.0, 0.0], [0.0, 1.0]], "2x2: normalised pupil-flux "
                            "differences (tip, tilt) -> woofer tip/tilt coefficients, um",
                            check=lambda v: None if _finite_2x2(v) else "a 2x2 matrix of "
                                                                        "finite numbers"),
            "matrix_file": Field("path", None, "tt_matrix.json from rtcd calibrate; replaces "
                                 "matrix", nullable=True),
            "woofer_modes": Field("path", None, "woofer tip/tilt shapes (.npy, 2 x woofer "
                                  "actuators), um per coefficient; default linear ramps",
                                  nullable=True),
            "limit_um": Field("float", 5.0, "clip of each tip/tilt coefficient, um",
                              minimum=0),
            "woofer_channel": Field("int", 3, "woofer DM channel the tip-tilt loop writes",
                                    minimum=0, maximum=11),
        }, doc="tip-tilt loop from the four pupils' fluxes"),
        "process": _process_section("controller process"),
    }, doc="the leaky-integrator controller"),
    "dms": Section({
        "woofer": _dm_section("woofer", "dm00", [11, 11], "alpao"),
        "tweeter": _dm_section("tweeter", "dm01", [50, 50], "bmc"),
        "channels": Field("int", 12, "channels per DM (CACAO: 12)", minimum=1, maximum=32),
    }, doc="deformable mirrors"),
    "supervision": Section({
        "restart": Field("choice", "never", "restart a crashed process",
                         choices=("never", "on-failure")),
        "max_restarts": Field("int", 3, "restarts allowed per process", minimum=0,
                              maximum=1000),
        "heartbeat_s": Field("float", 0.5, "status report period of each process, s",
                             minimum=0.05, maximum=10),
        "start_timeout_s": Field("float", 30.0, "time a process may take to report ready, s",
                                 minimum=1, maximum=3600),
        "restart_ready_wait_s": Field("float", 20.0, "how long rtcctl restart waits for the "
                                      "new process to report ready before it answers "
                                      "anyway, s (rtcctl waits 40 s for the answer)", minimum=0,
                                      maximum=30),
    }, doc="process supervision"),
}, doc="rtcd instrument configuration")


def schema_doc() -> str:
    """Every configuration key with its type, default and meaning (the simulated
    bench's ``camera.sim`` keys from its driver)."""
    from drivers.simcam import sim_schema_lines
    lines = describe(SCHEMA)
    at = lines.index("camera.sim: simulated bench options") + 1
    return "\n".join(lines[:at] + sim_schema_lines() + lines[at:])


def _resolve(base: Path, p):
    if p is None:
        return None
    q = Path(os.path.expandvars(os.path.expanduser(p)))
    return str(q if q.is_absolute() else (base / q).resolve())


def simulate(cfg: dict) -> dict:
    """The same instrument with every hardware driver replaced by its simulated twin."""
    cfg = copy.deepcopy(cfg)
    cam = cfg["camera"]
    if cam["driver"] in HARDWARE_TWIN:
        cam["driver"] = HARDWARE_TWIN[cam["driver"]]
    for dm in ("woofer", "tweeter"):
        d = cfg["dms"][dm]
        if d["driver"] in HARDWARE_TWIN:
            d["driver"] = HARDWARE_TWIN[d["driver"]]
    cfg["simulated"] = True
    return cfg


def load_config(path, simulate_hardware: bool = False, overrides: dict | None = None,
                check_files: bool = True) -> dict:
    """Read, validate and check a configuration file.

    Parameters
    ----------
    path : path
        YAML file.
    simulate_hardware : bool
        Replace every hardware driver by its simulated twin (``--simulate``).
    overrides : dict, optional
        Values merged over the file before validation (nested dicts).
    check_files : bool
        Also run :func:`check_config` (files, shapes, the model against the
        camera); without, only the schema is checked.

    Returns
    -------
    dict
        The validated configuration with defaults filled and paths absolute.

    Raises
    ------
    ConfigError
        Naming the key, the value and what was expected.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("<file>", str(path), f"a readable YAML file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError("<file>", str(path), f"a UTF-8 text (YAML) file ({exc.reason} at "
                                               f"byte {exc.start})") from None
    try:
        raw = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        raise ConfigError("<file>", str(path), f"valid YAML ({yaml_problem(exc)})") from None
    overrides = dict(overrides or {})
    if isinstance(raw, dict) and isinstance(overrides.get("simulation"), dict):
        # --set simulation.KEY=... edits the block that --simulate merges
        raw = {**raw, "simulation": _merge(raw.get("simulation") or {},
                                           overrides.pop("simulation"))}
    if simulate_hardware and isinstance(raw, dict) and isinstance(raw.get("simulation"), dict):
        for key in raw["simulation"]:
            if key not in SCHEMA.fields or key == "simulation":
                raise ConfigError(f"simulation.{key}", raw["simulation"][key],
                                  "a top-level key of the configuration (known: "
                                  + ", ".join(sorted(SCHEMA.fields)) + ")", source=str(path))
        raw = _merge(raw, raw["simulation"])
    if overrides and (raw is None or isinstance(raw, dict)):   # else validate names it
        raw = _merge(raw or {}, overrides)
    cfg = validate(raw, SCHEMA, source=str(path))
    base = path.resolve().parent
    _resolve_paths(cfg, base)
    cfg["config_file"] = str(path.resolve())
    cfg["simulated"] = False
    if simulate_hardware:
        cfg = simulate(cfg)
    if check_files:
        check_config(cfg)
    return cfg


def yaml_problem(exc: "yaml.YAMLError") -> str:
    """One line for a YAML parse error: where (1-based line and column) and what, and
    where the construct it was in started; PyYAML's own text spans several lines, each
    mark quoting the source."""
    mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
    if mark is None or not problem:
        return " ".join(str(exc).split())
    out = f"line {mark.line + 1}, column {mark.column + 1}: {problem}"
    context, cmark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
    if context:
        where = (f" at line {cmark.line + 1}, column {cmark.column + 1}"
                 if cmark is not None and (cmark.line, cmark.column) != (mark.line, mark.column)
                 else "")
        out += f" ({context}{where})"
    return out


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (YAML would
    silently keep the last)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:           # an unhashable key: SafeLoader reports it
                break
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice in one mapping",
                    key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve_paths(cfg: dict, base: Path) -> None:
    cam = cfg["camera"]
    if cam["replay"]:
        cam["replay"]["file"] = _resolve(base, cam["replay"]["file"])
    rec = cfg["reconstructor"]
    rec["model"] = _resolve(base, rec["model"])
    rec["dark"] = _resolve(base, rec["dark"])
    ctl = cfg["controller"]
    ctl["m2c"] = _resolve(base, ctl["m2c"])
    ctl["modal_gains"] = _resolve(base, ctl["modal_gains"])
    ctl["tip_tilt"]["woofer_modes"] = _resolve(base, ctl["tip_tilt"]["woofer_modes"])
    ctl["tip_tilt"]["matrix_file"] = _resolve(base, ctl["tip_tilt"]["matrix_file"])
    for key in ("stream_dir", "runtime_dir"):
        cfg[key] = _resolve(base, cfg[key])
    if cam["ocam2k"]:
        cam["ocam2k"]["descrambling_file"] = _resolve(base, cam["ocam2k"]["descrambling_file"])
    bmc = cfg["dms"]["tweeter"]["bmc"]
    if bmc:
        bmc["map_file"] = _resolve(base, bmc["map_file"])
    for which in ("woofer", "tweeter"):
        cfg["dms"][which]["flat"] = _resolve(base, cfg["dms"][which]["flat"])
    sim = cam.get("sim") or {}
    for k, v in list(sim.items()):
        if k.endswith("_file") and isinstance(v, str):
            sim[k] = _resolve(base, v)


_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MADE_BY = {
    os.path.join(_REPO, "build", "sim"): "`make calibrate-sim` (rtcd calibrate --config "
                                         "configs/magaox.yaml --simulate --out build/sim)",
    os.path.join(_REPO, "build", "demo"): "`make demo-assets` (python -m rtc.demo build/demo)",
}
"""The checkout's folders of generated files, and the command that makes each."""


def _need_file(key: str, p) -> None:
    if p is None:
        return
    if os.path.isdir(p):
        raise ConfigError(key, p, "a file (this is a directory)")
    if not os.path.isfile(p):
        folder = os.path.dirname(os.path.abspath(p))
        made = MADE_BY.get(folder)
        raise ConfigError(key, p, "an existing file (not found" +
                          (f"; it is made by {made})" if made else ")"))


def _load_npy(key: str, p, mmap: bool = False) -> np.ndarray:
    _need_file(key, p)
    try:
        with open(p, "rb") as f:
            is_npy = f.read(6) == b"\x93NUMPY"
    except OSError as exc:
        raise ConfigError(key, p, f"a readable .npy array ({exc.strerror})") from None
    if not is_npy:
        raise ConfigError(key, p, "a .npy array (numpy.save); this file has no numpy header")
    try:
        return np.load(p, allow_pickle=False, mmap_mode="r" if mmap else None)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a config error
        raise ConfigError(key, p, f"a readable .npy array ({exc})") from None


def loop_streams(cfg: dict) -> dict:
    """Names of the streams the loop uses."""
    loop = cfg["loop"]
    rec = cfg["reconstructor"]
    ctl = cfg["controller"]
    tw = cfg["dms"]["tweeter"]
    wf = cfg["dms"]["woofer"]
    names = {
        "camera": cfg["camera"]["stream"],
        "input": rec["input"] or cfg["camera"]["stream"],
        "modes": rec["output"] or f"{loop}_modevalWFS",
        "tip_tilt": f"{loop}_ttWFS",
        "recon_time": f"{loop}_recontime",
        "tweeter_loop": f"{tw['name']}disp{ctl['tweeter_channel']:02d}",
        "woofer_loop": f"{wf['name']}disp{ctl['tip_tilt']['woofer_channel']:02d}",
        "tweeter": f"{tw['name']}disp",
        "woofer": f"{wf['name']}disp",
        "tweeter_sources": f"{tw['name']}disp_src",
        "woofer_sources": f"{wf['name']}disp_src",
        "ack": f"{loop}_loopack",
        "science": "camsci",
        "strehl": "strehl",
    }
    cam = cfg["camera"]
    if cam["driver"] == "sim" and (cam.get("sim") or {}).get("truth") is True:
        names["truth"], wrapped = truth_streams(loop)    # the simulated bench's ground truth
        if cam["sim"].get("truth_wrapped") in (True, "rim"):
            names["truth_wrapped"] = wrapped              # what the WFS can see
    return names


def truth_streams(loop: str) -> tuple:
    """The simulated bench's truth streams of loop ``loop``: (the wavefront's, the wrapped
    one's) (``camera.sim.truth``, ``camera.sim.truth_wrapped``)."""
    return f"{loop}_modevalTrue", f"{loop}_modevalTrueWrapped"


_STREAM_KEYS = {"camera": "camera.stream", "input": "reconstructor.input",
                "modes": "reconstructor.output", "tip_tilt": "loop",
                "recon_time": "loop", "ack": "loop", "truth": "loop", "truth_wrapped": "loop",
                "tweeter_loop": "controller.tweeter_channel",
                "woofer_loop": "controller.tip_tilt.woofer_channel",
                "tweeter": "dms.tweeter.name", "woofer": "dms.woofer.name",
                "tweeter_sources": "dms.tweeter.name", "woofer_sources": "dms.woofer.name"}


def _check_names(cfg: dict) -> None:
    """Names that become file names (streams, sockets) are valid and do not collide."""
    for key, value in (("instance", cfg["instance"]), ("loop", cfg["loop"]),
                       ("dms.tweeter.name", cfg["dms"]["tweeter"]["name"]),
                       ("dms.woofer.name", cfg["dms"]["woofer"]["name"])):
        if "/" in value or value in (".", "..") or any(c.isspace() for c in value):
            raise ConfigError(key, value, "a name without '/' or spaces (it names files)")
    if cfg["dms"]["tweeter"]["name"] == cfg["dms"]["woofer"]["name"]:
        raise ConfigError("dms.tweeter.name", cfg["dms"]["tweeter"]["name"],
                          "a name other than dms.woofer.name")
    n = cfg["dms"]["channels"]
    for key, ch in (("controller.tweeter_channel", cfg["controller"]["tweeter_channel"]),
                    ("controller.tip_tilt.woofer_channel",
                     cfg["controller"]["tip_tilt"]["woofer_channel"])):
        if ch >= n:
            raise ConfigError(key, ch, f"a channel in 0..{n - 1} (dms.channels is {n})")
    streams = loop_streams(cfg)
    seen = {}
    for role, name in streams.items():
        if role not in _STREAM_KEYS:
            continue
        if not name or "/" in name or len(name.encode()) >= 80 or any(c.isspace() for c in name):
            raise ConfigError(_STREAM_KEYS[role], name, "a stream name of 1..79 bytes without "
                                                        "'/' or spaces")
        if name in seen and {role, seen[name]} != {"camera", "input"}:
            raise ConfigError(_STREAM_KEYS[role], name,
                              f"a stream name of its own (it is also the {seen[name]} stream, "
                              f"{_STREAM_KEYS[seen[name]]})")
        seen.setdefault(name, role)
    for which in ("tweeter", "woofer"):
        d = cfg["dms"][which]
        channels = {f"{d['name']}disp{k:02d}" for k in range(n)}
        for role in ("camera", "modes", "input"):
            if streams[role] in channels or streams[role] == d.get("target"):
                raise ConfigError(_STREAM_KEYS[role], streams[role],
                                  f"a stream other than the {which}'s DM streams")


PROCESS_KEYS = ("camera", "reconstructor", "controller", "dms.woofer", "dms.tweeter")


def config_warnings(cfg: dict) -> list[str]:
    """What in a valid configuration looks like a mistake without being one for sure
    (a 1-based BMC actuator map): one line each, naming the key; ``rtcd check`` and
    ``rtcd start`` print them with :func:`machine_warnings`."""
    out = []
    for which in ("woofer", "tweeter"):
        d = cfg["dms"][which]
        opts = d.get("bmc") if d["driver"] == "bmc" else None
        if opts and d.get("flat") is None:
            out.append(f"dms.{which}.flat: none: the BMC's actuators only push (0 to "
                       f"act_gain_um), so with {d['name']}disp00 at 0 every negative command "
                       f"clips (the loop trips on saturation, a calibration's pulls are "
                       f"lost); give the flat that holds the mirror mid-stroke")
        if opts and opts.get("map_file"):
            from drivers.bmc import actuator_map_warning
            warning = actuator_map_warning(np.load(opts["map_file"], allow_pickle=False))
            if warning:
                out.append(f"dms.{which}.bmc.map_file: {warning}")
    return out


MLOCK_NEEDS_BYTES = 1 << 30
"""Below this RLIMIT_MEMLOCK an rtcd process's mlockall(MCL_CURRENT | MCL_FUTURE) fails: its
interpreter, numpy and onnxruntime map hundreds of MB (the common default limit is 8 MB)."""


def machine_warnings(cfg: dict) -> list[str]:
    """What this machine will refuse of the process sections (cpus, rt_priority, mlock)
    or cannot give (threads): each process runs anyway, so these are warnings, not
    errors (an instrument's configuration stays usable on a laptop). One line each,
    naming the key."""
    import resource
    usable = sorted(os.sched_getaffinity(0))
    rtprio = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    memlock = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    root = os.geteuid() == 0
    out = []
    for key in PROCESS_KEYS:
        section = cfg
        for part in key.split("."):
            section = section[part]
        proc = section["process"]
        if proc["cpus"]:
            missing = sorted(set(proc["cpus"]) - set(usable))
            if missing:
                kept = sorted(set(proc["cpus"]) & set(usable))
                out.append(f"{key}.process.cpus: CPUs {missing} are not usable here (this "
                           f"process may use {_cpu_ranges(usable)}); " +
                           (f"it will run on {kept} alone" if kept else
                            "the affinity will be refused and it runs on any CPU"))
        if proc["threads"] > len(usable):
            out.append(f"{key}.process.threads: {proc['threads']} threads on the "
                       f"{len(usable)} CPUs this process may use: they will share them")
        prio = proc["rt_priority"]
        if prio > 0 and not root and rtprio != resource.RLIM_INFINITY and prio > rtprio:
            out.append(f"{key}.process.rt_priority: {prio} is above this user's limit "
                       f"(RLIMIT_RTPRIO {rtprio}); SCHED_FIFO will be refused")
        if proc["mlock"] and not root and memlock != resource.RLIM_INFINITY \
                and memlock < MLOCK_NEEDS_BYTES:
            out.append(f"{key}.process.mlock: this user may lock {memlock // 1024} KiB "
                       f"(RLIMIT_MEMLOCK), less than a process of numpy and onnxruntime maps; "
                       f"mlockall will be refused (the systemd unit sets LimitMEMLOCK=infinity)")
    return out


def _cpu_ranges(cpus: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2,5'."""
    parts, start = [], None
    for i, c in enumerate(cpus):
        if start is None:
            start = c
        if i + 1 == len(cpus) or cpus[i + 1] != c + 1:
            parts.append(str(start) if start == c else f"{start}-{c}")
            start = None
    return ",".join(parts)


def _check_ocam2k(cam: dict) -> None:
    from drivers.ocam2k import MAX_FPS, MODES
    opts = cam["ocam2k"]
    if opts is None or opts["descrambling_file"] is None:
        raise ConfigError("camera.ocam2k.descrambling_file", None,
                          "the vendor's descrambling table for the ocam2k driver")
    _need_file("camera.ocam2k.descrambling_file", opts["descrambling_file"])
    binning = opts["binning"]
    shape = list(MODES[binning][0])
    if cam["shape"] != shape:
        raise ConfigError("camera.shape", cam["shape"], f"{shape} with camera.ocam2k.binning "
                                                        f"{binning}")
    if cam["dtype"] != "uint16":
        raise ConfigError("camera.dtype", cam["dtype"], "uint16 with the ocam2k driver (the "
                                                        "camera's 16-bit pixels)")
    if opts["fps"] is not None and opts["fps"] > MAX_FPS[binning]:
        raise ConfigError("camera.ocam2k.fps", opts["fps"], f"at most {MAX_FPS[binning]} "
                                                            f"frames/s with binning {binning}")
    # the table itself (it was read only by the camera process at start, which then failed
    # with rtcd running and `rtcd check` content)
    from drivers.base import DriverError
    from drivers.ocam2k import RAW_ROW_PIXELS, load_descrambling_table
    (rows, cols), raw_height = MODES[binning]
    try:
        load_descrambling_table(opts["descrambling_file"], rows * cols,
                                RAW_ROW_PIXELS * raw_height)
    except DriverError as exc:
        raise ConfigError("camera.ocam2k.descrambling_file", opts["descrambling_file"],
                          f"the vendor's descrambling table for binning {binning} "
                          f"({rows * cols} indices into a raw frame of "
                          f"{RAW_ROW_PIXELS * raw_height} pixels): {exc}") from None


def _check_vendor_dm(which: str, d: dict) -> None:
    """The ALPAO driver drives the woofer, the BMC one the tweeter, with their options."""
    vendor = {"woofer": "alpao", "tweeter": "bmc"}[which]
    if d["driver"] in ("alpao", "bmc") and d["driver"] != vendor:
        raise ConfigError(f"dms.{which}.driver", d["driver"], f"sim, stream, external or "
                                                              f"{vendor} for the {which}")
    if d["driver"] != vendor:
        return
    opts = d[vendor]
    if opts is None:
        raise ConfigError(f"dms.{which}.{vendor}", None, f"the {vendor} driver's options "
                                                         f"(serial and calibration)")
    if vendor == "alpao":
        if d["shape"] != [11, 11]:
            raise ConfigError(f"dms.{which}.shape", d["shape"], "[11, 11] for the ALPAO DM97")
        scale = opts["volume_factor"] / opts["max_stroke_um"]
    else:
        scale = opts["volume_factor"] / opts["act_gain_um"]
        want = [50, 50]
        if opts["map_file"] is not None:
            from drivers.bmc import validate_actuator_map
            key = f"dms.{which}.bmc.map_file"
            amap = _load_npy(key, opts["map_file"])
            try:
                validate_actuator_map(amap)
            except ValueError as exc:
                raise ConfigError(key, opts["map_file"], f"an actuator map: {exc}") from None
            want = list(amap.shape)
        if d["shape"] != want:
            raise ConfigError(f"dms.{which}.shape", d["shape"],
                              f"{want}, the actuator map's shape")
    if not 0 < scale < math.inf:
        raise ConfigError(f"dms.{which}.{vendor}.volume_factor", opts["volume_factor"],
                          "a volume factor whose ratio to the stroke is a finite number")


def check_config(cfg: dict) -> list:
    """Checks that involve several keys or the files they name. Returns the warnings
    found on the way (one line each, naming the key): a reconstructor trained on other
    simulated optics than the bench it is to run on."""
    cam = cfg["camera"]
    _check_names(cfg)
    if cam["driver"] == "sim":
        for key, value, want in (("camera.shape", cam["shape"], [120, 120]),
                                 ("dms.tweeter.shape", cfg["dms"]["tweeter"]["shape"], [50, 50]),
                                 ("dms.woofer.shape", cfg["dms"]["woofer"]["shape"], [11, 11])):
            if list(value) != want:
                raise ConfigError(key, value, f"{want} with the simulated bench (camera.driver "
                                              "sim: MagAO-X's OCAM2K in 2x2 binning, BMC 2K, "
                                              "ALPAO 97)")
        try:
            from drivers.base import DriverError
            from drivers.simcam import SimConfigError, check_sim_camera
            check_sim_camera(cfg)
        except ImportError as exc:
            raise ConfigError("camera.driver", "sim", f"the simulated bench's packages "
                                                      f"(pip install -e '.[bench]'): {exc}") \
                from None
        except SimConfigError as exc:
            raise ConfigError(exc.key, exc.value, exc.expected) from None
        except DriverError as exc:
            raise ConfigError("camera.sim", cam.get("sim"), str(exc)) from None
    if cam["driver"] == "replay":
        f = (cam["replay"] or {}).get("file")
        if f is None:
            raise ConfigError("camera.replay.file", None, "a frame cube file for the replay "
                                                          "driver")
        _need_file("camera.replay.file", f)
        if f.endswith(".npy"):     # the header only: a cube may be large
            cube = _load_npy("camera.replay.file", f, mmap=True)
            if cube.dtype.kind not in "biuf":
                raise ConfigError("camera.replay.file", f, f"a cube of numbers, got "
                                                           f"{cube.dtype}")
            frame = list(cube.shape[-2:]) if cube.ndim in (2, 3) else None
            if frame != cam["shape"]:
                raise ConfigError("camera.replay.file", f,
                                  f"a cube of {cam['shape']} frames (camera.shape), got an "
                                  f"array of shape {cube.shape}")
    if cam["driver"] == "ocam2k":
        _check_ocam2k(cam)
    for dm in ("woofer", "tweeter"):
        d = cfg["dms"][dm]
        if d["driver"] == "stream" and not d["target"]:
            raise ConfigError(f"dms.{dm}.target", None, "the name of the foreign stream the "
                                                        "'stream' driver writes")
        _check_vendor_dm(dm, d)
        if d["flat"] is not None:
            if d["driver"] == "external":
                raise ConfigError(f"dms.{dm}.flat", d["flat"], "null with the external driver "
                                                               "(its DM app owns the flat)")
            flat = _load_npy(f"dms.{dm}.flat", d["flat"])
            if list(flat.shape) != list(d["shape"]) or flat.dtype.kind not in "biuf" \
                    or not np.all(np.isfinite(flat)):
                raise ConfigError(f"dms.{dm}.flat", d["flat"],
                                  f"finite numbers (um of surface) of the DM's shape "
                                  f"{d['shape']}, got {flat.dtype} {list(flat.shape)}")
    for key in ("endpoint", "publish"):
        ep = cfg["command"][key]
        if ep is not None and not ep.startswith(("ipc://", "tcp://")):
            raise ConfigError(f"command.{key}", ep, "an ipc:// or tcp:// endpoint")
    for key in ("stream_dir", "runtime_dir"):
        d = cfg[key]
        if d is not None and os.path.exists(d) and not os.path.isdir(d):
            raise ConfigError(key, d, "a directory (this is a file)")
    rec = cfg["reconstructor"]
    if rec["external"]:
        for key, value, want in (
                ("reconstructor.model", rec["model"], None),
                ("reconstructor.dark", rec["dark"], None),
                ("controller.enabled", cfg["controller"]["enabled"], True)):
            if value != want:
                raise ConfigError(key, value, f"{'null' if want is None else 'true'} with "
                                              "reconstructor.external: true (the other program "
                                              "is the reconstructor, rtcd's controller "
                                              "integrates what it writes)")
    elif rec["model"] is None:
        return []   # camera and DMs only: no loop to check
    elif not cfg["controller"]["enabled"]:
        _need_file("reconstructor.model", rec["model"])
        model = check_model_fits(cfg, rec["model"], None)     # the reconstructor alone
        return model_optics_warnings(cfg, (model.metadata or {}).get("training_optics"),
                                     "reconstructor.model", rec["model"]) + \
            model_dark_warnings(cfg, model, "reconstructor.model", rec["model"])
    else:
        _need_file("reconstructor.model", rec["model"])
    if cfg["controller"]["m2c"] is None:
        raise ConfigError("controller.m2c", None, "a mode-to-command matrix file (.npy) for "
                                                  "the loop")
    m2c = _load_npy("controller.m2c", cfg["controller"]["m2c"])
    n_act = int(np.prod(cfg["dms"]["tweeter"]["shape"]))
    if m2c.ndim != 2 or m2c.shape[1] != n_act:
        raise ConfigError("controller.m2c", cfg["controller"]["m2c"],
                          f"a 2-D matrix (n_modes, {n_act}) for the "
                          f"{cfg['dms']['tweeter']['shape']} tweeter, got shape {m2c.shape}")
    if not np.all(np.isfinite(m2c)):
        raise ConfigError("controller.m2c", cfg["controller"]["m2c"], "finite values")
    if cfg["controller"]["modal_gains"]:
        g = _load_npy("controller.modal_gains", cfg["controller"]["modal_gains"])
        if g.shape != (m2c.shape[0],) or not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ConfigError("controller.modal_gains", cfg["controller"]["modal_gains"],
                              f"{m2c.shape[0]} finite gains >= 0, got shape {g.shape}")
    tt = cfg["controller"]["tip_tilt"]
    if tt["matrix_file"]:
        _need_file("controller.tip_tilt.matrix_file", tt["matrix_file"])
        try:
            with open(tt["matrix_file"]) as f:
                m = json.load(f)["matrix"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError("controller.tip_tilt.matrix_file", tt["matrix_file"],
                              f"a JSON file with a 2x2 'matrix' ({exc})") from None
        if np.shape(m) != (2, 2) or not np.all(np.isfinite(m)):
            raise ConfigError("controller.tip_tilt.matrix_file", tt["matrix_file"],
                              f"a finite 2x2 'matrix', got {m!r}")
        tt["matrix"] = m
    if tt["woofer_modes"]:
        w = _load_npy("controller.tip_tilt.woofer_modes", tt["woofer_modes"])
        n_w = int(np.prod(cfg["dms"]["woofer"]["shape"]))
        if w.shape != (2, n_w):
            raise ConfigError("controller.tip_tilt.woofer_modes", tt["woofer_modes"],
                              f"shape (2, {n_w}), got {w.shape}")
    if cfg["reconstructor"]["dark"]:
        dark = _load_npy("reconstructor.dark", cfg["reconstructor"]["dark"])
        if list(dark.shape) != cam["shape"]:
            raise ConfigError("reconstructor.dark", cfg["reconstructor"]["dark"],
                              f"a frame of shape {cam['shape']}, got {dark.shape}")
        if not np.issubdtype(dark.dtype, np.number) or np.iscomplexobj(dark):
            raise ConfigError("reconstructor.dark", cfg["reconstructor"]["dark"],
                              f"a frame of real numbers, got dtype {dark.dtype}")
        bad = np.argwhere(~np.isfinite(dark))
        if len(bad):
            raise ConfigError("reconstructor.dark", cfg["reconstructor"]["dark"],
                              f"finite counts everywhere; {len(bad)} pixels are NaN or "
                              f"infinite, the first at (row, col) {tuple(int(i) for i in bad[0])}")
    if not rec["external"]:
        model = check_model_fits(cfg, rec["model"], m2c.shape[0], m2c=m2c)
        return model_optics_warnings(cfg, (model.metadata or {}).get("training_optics"),
                                     "reconstructor.model", rec["model"]) + \
            model_dark_warnings(cfg, model, "reconstructor.model", rec["model"])
    return []


def model_dark_warnings(cfg: dict, model, key: str, path) -> list:
    """The line of :func:`dark_mismatch_warning` for a loaded ``model`` and the
    configuration's ``reconstructor.dark``, in a list (empty when they agree, or when
    either is not there)."""
    dark_file = cfg["reconstructor"]["dark"]
    if not dark_file or model.preprocess_params.dark is None:
        return []
    line = dark_mismatch_warning(model.preprocess_params.dark,
                                 _load_npy("reconstructor.dark", dark_file), dark_file, key,
                                 path)
    return [line] if line else []


def dark_mismatch_warning(model_dark, dark, dark_file, key: str, path) -> str | None:
    """What to say when a model carries a dark (its training set's, models.train puts
    it there) and ``reconstructor.dark`` is another: None when either is missing or
    they are equal.

    The configured dark is used, as it is for a model without one: it is the camera's
    dark now, and the model learned frames less the dark of their own night, whose
    flux normalisation and zero level a dark of today's bias gives again; the model's
    dark is only right while the camera's bias has not moved since. So the line names
    the difference, and how to use the model's dark instead (null the key)."""
    if model_dark is None or dark is None:
        return None
    model_dark = np.asarray(model_dark, np.float32)
    dark = np.asarray(dark, np.float32)
    if model_dark.shape == dark.shape and np.array_equal(model_dark, dark):
        return None
    if model_dark.shape == dark.shape:
        diff = dark - model_dark
        how = (f"by {float(diff.mean()):+.4g} counts a pixel on average (at most "
               f"{float(np.abs(diff).max()):.4g})")
    else:
        how = f"in shape ({list(dark.shape)} against {list(model_dark.shape)})"
    return (f"{key}: {path} carries the dark of its training set, and reconstructor.dark "
            f"{dark_file} differs from it {how}: the configured dark is used (the camera's "
            "now); if the camera's EM gain, frame rate or temperature changed since that "
            "set was recorded, the model sees other inputs than it was trained on (record "
            "the set again), and to run the model's own dark set reconstructor.dark to null")


def model_optics_warnings(cfg: dict, training_optics, key: str, path) -> list:
    """A line naming each simulated-bench setting (models.dataset.MIX_KEYS) in which a
    model's recorded ``training_optics`` differ from the bench ``cfg`` runs; none for a
    real camera, or a model without the record (None)."""
    if cfg["camera"]["driver"] != "sim":
        return []
    from models.dataset import model_optics_differences
    from .dataset import bench_optics
    differ = model_optics_differences(training_optics, bench_optics(cfg))
    return [f"{key}: {path} was trained on other bench optics ({'; '.join(differ)}): a "
            "CNN must be trained on the optics it runs on"] if differ else []


def check_model_fits(cfg: dict, model_path: str, n_modes: int | None,
                     key: str = "reconstructor.model", m2c: np.ndarray | None = None):
    """Load a reconstructor and check it against the camera and the controller
    (its number of modes, and, when the model carries a basis fingerprint and
    ``m2c`` is given, that its modes are the rows of ``m2c``).

    Returns the loaded model. Raises ConfigError naming ``key``.
    """
    from models.errors import ModelError
    from models.metadata import frame_shape_problem
    from models.onnx_backend import load_reconstructor
    from models.preprocess import Preprocessor

    try:
        model = load_reconstructor(model_path, providers=tuple(cfg["reconstructor"]["providers"]),
                                   precision=cfg["reconstructor"]["precision"])
    except ModelError as exc:
        raise ConfigError(key, model_path, f"a valid reconstructor file ({exc})") from None
    shape = tuple(cfg["camera"]["shape"])
    problem = frame_shape_problem(model.metadata.get("frame_shape"), shape)
    if problem:
        raise ConfigError(key, model_path, f"a model of the camera's {list(shape)} frames: "
                                           f"{problem}")
    try:
        Preprocessor(model.preprocess_params, shape)
    except ValueError as exc:
        raise ConfigError(key, model_path, f"crops inside the {shape} camera frame ({exc})") \
            from None
    if n_modes is not None and model.n_modes != n_modes:
        raise ConfigError(key, model_path, f"{n_modes} modes (the rows of controller.m2c), "
                                           f"got a model with {model.n_modes}")
    problem = basis_problem(model, m2c)
    if problem:
        raise ConfigError(key, model_path, f"a model of the loop's modes (controller.m2c): "
                                           f"{problem}")
    return model


def basis_problem(model, m2c: np.ndarray | None) -> str | None:
    """Why ``model``'s modes are not the rows of ``m2c``, or None (also when the model
    carries no basis fingerprint, as files made before it do not)."""
    from models.metadata import fingerprint_mismatch
    fingerprint = (model.describe().get("modes") or {}).get("m2c_fingerprint")
    if m2c is None or fingerprint is None:
        return None
    return fingerprint_mismatch(fingerprint, m2c)
