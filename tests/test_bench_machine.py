"""benchmarks/_machine.py: the machine a benchmark's figures came from."""

import json
import os

import pytest

from bench_scripts import load_benchmark


def test_the_description_names_the_cpu_and_the_libraries():
    machine = load_benchmark("_machine")
    d = machine.describe()
    json.dumps(d)                                   # goes into the benchmark's JSON
    if os.path.exists("/proc/cpuinfo"):
        assert isinstance(d["cpu"], str) and d["cpu"]
        assert isinstance(d["cpu_flags"], list)
        assert set(d["cpu_flags"]) <= set(machine.ISA_FLAGS)
    assert d["cpus"] >= 1
    ort = pytest.importorskip("onnxruntime")
    import numpy
    assert d["onnxruntime"] == ort.__version__ and d["numpy"] == numpy.__version__
