"""benchmarks/closed_loop_truth.py: its scoring and its frame matching (the daemon run
itself needs the simulated bench's calibration, build/sim, which CI does not make)."""

import numpy as np
import pytest

from bench_scripts import load_benchmark
from rtc.fits import write_fits

truth_bench = load_benchmark("closed_loop_truth")


def test_a_perfect_estimate_and_a_half_size_one_score_as_they_should():
    rng = np.random.default_rng(0)
    truth = rng.normal(0, 10, (200, 60))
    perfect = truth_bench.score(truth.copy(), truth, groups=((0, 10), (10, 60)))
    assert perfect["error_rms_nm"] == 0 and perfect["modal_gain"] == 1
    assert perfect["correlation"] == pytest.approx(1)
    half = truth_bench.score(0.5 * truth, truth, groups=((0, 10), (10, 60)))
    assert half["modal_gain"] == pytest.approx(0.5) and half["error_ratio"] == pytest.approx(0.5)
    assert half["truth_rms_nm"] == pytest.approx(np.median(np.linalg.norm(truth, axis=1)),
                                                 abs=1e-3)
    assert set(half["groups"]) == {"0-10", "10-60"}
    assert half["groups"]["0-10"]["modal_gain"] == pytest.approx(0.5)
    noise = truth_bench.score(rng.normal(0, 10, truth.shape), truth)
    assert abs(noise["modal_gain"]) < 0.05 and noise["error_ratio"] > 1.3
    assert list(noise["groups"]) == ["0-10", "10-50", "50-60"]     # cut at the modes there


def test_frames_are_matched_by_the_camera_frame_each_belongs_to(tmp_path):
    est = np.arange(5 * 3, dtype=np.float32).reshape(5, 3)
    tru = 100 + np.arange(4 * 3, dtype=np.float32).reshape(4, 3)
    # the recorder's timing tables: (cnt0, cnt1, ...); cnt1 is the camera frame
    est_t = np.array([[1, 10], [2, 11], [3, 12], [4, 13], [5, 14]], np.int64)
    tru_t = np.array([[7, 11], [8, 12], [9, 14], [10, 15]], np.int64)
    path = tmp_path / "t.fits"
    write_fits(path, [(None, None, None), ("AOL1_MODEVALWFS", est, None),
                      ("AOL1_MODEVALWFS_T", est_t, None), ("AOL1_MODEVALTRUE", tru, None),
                      ("AOL1_MODEVALTRUE_T", tru_t, None)])
    e, t, n = truth_bench.matched(str(path), "aol1_modevalWFS", "aol1_modevalTrue")
    assert n == 3
    np.testing.assert_array_equal(e, est[[1, 2, 4]])          # frames 11, 12, 14
    np.testing.assert_array_equal(t, tru[[0, 1, 2]])


def test_a_missing_model_is_named(capsys):
    assert truth_bench.main(["--reconstructor", "no/such.onnx"]) == 1
    assert "--reconstructor no/such.onnx: no such file" in capsys.readouterr().err
