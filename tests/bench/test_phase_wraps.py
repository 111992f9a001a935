"""benchmarks/phase_wraps.py: a patch of the pupil a whole wave away is invisible to a
monochromatic sensor, and the wrap figures say so."""

import numpy as np
import pytest

from bench_scripts import load_benchmark


@pytest.fixture(scope="module")
def wraps():
    return load_benchmark("phase_wraps")


def test_a_patch_one_wave_away_leaves_the_wrapped_wavefront_as_it_was(wraps):
    rng = np.random.default_rng(3)
    smooth = 40.0 * rng.standard_normal(20000)          # nm, well inside half a wave
    plain = wraps.wrap_stats(smooth, 842.0)
    assert plain["fraction_off_by_a_wave"] == 0.0
    assert plain["wrapped_rms_nm"] == pytest.approx(plain["opd_rms_nm"], rel=1e-6)
    assert plain["opd_rms_nm"] == pytest.approx(40.0, rel=0.03)
    parked = smooth.copy()
    parked[:2000] += 842.0                               # 10% of the pupil a wave up
    parked[2000:3000] -= 2 * 842.0                       # 5% two waves down
    out = wraps.wrap_stats(parked, 842.0)
    assert out["opd_rms_nm"] > 400                       # the mirrors' shape: far off
    assert out["wrapped_rms_nm"] == pytest.approx(plain["wrapped_rms_nm"], rel=1e-3)
    assert out["fraction_off_by_a_wave"] == pytest.approx(0.15, abs=1e-4)
    assert out["largest_step_waves"] == pytest.approx(2.0, abs=0.05)
    # where they are: the first patch marked as near the edge, the second not
    edge = np.zeros(20000, bool)
    edge[:2000] = True
    assert wraps.wrap_stats(parked, 842.0, edge)["off_near_edge"] == pytest.approx(2 / 3,
                                                                                   abs=1e-3)
    assert wraps.wrap_stats(smooth, 842.0, edge)["off_near_edge"] is None
    # the same steps at another wavelength are not whole waves there: seen
    other = wraps.wrap_stats(parked, 600.0)
    assert other["wrapped_rms_nm"] > 2 * plain["wrapped_rms_nm"]


def test_the_frames_must_follow_the_closing_and_the_files_exist(wraps, capsys, tmp_path):
    with pytest.raises(SystemExit):
        wraps.main(["--reconstructor", f"x={__file__}", "--close-at-frame", "500",
                    "--at", "400"])
    assert "--at" in capsys.readouterr().err
    missing = tmp_path / "none.onnx"
    with pytest.raises(SystemExit):
        wraps.main(["--reconstructor", f"x={missing}"])
    assert f"--reconstructor x={missing}: no such file" in capsys.readouterr().err
