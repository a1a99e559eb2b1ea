"""Choosing a compute device and starting Warp quietly.

Every computation takes a device name: ``'cpu'`` (the default), ``'cuda'`` / ``'cuda:N'``, or
``'auto'`` (the first CUDA device if there is one, else the CPU). Functions that receive arrays
take the device from the arrays; ``device=`` is only used to create them.
"""

from __future__ import annotations

import functools
import os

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
