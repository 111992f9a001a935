"""What a benchmark ran on, for its JSON: figures from two machines compare only
next to their CPUs and library versions."""

from __future__ import annotations

import os
import platform

#: CPU features that change the speed of the int8 and 4-bit products.
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")


def describe() -> dict:
    """``{"cpu", "cpu_family_model", "cpu_flags", "cpus", "python", "numpy",
    "onnxruntime"}``; a value that cannot be found is None (no /proc/cpuinfo, a
    package not installed). A virtual machine's model name may be only the vendor's
    ("AMD EPYC"): the family and model numbers tell its generation."""
    cpu, flags, family, model = None, None, None, None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and cpu is None:
                    cpu = value.strip()
                elif key == "cpu family" and family is None:
                    family = value.strip()
                elif key == "model" and model is None:
                    model = value.strip()
                elif key == "flags" and flags is None:
                    have = set(value.split())
                    flags = [x for x in ISA_FLAGS if x in have]
                if None not in (cpu, flags, family, model):
                    break
    except OSError:
        pass
    if cpu is None:
        cpu = platform.processor() or None
    out = {"cpu": cpu, "cpu_family_model": f"{family}/{model}" if family and model else None,
           "cpu_flags": flags, "cpus": len(os.sched_getaffinity(0))
           if hasattr(os, "sched_getaffinity") else os.cpu_count(),
           "python": platform.python_version()}
    for name in ("numpy", "onnxruntime"):
        try:
            out[name] = __import__(name).__version__
        except ImportError:
            out[name] = None
    return out
