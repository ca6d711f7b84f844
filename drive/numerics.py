"""The same floating-point results on every x86 machine: AVX-512 code paths of numpy, torch and MKL turned off.

On a CPU with AVX-512, numpy computes float64 exp, tan, arcsin and arctan with its own vectorised kernels, which
differ from the C library's in the last bit; highway-env's kinematics call them, the batched core (numba) calls
the C library, and the two cores stop agreeing bitwise. torch and MKL likewise pick AVX-512 kernels there, whose
sums round differently, so a fit's weights depend on the machine. Pinning the AVX2 paths gives the results of
machines without AVX-512, where drive's recorded figures come from.

Read when numpy and torch are imported, so `pin_numeric_paths` runs before either: `drive/__init__.py` calls it
first. A variable already set is left as it is. A script that imports numpy or torch before drive gets their
AVX-512 kernels all the same, and a warning that says so.
"""

from __future__ import annotations

import logging
import os
import sys
from importlib import metadata
from pathlib import Path

CPU_INFO = Path("/proc/cpuinfo")
READ_AT_IMPORT = ("numpy", "torch")  # the libraries that read the variables once, when they load

logger = logging.getLogger(__name__)


def has_avx512(cpu_info: Path = CPU_INFO) -> bool:
    """Whether the CPU offers AVX-512 (Linux; elsewhere nothing is pinned)."""
    try:
        return " avx512f" in cpu_info.read_text()
    except OSError:
        return False


def numpy_avx512_features() -> str:
    """numpy's names for its AVX-512 dispatch targets, which changed in numpy 2.5."""
    try:
        major, minor = (int(part) for part in metadata.version("numpy").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return ""
    if (major, minor) >= (2, 5):
        return "X86_V4 AVX512_ICL AVX512_SPR"
    return "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"


def pin_numeric_paths(cpu_info: Path = CPU_INFO) -> dict[str, str]:
    """Set the variables that keep numpy, torch and MKL off their AVX-512 kernels; returns those it set."""
    if not has_avx512(cpu_info):
        return {}
    wanted = {
        "NPY_DISABLE_CPU_FEATURES": numpy_avx512_features(),
        "ATEN_CPU_CAPABILITY": "avx2",
        "MKL_ENABLE_INSTRUCTIONS": "AVX2",
    }
    pinned = {name: value for name, value in wanted.items() if value and name not in os.environ}
    os.environ.update(pinned)
    loaded = [name for name in READ_AT_IMPORT if name in sys.modules]
    if pinned and loaded:
        logger.warning(
            "%s loaded before drive and keeps its AVX-512 kernels, so results may differ from drive's recorded "
            "ones in the last bits: import drive first, or set %s before Python starts",
            " and ".join(loaded),
            " ".join(f"{name}='{value}'" for name, value in pinned.items()),
        )
    return pinned
