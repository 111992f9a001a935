"""rtcd dataset: screens through the DM test channel, chunk format, resume."""

import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("hcipy")

from models.dataset import ChunkedDataset  # noqa: E402
from rtc_helpers import processes_mentioning as _processes_mentioning  # noqa: E402
from rtc.dataset import draw_screens  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_screens_follow_the_requested_rms_and_power_law():
    rng = np.random.default_rng(0)
    k = np.repeat(np.arange(1, 21), 50).astype(float)
    c, index, rms = draw_screens(rng, k, 2000)
    assert np.allclose(np.linalg.norm(c, axis=1), rms, rtol=1e-4)
    assert rms.min() >= 0.2 and rms.max() <= 600 and np.all((-3 <= index) & (index <= -1))
    steep = index < -2.5
    # steeper spectra put more of their variance at low spatial frequency
    low = (c[:, k <= 3] ** 2).sum(1) / (c ** 2).sum(1)
    assert low[steep].mean() > low[index > -1.5].mean()


def test_dataset_records_chunks_and_resumes(rtc_env, tmp_path):
    cfg = {"instance": "test", "camera": {"driver": "sim", "rate_hz": 2000.0},
           "reconstructor": {"model": None}, "controller": {"m2c": None}}
    path = tmp_path / "ds.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "rtc.cli.rtcd", "dataset", "--config", str(path), "--out",
           str(out), "--frames", "60", "--chunk", "30", "--modes", "50",
           "--controlled-modes", "80", "--workers", "1"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["chunks_written"] == 2
    data = ChunkedDataset(str(out))
    assert len(data) == 60 and data.n_modes == 50 and data.frame_shape == (120, 120)
    assert data.geometry["basis"] == "fourier"
    z = np.load(out / "chunk_00000.npz")
    assert z["frames"].dtype == np.uint16
    # the frames see the screens: larger screens move the pupil images further from flat
    frames = z["frames"].astype(float)
    flat = np.median(frames[z["rms_nm"] < 1.0], axis=0) if (z["rms_nm"] < 1.0).any() \
        else frames.mean(axis=0)
    change = np.abs(frames - flat).sum(axis=(1, 2))
    big, small = z["rms_nm"] > 100, z["rms_nm"] < 5
    if big.any() and small.any():
        assert change[big].mean() > change[small].mean()
    first = os.path.getmtime(out / "chunk_00000.npz")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    again = json.loads(r.stdout.strip().splitlines()[-1])
    assert again["chunks_written"] == 0 and again["chunks_skipped"] == 2
    assert summary["bench"]["wfs_bandwidth"] == 0 and summary["bench"]["nd"] == 2
    # resuming with other optics would mix two benches' frames in one set: refused,
    # naming the setting, before any bench starts
    r = subprocess.run(cmd + ["--set", "camera.sim.wfs_bandwidth=0.2"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode != 0 and "camera.sim.wfs_bandwidth 0.0 there, 0.2 now" in r.stderr, \
        r.stderr
    assert "worker" not in r.stderr, r.stderr
    assert os.path.getmtime(out / "chunk_00000.npz") == first
    assert os.listdir(rtc_env["shm"]) == [] and os.listdir(rtc_env["run"]) == []
    # resuming into a folder of another set's chunks, or a damaged one, is refused
    # (they used to count as done: 15 frames for --frames 10, a truncated chunk kept)
    # (refused by the command itself before any bench starts: no worker is named)
    r = subprocess.run(cmd + ["--seed", "7"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "chunk_00000.npz: its screens were drawn with --seed 0, " \
        "this command's is 7" in r.stderr, r.stderr
    assert "worker" not in r.stderr, r.stderr
    r = subprocess.run(cmd[:-2] + ["--modes", "40", "--workers", "1"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode != 0 and "holds 30 frames of 50 modes" in r.stderr, r.stderr
    assert "worker" not in r.stderr, r.stderr
    with open(out / "chunk_00001.npz", "r+b") as f:
        f.truncate(1000)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "chunk_00001.npz: unreadable" in r.stderr, r.stderr
    assert "a damaged chunk" in r.stderr and "not a chunk of this dataset" not in r.stderr
    assert "worker" not in r.stderr, r.stderr
    assert os.listdir(rtc_env["shm"]) == [] and os.listdir(rtc_env["run"]) == []


def _fake_chunk(path, seed, n=4, n_modes=3, geometry=None):
    np.savez(path, frames=np.zeros((n, 2, 2), np.uint16), coeffs=np.zeros((n, n_modes), np.float32),
             flux=np.float64(1.0), seed=np.int64(seed),
             geometry=np.array(json.dumps(geometry or {"basis": "fourier", "n_modes": n_modes})))


def test_existing_chunks_are_checked_without_a_bench(tmp_path):
    from rtc.dataset import _chunk_path, _chunk_seed, check_existing_chunks
    geometry = {"basis": "fourier", "n_modes": 3}
    _fake_chunk(_chunk_path(str(tmp_path), 0), _chunk_seed(5, 0), geometry=geometry)
    _fake_chunk(_chunk_path(str(tmp_path), 1), _chunk_seed(5, 1), geometry=geometry)
    check_existing_chunks(str(tmp_path), 8, 3, 5, 4, geometry)      # this set's: accepted
    with pytest.raises(ValueError, match="chunk_00000.npz: its screens were drawn with "
                                         "--seed 5, this command's is 6"):
        check_existing_chunks(str(tmp_path), 8, 3, 6, 4, None)
    _fake_chunk(_chunk_path(str(tmp_path), 0), 12345, geometry=geometry)   # no --seed's
    with pytest.raises(ValueError, match="chunk_00000.npz: its screens' seed is 12345"):
        check_existing_chunks(str(tmp_path), 8, 3, 5, 4, None)
    _fake_chunk(_chunk_path(str(tmp_path), 0), _chunk_seed(5, 0), geometry=geometry)
    with pytest.raises(ValueError, match="holds 4 frames of 3 modes, this set's has 4 of 2"):
        check_existing_chunks(str(tmp_path), 8, 2, 5, 4, None)
    other = dict(geometry, frame_shape=[120, 120])
    with pytest.raises(ValueError, match="chunk_00000.npz: it was recorded with another geometry"):
        check_existing_chunks(str(tmp_path), 8, 3, 5, 4, other)
    check_existing_chunks(str(tmp_path), 8, 3, 5, 4, None)          # the geometry: the worker's
    with pytest.raises(ValueError, match="chunk_00001.npz: it holds 4 frames"):
        check_existing_chunks(str(tmp_path), 6, 3, 5, 4, None)      # the last chunk holds 2
    with open(_chunk_path(str(tmp_path), 1), "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match="chunk_00001.npz: unreadable"):
        check_existing_chunks(str(tmp_path), 8, 3, 5, 4, None)
    check_existing_chunks(str(tmp_path), 8, 3, 5, 4, None, indices=[0])  # only those named


def test_a_chunk_of_the_same_modes_hashed_differently_resumes(tmp_path):
    """Resuming on a machine whose numpy or BLAS rounds the basis differently: the
    chunks' m2c hash differs, their fingerprint matches; other modes are refused."""
    from models.metadata import basis_fingerprint
    from rtc.dataset import _chunk_path, _chunk_seed, check_existing_chunks
    m2c = np.random.default_rng(0).standard_normal((3, 40))
    there = {"basis": "fourier", "n_modes": 3, "m2c_sha256": "hash here",
             "m2c_fingerprint": basis_fingerprint(m2c)}
    _fake_chunk(_chunk_path(str(tmp_path), 0), _chunk_seed(5, 0), geometry=there)
    here = dict(there, m2c_sha256="hash there",
                m2c_fingerprint=basis_fingerprint(m2c * (1 + 1e-10)))
    check_existing_chunks(str(tmp_path), 4, 3, 5, 4, here)
    # a chunk of a version before fingerprints: its hash decides (it was refused as
    # "another geometry" whatever its hash: the exemption looked for a nested dict)
    old = {k: v for k, v in there.items() if k != "m2c_fingerprint"}
    _fake_chunk(_chunk_path(str(tmp_path), 0), _chunk_seed(5, 0), geometry=old)
    check_existing_chunks(str(tmp_path), 4, 3, 5, 4, dict(here, m2c_sha256="hash here"))
    with pytest.raises(ValueError, match="recorded in other modes .their m2c hashes differ"):
        check_existing_chunks(str(tmp_path), 4, 3, 5, 4, here)
    _fake_chunk(_chunk_path(str(tmp_path), 0), _chunk_seed(5, 0), geometry=there)
    other = dict(here, m2c_fingerprint=basis_fingerprint(m2c[::-1]))
    with pytest.raises(ValueError, match=r"chunk_00000.npz: it was recorded in other modes "
                                         r"\(2 of its 3 modes"):
        check_existing_chunks(str(tmp_path), 4, 3, 5, 4, other)


def test_a_finished_set_is_checked_and_skipped_without_starting_a_bench(tmp_path, monkeypatch):
    import multiprocessing
    from drivers.bench.modes import make_fourier_modes
    from rtc.dataset import _chunk_path, _chunk_seed, dataset_geometry, generate
    geometry = dataset_geometry([120, 120], 3, 20, make_fourier_modes(20).m2c)
    for i in range(2):
        _fake_chunk(_chunk_path(str(tmp_path), i), _chunk_seed(5, i), geometry=geometry)

    def no_bench(*args, **kwargs):
        raise AssertionError("a bench was started for a finished set")
    monkeypatch.setattr(multiprocessing, "get_context", no_bench)
    cfg = {"camera": {"shape": [120, 120]}}
    done = generate(cfg, str(tmp_path), 8, n_modes=3, n_controlled=20, seed=5, chunk=4)
    assert (done["chunks_written"], done["chunks_skipped"]) == (0, 2)
    assert json.loads((tmp_path / "dataset.json").read_text()) == done
    # the same chunks under another basis (more controlled modes): refused, still no bench
    with pytest.raises(ValueError, match="chunk_00000.npz: it was recorded with another geometry"):
        generate(cfg, str(tmp_path), 8, n_modes=3, n_controlled=30, seed=5, chunk=4)


def _start_long_dataset(tmp_path, workers, **popen):
    """A small-geometry ``rtcd dataset`` far too long to finish during the test."""
    cfg = {"instance": "test", "camera": {"driver": "sim", "rate_hz": 2000.0},
           "reconstructor": {"model": None}, "controller": {"m2c": None}}
    path = tmp_path / "ds.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "rtc.cli.rtcd", "dataset", "--config",
                             str(path), "--out", str(out), "--frames", "100000", "--chunk",
                             "20", "--modes", "50", "--controlled-modes", "80", "--workers",
                             str(workers)], **popen)
    return proc, out


def _wait_for(condition, timeout_s, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        assert proc is None or proc.poll() is None, "rtcd dataset exited early"
        time.sleep(0.1)


def _dataset_roots():
    return set(glob.glob("/dev/shm/rtcd-dataset-*"))


def _interrupt_after_first_chunk(tmp_path, interrupt, timeout_s=90, **popen):
    """Run a two-worker dataset until its first chunk, call ``interrupt(proc)``, and
    return (proc, out, stderr) once the command has exited."""
    proc, out = _start_long_dataset(tmp_path, 2, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, **popen)
    try:
        _wait_for(lambda: list(out.glob("chunk_*[0-9].npz")), 120, proc)
        interrupt(proc)
        _, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, out, err


def test_sigterm_stops_the_benches_and_keeps_complete_chunks(rtc_env, tmp_path):
    roots_before = _dataset_roots()

    def sigterm(proc):
        benches = _processes_mentioning(rtc_env["run"])
        assert len(benches) >= 2, benches            # each worker's camera and DMs
        proc.send_signal(signal.SIGTERM)
    proc, out, err = _interrupt_after_first_chunk(tmp_path, sigterm)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by SIGTERM" in err and "resumes" in err
    _wait_for(lambda: not _processes_mentioning(rtc_env["run"]), 10)
    assert _processes_mentioning(rtc_env["run"]) == []
    assert not _dataset_roots() - roots_before
    assert os.listdir(rtc_env["run"]) == []
    assert not list(out.glob("*.tmp*"))
    chunks = sorted(out.glob("chunk_*.npz"))
    assert chunks and all(np.load(c)["frames"].shape == (20, 120, 120) for c in chunks)


def test_ctrl_c_stops_the_benches_with_one_message_and_no_traceback(rtc_env, tmp_path):
    """Ctrl-C (SIGINT to the whole process group) printed KeyboardInterrupt tracebacks
    of the command and of each worker, and not the line that says the command resumes."""
    roots_before = _dataset_roots()
    proc, out, err = _interrupt_after_first_chunk(
        tmp_path, lambda proc: os.killpg(proc.pid, signal.SIGINT), start_new_session=True)
    assert proc.returncode == 130, err
    assert "interrupted (Ctrl-C)" in err and "resumes" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    _wait_for(lambda: not _processes_mentioning(rtc_env["run"]), 10)
    assert _processes_mentioning(rtc_env["run"]) == []
    assert not _dataset_roots() - roots_before and os.listdir(rtc_env["run"]) == []
    assert not list(out.glob("*.tmp*")) and list(out.glob("chunk_*.npz"))


def test_sigkill_of_the_command_stops_its_pool_and_benches(rtc_env, tmp_path):
    roots_before = _dataset_roots()
    proc, _ = _start_long_dataset(tmp_path, 1, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: len(_processes_mentioning(rtc_env["run"])) >= 3, 120, proc)
        assert _processes_mentioning(rtc_env["run"])
        pool = [p for p, _ in _processes_mentioning("multiprocessing")
                if _parent_of(p) == proc.pid]
        proc.kill()
        proc.wait(5)
        _wait_for(lambda: not (_processes_mentioning(rtc_env["run"])
                               or any(_alive(p) for p in pool)), 40)
        assert _processes_mentioning(rtc_env["run"]) == []
        assert not [p for p in pool if _alive(p)]
        assert os.listdir(rtc_env["run"]) == []
        assert not _dataset_roots() - roots_before
    finally:
        for p, _ in _processes_mentioning(rtc_env["run"]):
            os.kill(p, signal.SIGKILL)


def _parent_of(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except OSError:
        return None


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_worker_killed_outright_is_named_and_the_rest_cleaned_up(rtc_env, tmp_path):
    roots_before = _dataset_roots()

    def kill_one_worker(proc):
        workers = sorted(p for p, _ in _processes_mentioning("multiprocessing.spawn")
                         if _parent_of(p) == proc.pid)
        assert len(workers) == 2, workers
        os.kill(workers[1], signal.SIGKILL)
    proc, _, err = _interrupt_after_first_chunk(tmp_path, kill_one_worker)
    assert proc.returncode == 1, err
    assert "dataset worker" in err and "killed by signal 9" in err and "resumes" in err
    _wait_for(lambda: not _processes_mentioning(rtc_env["run"]), 10)
    assert _processes_mentioning(rtc_env["run"]) == []
    assert os.listdir(rtc_env["run"]) == []
    assert not _dataset_roots() - roots_before


def _bench_daemon(rtcd_factory, tmp_path, **sim):
    """A running rtcd on the simulated bench (camera and DMs only), ``sim`` its
    ``camera.sim`` options besides the seed."""
    cfg = {"instance": "test",
           "camera": {"driver": "sim", "rate_hz": 2000.0, "sim": {"seed": 1, **sim}},
           "reconstructor": {"model": None}, "controller": {"m2c": None},
           "supervision": {"heartbeat_s": 0.2}}
    path = tmp_path / "rtcd.yaml"
    path.write_text(yaml.safe_dump(cfg))
    d = rtcd_factory(str(path))
    d.wait_running(timeout=90)
    return d


def test_rtcctl_jobs_refuse_a_simulated_bench_with_turbulence_on(rtcd_factory, rtc_env,
                                                                tmp_path):
    """rtcctl calibrate / dataset through a running simulated bench whose turbulence is on
    measured every poke through it (a 20-mode calibration validated at 12 nm for 10 nm of
    input); they are refused, naming the way out, before any poke."""
    _bench_daemon(rtcd_factory, tmp_path, turbulence_mode="lab")
    for job, extra in (("calibrate", ["--modes", "5"]),
                       ("dataset", ["--frames", "20", "--modes", "5", "--controlled-modes", "10"])):
        out = tmp_path / job
        r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcctl", job, "--out", str(out),
                            *extra], capture_output=True, text=True, timeout=120)
        assert r.returncode == 3, (job, r.stderr)
        assert "the simulated bench's turbulence is on (lab)" in r.stderr, r.stderr
        assert "--set camera.sim.turbulence_mode=none" in r.stderr
        assert f"rtcd {job} --simulate" in r.stderr
        assert not out.exists()


def test_rtcctl_dataset_records_through_a_running_rtcd(rtcd_factory, rtc_env, tmp_path):
    """The instrument's way: screens through the running daemon's test channel."""
    from streams import Stream
    _bench_daemon(rtcd_factory, tmp_path)
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "rtc.cli.rtcctl", "--json", "dataset", "--out", str(out),
           "--frames", "40", "--chunk", "20", "--modes", "20", "--controlled-modes", "40"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["chunks_written"] == 2 and summary["flux"] > 1e6
    assert summary["settle"] == 3 and summary["frames_clipped"] == 0   # the twin: no stroke
    data = ChunkedDataset(str(out))
    assert len(data) == 40 and data.n_modes == 20 and data.geometry["basis"] == "fourier"
    assert data.geometry["n_controlled_modes"] == 40
    ch = Stream.open("dm01disp02")
    try:
        assert not np.any(ch.data)                      # the test channel is left flat
    finally:
        ch.close()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["chunks_skipped"] == 2
    # resumed at another flux (an ND filter changed between two nights): refused, nothing
    # recorded (it added the chunks of a 10x brighter camera to the set)
    with np.load(out / "chunk_00000.npz") as z:
        chunk0 = {k: z[k] for k in z.files}
    np.savez(out / "chunk_00000.npz", **dict(chunk0, flux=chunk0["flux"] / 10))
    i = cmd.index("--frames") + 1
    more = subprocess.run(cmd[:i] + ["60"] + cmd[i + 1:], capture_output=True, text=True,
                          timeout=300)
    assert more.returncode == 3 and "recorded at a flux of" in more.stderr, more.stderr
    assert not (out / "chunk_00002.npz").exists()
    # impossible arguments: refused at once (exit 2), before the basis is built
    for extra, words in ((["--modes", "50", "--controlled-modes", "40"],
                          "--controlled-modes 40 is below --modes 50"),
                         (["--modes", "0", "--controlled-modes", "40"], "--modes 0: expected >= 1"),
                         (["--modes", "20", "--controlled-modes", "40", "--chunk", "0"],
                          "--chunk 0: expected >= 1")):
        bad = subprocess.run(cmd[:-4] + extra, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and words in bad.stderr, bad.stderr


@pytest.mark.parametrize("args, words", [
    (["--frames", "0"], "--frames 0: expected >= 1"),
    (["--chunk", "0"], "--chunk 0: expected >= 1"),
    (["--workers", "0"], "--workers 0: expected >= 1"),
    (["--modes", "0"], "--modes 0: expected >= 1"),
    (["--modes", "50", "--controlled-modes", "10"], "is below --modes 50"),
    (["--workers", "999", "--frames", "0"], "--workers 999 on"),   # the warning, then the error
])
def test_rtcd_dataset_refuses_impossible_arguments_before_any_bench(tmp_path, args, words):
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "dataset", "--config",
                        "configs/magaox.yaml", "--simulate", "--out", str(tmp_path / "d"), *args],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert not (tmp_path / "d").exists()


def test_rtcd_dataset_and_calibrate_refuse_an_out_that_is_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    for cmd in ("dataset", "calibrate"):
        r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", cmd, "--config",
                            "configs/magaox.yaml", "--simulate", "--out", str(f)],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and "exists and is not a folder" in r.stderr, r.stderr


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_a_stream_is_gone_when_its_writers_are_not_its_maker(shm_dir):
    """A stream another program writes (a milk stream outlives its creator; MagAO-X's
    camera may write one it did not make) is not taken for gone because its maker
    exited: the writers its frames record decide, the maker only for a stream never
    written."""
    from rtc.calibrate import _gone_owner
    from streams import Stream
    s = Stream.create("gone_probe", (2, 2), np.float32)
    try:
        dead = _dead_pid()
        assert _gone_owner(s) is None                      # made here, never written
        s.header["ownerPID"] = dead
        assert _gone_owner(s) == dead                      # never written, maker gone
        s.write(np.ones((2, 2), np.float32))               # written by a live process
        assert _gone_owner(s) is None
        s.sem_write_pid[:] = dead                          # its only writer gone
        assert _gone_owner(s) == dead
    finally:
        s.destroy()


def test_a_job_stopping_on_an_error_waits_for_the_zeros_a_second_at_most(shm_dir, capsys,
                                                                         monkeypatch):
    """Combiners whose processes run but which do not take the zeros (stuck): a job
    stopping on an error waited the whole timeout (10 s) for them after the camera's;
    at most FAILING_CLEAR_WAIT_S now. Whose process is gone: not waited for at all, and
    a job's own clear says so at once."""
    import rtc.calibrate as calibrate
    from rtc.calibrate import CombinerGone, Poker
    from streams import Stream
    cam = Stream.create("camwfs", (2, 2), np.float32)
    cam.write(np.zeros((2, 2), np.float32))
    made = [Stream.create(f"{n}disp02", (2, 2), np.float32) for n in ("dm01", "dm00")] + \
        [Stream.create(f"{n}disp_src", (12,), np.uint64) for n in ("dm01", "dm00")]
    monkeypatch.setattr(calibrate, "FAILING_CLEAR_WAIT_S", 0.05)
    try:
        poker = Poker("camwfs", "dm01", "dm00", timeout_s=10)
        made[0].write(np.ones((2, 2), np.float32))
        t0 = time.monotonic()
        poker.close(failing=True)
        assert time.monotonic() - t0 < 2
        assert "warning: the DM combiner did not take the zeros on dm01disp02" in \
            capsys.readouterr().err
        assert not made[0].data.any()
        dead = _dead_pid()
        for src in made[2:]:
            src.header["ownerPID"] = dead
        poker = Poker("camwfs", "dm01", "dm00", timeout_s=10)
        t0 = time.monotonic()
        with pytest.raises(CombinerGone, match=r"the zeros on dm01disp02 .*its DM process "
                                               rf"\(pid {dead}, which writes dm01disp_src\) is "
                                               r"not running; nor the zeros on dm00disp02"):
            poker.clear()
        assert time.monotonic() - t0 < 2
        poker.close(failing=True)
    finally:
        for s in (cam, *made):
            s.close()


def test_rtcctl_settle_waits_out_the_cameras_delay(shm_dir, capsys):
    """A frame reaches the stream 1-2 frame times after its exposure ends (OCAM2K behind
    the EDT grabber): with rtcctl's default --settle every frame used was exposed wholly
    after its screen reached the mirror (the old default, 1, used a frame exposed mostly
    before it every time), also with the pokes at random times between frames."""
    import threading
    from streams import Stream
    from rtc.calibrate import Poker
    from rtc.cli.rtcctl import build_parser
    settle = {job: build_parser().parse_args([job, "--out", "x", "--frames", "1"][
        :None if job == "dataset" else 3]).settle for job in ("dataset", "calibrate")}
    T, delay = 0.005, 1.5 * 0.005
    cam = Stream.create("camwfs", (2, 2), np.float32)
    chans = {n: Stream.create(f"{n}disp02", (2, 2), np.float32) for n in ("dm01", "dm00")}
    srcs = {n: Stream.create(f"{n}disp_src", (12,), np.uint64) for n in ("dm01", "dm00")}
    applied = [(0.0, 0.0)]            # (when, value) of the tweeter's test channel
    stop = threading.Event()

    def bench():                      # combiner, and a camera whose frame k, exposed over
        seen = {n: c.cnt0 for n, c in chans.items()}     # [kT, (k+1)T], arrives T/2 + T
        t0, k = time.monotonic(), 0   # after its exposure ends
        while not stop.is_set():
            now = time.monotonic() - t0
            for n, c in chans.items():
                if c.cnt0 != seen[n]:
                    seen[n] = c.cnt0
                    if n == "dm01":
                        applied.append((now, float(c.data[0, 0])))
                    src = np.zeros(12, np.uint64)
                    src[2] = seen[n]
                    srcs[n].write(src)
            if now >= (k + 1) * T + delay:
                f = np.zeros((2, 2), np.float32)
                f[0] = [[v for t, v in applied if t <= k * T + s * T][-1] for s in (0, 1)]
                cam.write(f)
                k += 1
            time.sleep(1e-4)
    th = threading.Thread(target=bench, daemon=True)
    th.start()
    rng = np.random.default_rng(0)
    try:
        for job, n in settle.items():
            poker = Poker("camwfs", "dm01", "dm00", settle=n)
            try:
                mixed = 0
                for v in range(1, 11):
                    time.sleep(rng.uniform(0, T))
                    f = poker.measure(np.full((2, 2), float(v)))
                    mixed += not f[0, 0] == f[0, 1] == v
            finally:
                poker.close()
            assert mixed == 0, (job, n, mixed)
        # the daemon dies mid-job: the error told is the camera's (it was the zeroing's,
        # "the DM combiner did not take the poke", 10 s later), and both channels are
        # zeroed (the woofer's kept its poke: the tweeter's wait raised first). The job
        # fails within the camera's timeout: the zeros are not waited for, the DM
        # processes (which made the disp_src streams) having stopped with the daemon (it
        # took the camera's timeout and then the zeroing's: 20 s)
        from streams import StreamTimeout
        poker = Poker("camwfs", "dm01", "dm00", settle=1, timeout_s=0.5)
        poker.measure(woofer_um=np.ones((2, 2)))
        stop.set()
        th.join(5)
        dead = _dead_pid()
        for src in srcs.values():       # their writer (and maker) gone
            src.header["ownerPID"] = dead
            src.sem_write_pid[:] = dead
        capsys.readouterr()
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout, match=r"camwfs.*no new frame within 0\.5 s"):
            try:
                poker.measure()
            except BaseException:
                poker.close(failing=True)
                raise
        took = time.monotonic() - t0
        assert not chans["dm00"].data.any() and not chans["dm01"].data.any()
        assert took < 0.8, took           # one timeout of 0.5 s (two before: 1.0 s)
        warning = capsys.readouterr().err
        for n in ("dm01", "dm00"):
            assert f"the zeros on {n}disp02" in warning and \
                f"its DM process (pid {dead}, which writes {n}disp_src) is not running" in \
                warning, warning
        # the camera's process gone too: told within a quarter second, not after the
        # timeout (10 s on the instrument) for a frame nothing will write
        from rtc.calibrate import CameraGone
        cam.sem_write_pid[:] = dead
        poker = Poker("camwfs", "dm01", "dm00", settle=1, timeout_s=5.0)
        t0 = time.monotonic()
        with pytest.raises(CameraGone, match=rf"camwfs.*the process that writes it \(pid "
                                             rf"{dead}\) is not running"):
            try:
                poker.measure()
            except BaseException:
                poker.close(failing=True)
                raise
        assert time.monotonic() - t0 < 1.0
    finally:
        stop.set()
        th.join(5)
        for s in (cam, *chans.values(), *srcs.values()):
            s.close()


def _emccd_replay(assets, tmp_path, bias=200, gain=4):
    """A replay camera double of an EMCCD: every frame is ``bias`` counts plus ``gain``
    counts a photo-electron of the assets' first frame. Returns (cube file, its dark
    file, the frame's photo-electrons)."""
    electrons = np.load(assets["cube"])[0].astype(np.int64)
    np.save(tmp_path / "cube.npy",
            np.repeat((bias + gain * electrons)[None], 4, axis=0).astype(np.uint16))
    np.save(tmp_path / "dark.npy", np.full(electrons.shape, bias, np.float32))
    return str(tmp_path / "cube.npy"), str(tmp_path / "dark.npy"), float(electrons.sum())


def test_rtcctl_dataset_records_the_instruments_dark_flux_and_settings(rtcd_factory, rtc_env,
                                                                      assets, tmp_path, capsys):
    """On the instrument the frames are raw counts (bias, EM gain): the set keeps the dark
    the loop subtracts, its flux is photons above it, and dataset.json says what the
    camera and the flats were; a resume keeps that record and counts all the chunks."""
    from models.linear import LinearModel
    from models.metadata import file_sha256
    from rtc.cli.rtcctl import build_parser, cmd_dataset
    from rtc.config import check_config, load_config
    from rtc.dataset import record_through_streams
    from rtc_helpers import wait_until, write_config
    cube, dark, electrons = _emccd_replay(assets, tmp_path)
    np.save(tmp_path / "flat.npy", np.full((50, 50), 0.5, np.float32))
    cfg = write_config(tmp_path / "inst.yaml", assets, camera={
        "driver": "replay", "rate_hz": 200.0, "replay": {"file": cube}, "photons_per_count": 0.25},
        reconstructor={"model": assets["model"], "dark": dark},
        dms={"tweeter": {"flat": "flat.npy"}})
    d = rtcd_factory(cfg)
    d.wait_running()
    assert wait_until(lambda: (d.call("status")["setup"]["dark"] or {}).get("sha256"))
    out = tmp_path / "set"
    args = build_parser().parse_args(["dataset", "--out", str(out), "--frames", "20", "--chunk",
                                      "10", "--modes", "5", "--controlled-modes", "10",
                                      "--settle", "1"])
    assert cmd_dataset(args) == 0, capsys.readouterr().err
    assert "warning" not in capsys.readouterr().err
    rec = json.loads((out / "dataset.json").read_text())
    assert rec["flux_units"] == "photons" and rec["flux"] == pytest.approx(electrons, rel=1e-12)
    assert rec["dark"] == {"file": "dark.npy", "sha256": file_sha256(dark),
                           "source": f"reconstructor.dark {dark}"}
    assert np.array_equal(np.load(out / "dark.npy"), np.load(dark))
    assert rec["camera"] == {"driver": "replay", "frame_rate_hz": 200.0, "em_gain": None,
                             "binning": None, "photons_per_count": 0.25}
    assert rec["flats"]["woofer"] is None
    assert rec["flats"]["tweeter"]["sha256"] == file_sha256(tmp_path / "flat.npy")
    assert (rec["chunks"], rec["frames_clipped"], len(rec["runs"])) == (2, 0, 1)
    with np.load(out / "chunk_00000.npz") as z:
        assert float(z["flux"]) == rec["flux"] and z["frames"].min() >= 200    # raw frames
        chunk0 = {k: z[k] for k in z.files}
    data = ChunkedDataset(str(out))
    assert np.array_equal(data.dark, np.load(dark)) and data.flux_units == "photons"

    # resumed with another dark given: the set keeps its own (the flux is measured above
    # it), and the totals count every chunk (a resume wrote the last run's alone)
    np.savez(out / "chunk_00000.npz", **dict(chunk0, clipped=np.ones(10, np.int32)))
    os.remove(out / "chunk_00001.npz")
    np.save(tmp_path / "dark2.npy", np.full((120, 120), 190, np.float32))
    setup = d.call("status")["setup"]
    res = record_through_streams(str(out), 20, 5, 10, chunk=10, settle=1, progress=False,
                                 dark=str(tmp_path / "dark2.npy"), dark_source="--dark dark2",
                                 setup=setup)
    assert (res["chunks_written"], res["chunks_skipped"]) == (1, 1)
    assert any("it keeps its own" in w for w in res["warnings"]), res["warnings"]
    again = json.loads((out / "dataset.json").read_text())
    assert (again["chunks"], again["frames_clipped"], len(again["runs"])) == (2, 10, 2)
    assert {k: again[k] for k in ("dark", "flux", "camera", "flats")} == \
        {k: rec[k] for k in ("dark", "flux", "camera", "flats")}
    with np.load(out / "chunk_00001.npz") as z:
        assert float(z["flux"]) == pytest.approx(electrons, rel=1e-12)
    # other camera settings: refused before a frame is recorded
    os.remove(out / "chunk_00001.npz")
    other = {**setup, "camera": {**setup["camera"], "photons_per_count": 0.5}}
    with pytest.raises(ValueError, match=r"camera.photons_per_count 0.25 there, 0.5 now"):
        record_through_streams(str(out), 20, 5, 10, chunk=10, settle=1, progress=False,
                               dark=dark, setup=other)
    assert not (out / "chunk_00001.npz").exists()
    # without the camera's conversion and without a dark: the set says so, and a warning
    bare = record_through_streams(str(tmp_path / "bare"), 10, 5, 10, chunk=10, settle=1,
                                  progress=False, setup={"camera": {**setup["camera"],
                                                                    "photons_per_count": None}})
    assert bare["flux_units"] == "counts" and bare["dark"] is None
    assert bare["flux"] == pytest.approx(4 * electrons + 200 * 120 * 120, rel=1e-12)
    assert any("photon noise at other magnitudes would be wrong" in w for w in bare["warnings"])

    # a model that carries another dark than reconstructor.dark: rtcd check / start and a
    # swap say so, and which is used
    model = LinearModel.load(assets["model"])
    model.preprocess_params = model.preprocess_params.replace(
        dark=np.full((120, 120), 150, np.float32))
    model.save(tmp_path / "darked.npz")
    loaded = load_config(cfg, overrides={"reconstructor": {"model": str(tmp_path / "darked.npz")}},
                         check_files=False)
    lines = [w for w in check_config(loaded) if "dark" in w]
    assert len(lines) == 1 and "by +50 counts a pixel" in lines[0], lines
    assert "the configured dark is used" in lines[0] and "reconstructor.dark to null" in lines[0]
    reply = d.call("swap", path=str(tmp_path / "darked.npz"))
    assert "the configured dark is used" in reply["warning"], reply
    assert check_config(load_config(cfg, check_files=False)) == []   # a model without: quiet
    # the loop's dark replaced on disk since the reconstructor loaded it: which one the
    # frames were taken against is unclear, refused before anything is touched
    np.save(dark, np.full((120, 120), 210, np.float32))
    with pytest.raises(ValueError, match="changed on disk since the loop loaded it"):
        record_through_streams(str(tmp_path / "later"), 10, 5, 10, chunk=10, dark=dark,
                               dark_sha256=setup["dark"]["sha256"], setup=setup)
    assert not (tmp_path / "later").exists()


def test_a_resume_with_another_em_gain_or_flat_is_refused(tmp_path):
    from rtc.dataset import UNKNOWN_CAMERA, check_resumed_setup
    before = {"camera": dict(UNKNOWN_CAMERA, driver="ocam2k", em_gain=100, frame_rate_hz=2000),
              "flats": {"woofer": None, "tweeter": {"sha256": "a" * 64}}, "flux_units": "photons"}
    same = dict(before["camera"], frame_rate_hz=None)        # unknown now: not compared
    check_resumed_setup(str(tmp_path), before, same, before["flats"], "photons")
    with pytest.raises(ValueError, match=r"camera.em_gain 100 there, 300 now; dms.tweeter.flat "
                                         r"sha256 aaaaaaaaaaaa... there, bbbbbbbbbbbb... now"):
        check_resumed_setup(str(tmp_path), before, dict(same, em_gain=300),
                            {"woofer": None, "tweeter": {"sha256": "b" * 64}}, "photons")
    with pytest.raises(ValueError, match=r"flux in photons there, in counts now"):
        check_resumed_setup(str(tmp_path), before, same, before["flats"], "counts")
