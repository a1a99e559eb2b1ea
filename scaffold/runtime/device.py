"""Choosing a compute device and starting Warp quietly.

Every computation takes a device name: ``'cpu'`` (the default), ``'cuda'`` / ``'cuda:N'``, or
``'auto'`` (the first CUDA device if there is one, else the CPU). Functions that receive arrays
take the device from the arrays; ``device=`` is only used to create them.

CPU threads: Warp runs each CPU launch on one core, so the package splits launches into z-slabs
over the cores this process may use (its CPU affinity); VTK's flying edges and NumPy's BLAS keep
thread pools of their own. :func:`thread_limit` sets all three to one number for a block.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator

DEVICE_CHOICES = ("cpu", "cuda", "cuda:N", "auto")


@functools.cache
def warp():
    """Import and initialise Warp once, without its start-up banner; return the module."""
    import os
    import sys

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    # Warp's native library prints a line on stderr when no CUDA driver exists (every CPU-only
    # machine); silence the file descriptor for the duration of init only.
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return wp


def resolve_device(device: str | None = "cpu") -> str:
    """Return the Warp device name for ``device``.

    Parameters
    ----------
    device : {'cpu', 'cuda', 'cuda:N', 'auto'} or None
        ``None`` means ``'cpu'``.

    Raises
    ------
    ValueError
        If the name is not one of the choices, or names a CUDA device that is not present.
    """
    wp = warp()
    name = "cpu" if device is None else str(device).strip().lower()
    available = [str(d) for d in wp.get_devices()]
    cuda = [d for d in available if d.startswith("cuda")]
    if name == "auto":
        return cuda[0] if cuda else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not cuda:
            raise ValueError(
                f"device {device!r} was asked for but Warp sees no CUDA device "
                f"(available: {', '.join(available)}); use 'cpu' or 'auto'"
            )
        target = cuda[0] if name == "cuda" else name
        if target not in cuda:
            raise ValueError(
                f"device {device!r} is not present (available: {', '.join(available)})"
            )
        return target
    raise ValueError(f"unknown device {device!r}; expected one of {', '.join(DEVICE_CHOICES)}")


def cuda_devices() -> list[str]:
    """Names of the CUDA devices Warp can use (empty on a machine without one)."""
    return [str(d) for d in warp().get_devices() if str(d).startswith("cuda")]


def available_memory_bytes() -> int:
    """Memory the OS can give this process now (``MemAvailable``), in bytes."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def split_launch(launch, n: int, kernel, device, *, most: int | None = None) -> None:
    """Call ``launch(lo, hi)`` over the ranges of ``0 .. n``: on the CPU one range per usable
    core (at most ``most``), in threads -- a Warp CPU launch runs on one core and releases the
    GIL -- with ``kernel`` loaded once first; on a GPU once, over all of it. Each range must
    write its own items, so every split gives the same result."""
    from concurrent.futures import ThreadPoolExecutor

    threads = min(usable_cores(), most or n, n) if str(device).startswith("cpu") else 1
    if threads <= 1:
        launch(0, n)
        return
    warp().load_module(kernel.module, device=device)
    bounds = [n * t // threads for t in range(threads + 1)]
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(lambda t: launch(bounds[t], bounds[t + 1]), range(threads)))


@contextlib.contextmanager
def thread_limit(threads: int | None = None) -> Iterator[dict]:
    """Run a block with ``threads`` CPU threads for Warp's slabs, VTK and NumPy/BLAS.

    The process is held to ``threads`` of its cores (CPU affinity, which the slab split and the
    distance transforms follow), VTK's SMP pool is sized to match and BLAS / OpenMP pools are
    limited (threadpoolctl); all are restored when the block ends. Yields
    :func:`thread_counts` as set.

    Parameters
    ----------
    threads : int, optional
        1 to the number of usable cores; ``None`` means all of them.

    Raises
    ------
    ValueError
        ``threads`` below 1 or above the usable cores, or a limit this OS cannot set.
    """
    from threadpoolctl import threadpool_limits

    cores = usable_cores()
    n = cores if threads is None else threads
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= cores:
        raise ValueError(
            f"threads must be a whole number from 1 to {cores} (usable cores), got {n!r}"
        )
    saved = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if n < cores and saved is None:
        raise ValueError(f"threads {n}: this OS has no CPU affinity to hold the process to")
    vtk = _vtk_smp()
    vtk_before = None
    if vtk is not None and vtk.GetBackend() != "Sequential":
        vtk_before = vtk.GetEstimatedNumberOfThreads()
    try:
        if saved is not None and n < cores:
            os.sched_setaffinity(0, sorted(saved)[:n])
        if vtk is not None:
            if vtk.GetBackend() == "Sequential":
                vtk.SetBackend("STDThread")
            vtk.Initialize(n)
        with threadpool_limits(limits=n):
            yield thread_counts()
    finally:
        if saved is not None:
            os.sched_setaffinity(0, saved)
        if vtk is not None:
            vtk.Initialize(vtk_before or 0)  # 0: VTK's default, all hardware threads


def _vtk_smp():
    """VTK's ``vtkSMPTools`` where VTK is installed, else None (imported only if present)."""
    import importlib.util

    if importlib.util.find_spec("vtkmodules") is None:
        return None
    from vtkmodules.vtkCommonCore import vtkSMPTools

    return vtkSMPTools


def thread_counts() -> dict:
    """CPU threads each pool uses now: ``cores`` (usable), ``warp_cpu_slabs``, ``vtk`` (None
    without VTK) and ``blas`` (the largest BLAS pool; None if NumPy has none loaded)."""
    from threadpoolctl import threadpool_info

    vtk = _vtk_smp()
    blas = [p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"]
    return {
        "cores": usable_cores(),
        "warp_cpu_slabs": usable_cores(),
        "vtk": vtk.GetEstimatedNumberOfThreads() if vtk is not None else None,
        "blas": max(blas) if blas else None,
    }
