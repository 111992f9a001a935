"""benchmarks/model_load.py: its JSON, with the interpreter-lock holds of a load and of
the free of the model a swap retires."""

import json
import math

from bench_scripts import load_benchmark


def test_model_load_prints_the_load_and_free_figures(capsys):
    mod = load_benchmark("model_load")
    assert mod.main(["--n", "2", "--lock-holds"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["precision"] == "int8" and out["n"] == 2
    assert 0 < out["cpu_ms"]["min"] <= out["cpu_ms"]["p50"] <= out["cpu_ms"]["max"]
    holds = out["lock_holds"]
    assert set(holds) == {"quiet_max_ms", "load_max_ms", "load_pauses_over_1ms",
                          "load_ms_in_pauses_over_1ms", "free_ms", "free_max_ms"}
    for key, v in holds.items():
        assert set(v) == {"p50", "max"} and 0 <= v["p50"] <= v["max"], (key, v)
        assert math.isfinite(v["max"]), key
    # dropping a 1000-mode int8 model does free memory: it takes some time, not none
    assert holds["free_ms"]["p50"] > 0
