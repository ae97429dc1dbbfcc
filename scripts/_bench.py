"""What the benchmarks print about the machine they ran on (shared by scripts/bench_*.py)."""

from __future__ import annotations

import os
import platform

import casadi as ca
import numpy as np


def machine_info(extra_versions: str = "") -> list[str]:
    """Lines naming the CPU, the cores usable and the load, and the library versions.

    ``extra_versions`` (e.g. ``"do-mpc 5.1.2"``) is added after CasADi's version.
    """
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load = "n/a"
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = f"python {platform.python_version()}, casadi {ca.__version__}, "
    if extra_versions:
        versions += extra_versions + ", "
    return [f"cpu: {cpu}",
            f"cpu count: {os.cpu_count()} (usable by this process: {usable}), load average {load}",
            versions + f"numpy {np.__version__}, {platform.system()} {platform.release()}"]
