"""The numeric platform a run executed on: what decides whether its floats can be reproduced.

numpy (SIMD dispatch), OpenBLAS (kernels per core type), OpenCV (SIMD dispatch), ONNX Runtime
(MLAS kernels per instruction set) and numba/LLVM (the target CPU) choose code paths by the CPU
they run on, and each library version may change its arithmetic. A replay is bit-exact only where
all of these are the same; `fingerprint` hashes exactly those facts (the effective choices, so
``NPY_DISABLE_CPU_FEATURES`` or ``NUMBA_CPU_NAME`` give another fingerprint, as another CPU would).
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import json
import os
import platform
from functools import cache
from importlib import metadata

# The distributions whose arithmetic reaches a recorded number.
NUMERIC_LIBRARIES = ("numpy", "scipy", "opencv-python-headless", "onnxruntime", "numba",
                     "llvmlite", "mujoco", "pin", "pybullet")
# Instruction-set extensions that change which kernels those libraries run.
_ISA_FLAGS = ("sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq",
              "avx512cd", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16",
              "avx_vnni", "amx_tile", "neon", "asimd", "sve")


def _cpu_model_and_flags() -> tuple[str, list[str]]:
    model, flags = platform.processor() or platform.machine(), set[str]()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "Model") and model in ("", platform.machine()):
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model, sorted(f for f in _ISA_FLAGS if f in flags)


def _numpy_dispatch() -> str:
    try:
        from numpy._core._multiarray_umath import (
            __cpu_baseline__,
            __cpu_dispatch__,
            __cpu_features__,
        )
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import (  # type: ignore[no-redef]
            __cpu_baseline__,
            __cpu_dispatch__,
            __cpu_features__,
        )
    used = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    return " ".join(["baseline:", *__cpu_baseline__, "dispatch:", *used])


def _openblas_core() -> str:
    import numpy

    for lib in glob.glob(os.path.join(os.path.dirname(numpy.__file__) + ".libs", "*openblas*")):
        try:
            dll = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                     "openblas_get_corename64_", "openblas_get_corename"):
            fn = getattr(dll, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode(errors="replace")
    return "unknown"


def _opencv_dispatch() -> str:
    try:
        import cv2

        return cv2.getCPUFeaturesLine()
    except Exception:  # noqa: BLE001 - an absent or broken OpenCV is a fact of the platform
        return "absent"


def _numba_target() -> str:
    try:
        import numba
        from llvmlite import binding

        return getattr(numba.config, "CPU_NAME", None) or binding.get_host_cpu_name()
    except Exception:  # noqa: BLE001
        return "absent"


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


@cache
def describe() -> dict[str, str]:
    """Everything that decides the platform's floating-point results, as strings."""
    model, flags = _cpu_model_and_flags()
    out = {
        "cpu": model,
        "cpu_flags": " ".join(flags),
        "machine": platform.machine(),
        "os": f"{platform.system()} {platform.release()}",
        "libc": " ".join(platform.libc_ver()),
        "python": platform.python_version(),
        "numpy_dispatch": _numpy_dispatch(),
        "openblas_core": _openblas_core(),
        "opencv_dispatch": _opencv_dispatch(),
        "numba_cpu": _numba_target(),
        "onnxruntime_graph": os.environ.get("PEGHOLE_ORT_OPTIMIZATION", "all"),
    }
    for dist in NUMERIC_LIBRARIES:
        out[f"version.{dist}"] = _version(dist)
    return out


# What decides the arithmetic (the OS release and the CPU's marketing name do not, once the
# effective kernels and instruction sets are known).
_DECIDING = ("cpu_flags", "machine", "libc", "python", "numpy_dispatch", "openblas_core",
             "opencv_dispatch", "numba_cpu", "onnxruntime_graph",
             *(f"version.{d}" for d in NUMERIC_LIBRARIES))


def fingerprint(desc: dict[str, str] | None = None) -> str:
    """A short hash of the deciding facts: equal fingerprints replay bit-exactly."""
    desc = describe() if desc is None else desc
    deciding = {k: desc.get(k, "") for k in _DECIDING}
    return hashlib.sha256(json.dumps(deciding, sort_keys=True).encode()).hexdigest()[:16]


def differences(recorded: dict[str, str], here: dict[str, str] | None = None) -> list[str]:
    """The deciding facts that differ, as ``key: recorded -> here`` lines."""
    here = describe() if here is None else here
    return [f"{k}: {recorded.get(k, '?')} -> {here.get(k, '?')}" for k in _DECIDING
            if recorded.get(k, "") != here.get(k, "")]
