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


# --- --quick: one flag, the same meaning in every benchmark -------------------------------------------
QUICK_HELP = ("the smallest run (seconds, for tests and a first look): fewer repeats, a shorter log, the "
              "smallest sizes; {what}; an option given explicitly wins")


def add_quick(ap, what: str) -> None:
    """Add ``--quick`` to the parser ``ap``; ``what`` names what it changes in this benchmark."""
    ap.add_argument("--quick", action="store_true", help=QUICK_HELP.format(what=what))


def resolve_defaults(args, **defaults) -> None:
    """Give each option still ``None`` in ``args`` its default: ``name=(full, quick)``, by ``args.quick``."""
    for name, (full, quick) in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)


def require_positive(ap, args, *names: str) -> None:
    """``ap.error`` (one line, exit 2) for the first option of ``names`` set and not > 0 (a list: any item)."""
    for name in names:
        value = getattr(args, name)
        items = value if isinstance(value, (list, tuple)) else [value]
        if value is not None and not all(x > 0 for x in items):
            ap.error(f"--{name.replace('_', '-')} must be positive, found {value!r}")
