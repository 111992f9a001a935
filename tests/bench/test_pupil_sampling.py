"""benchmarks/pupil_sampling.py: the coarse bench's pyramid signal against a finer one."""

import json

import pytest

from bench_scripts import load_benchmark


def _pupil_sampling():
    return load_benchmark("pupil_sampling")


def test_coarse_grid_departs_from_the_fine_one_most_for_large_wavefronts(capsys):
    pytest.importorskip("hcipy")
    assert _pupil_sampling().main(["--grids", "120", "60", "--per-bin", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reference"] == "120" and list(out["rel_diff"]) == ["60"]
    diff = out["rel_diff"]["60"]
    assert len(diff) == len(out["bins_nm"]) and all(d > 0 for d in diff)
    # the folded-back light grows with the slopes: the top bin departs most
    assert diff[-1] > 2 * diff[0]
    assert 0 < out["flat_rel_diff"]["60"] < 0.5


def test_bad_grids_are_named(capsys):
    mod = _pupil_sampling()
    for grids in (["120"], ["120", "100"]):
        with pytest.raises(SystemExit):
            mod.main(["--grids", *grids])
        assert "--grids" in capsys.readouterr().err
