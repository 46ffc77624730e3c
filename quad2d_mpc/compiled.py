"""Every numba kernel of the SQP, compiled (or loaded from numba's cache) at once.

numba compiles a kernel at its first call and keeps the machine code in its cache:
``__pycache__`` next to the module where that folder is writable (a venv), else the
user's cache folder (``~/.cache/numba``), or ``NUMBA_CACHE_DIR`` when set.  Later
processes load it.  Right after ``pip install`` the cache is empty: ``quad2d-warm-up``
(:func:`main`) fills it once, and a process that finds it empty says so before it
compiles (docs/install.md).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from collections.abc import Callable

# The modules whose numba kernels the SQP calls (each warm_up below reaches all of them).
KERNEL_MODULES = ("quad2d_mpc.dynamics_kernels", "quad2d_mpc.newton", "quad2d_mpc.qp.block_pdas")

# What compiling every kernel takes on a 2-core machine, s (measured in docs/install.md).
COMPILE_SECONDS = 20

ANNOUNCE_PREFIX = "quad2d: compiling the solver's kernels once per install"


def kernels() -> list:
    """The SQP's cached numba dispatchers ([] when numba is missing: the kernels run as Python)."""
    try:
        from numba.core.dispatcher import Dispatcher
    except ImportError:  # pragma: no cover - numba is a dependency
        return []
    found = []
    for name in KERNEL_MODULES:
        module = importlib.import_module(name)
        for value in vars(module).values():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == name:
                found.append(value)
    return found


def uncached(dispatchers: list) -> list[str]:
    """The names of the kernels that numba's cache holds no machine code for.

    numba's own index check: missing, or written for another source file or numba version.
    """
    missing = []
    for d in dispatchers:
        try:
            index = d._cache._cache_file._load_index()  # numba's cache API has no public check
        except Exception:  # an unreadable or unknown layout: numba will compile
            index = {}
        if not index:
            missing.append(d.py_func.__qualname__)
    return missing


def cache_folders(dispatchers: list) -> list[str]:
    """Where numba reads and writes the kernels' cache (one folder per source folder)."""
    return sorted({d._cache._cache_path for d in dispatchers if hasattr(d._cache, "_cache_path")})


def _to_stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def warm_up(announce: Callable[[str], None] | None = None) -> None:
    """Compile or load the dynamics, Riccati and block-solve kernels on tiny problems.

    When some kernel is not in numba's cache, ``announce`` (default: a line on stderr)
    is told first that a compile of about how many seconds follows.
    """
    dispatchers = kernels()
    missing = uncached(dispatchers)
    if missing:
        seconds = 5 * math.ceil(COMPILE_SECONDS * len(missing) / len(dispatchers) / 5)
        (announce or _to_stderr)(
            f"{ANNOUNCE_PREFIX}, about {seconds} s ({len(missing)} of {len(dispatchers)} "
            "not in numba's cache yet; `quad2d-warm-up` after installing does it ahead)"
        )
    from quad2d_mpc import dynamics_kernels
    from quad2d_mpc.qp import block_pdas

    dynamics_kernels.warm_up()
    block_pdas.warm_up()


def main(argv: list[str] | None = None) -> int:
    """``quad2d-warm-up``: fill numba's cache, so no node's first start compiles."""
    parser = argparse.ArgumentParser(
        prog="quad2d-warm-up",
        description="Compile the SQP's numba kernels into numba's cache, once per install "
        "(and after a numba upgrade), so the first `ros2 run quad2d mpc` starts at once.",
    )
    parser.parse_args(argv)
    dispatchers = kernels()
    before = uncached(dispatchers)
    start = time.perf_counter()
    warm_up(announce=print)
    took = time.perf_counter() - start
    left = uncached(dispatchers)
    folders = ", ".join(cache_folders(dispatchers))
    if left:
        print(
            f"quad2d-warm-up: numba did not keep {len(left)} kernels ({', '.join(left)}) "
            f"in {folders}: is it writable? (NUMBA_CACHE_DIR picks another folder)",
            file=sys.stderr,
        )
        return 1
    done = f"compiled {len(before)} and loaded {len(dispatchers) - len(before)}"
    print(f"quad2d-warm-up: {done} kernels in {took:.1f} s; numba's cache: {folders}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
