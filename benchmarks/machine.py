"""One line saying what a benchmark ran on: cores, CPU model, and the versions of the numerical
packages. Timings move with the CPU (session 14's machine took 1.4-1.7x session 13's CPU time for the
same work), and simulated cases can differ with package versions, so every report carries it."""

from __future__ import annotations

import os
import platform
from importlib import metadata

PACKAGES = ("numpy", "scipy", "SimpleITK", "numba", "cma", "itk-elastix")


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; else what the platform module says)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def compile_target() -> str:
    """The CPU that numba compiles the inner loops for (LLVM's name, e.g. ``znver3``): its vector width
    sets the speed of the DRR and max-flow kernels."""
    try:
        import llvmlite.binding as llvm
        return llvm.get_host_cpu_name()
    except ImportError:
        return "unknown"


def describe() -> str:
    """``"2 cores (AMD EPYC, compiled for znver3); numpy 2.4.6, scipy 1.17.1, ..."``"""
    versions = []
    for name in PACKAGES:
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{name} absent")
    return f"{os.cpu_count()} cores ({cpu_model()}, compiled for {compile_target()}); " + ", ".join(versions)
