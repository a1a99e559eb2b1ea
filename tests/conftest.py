"""Shared fixtures: the ``device`` fixture runs a test on the CPU and on every CUDA device.

On a machine without CUDA the CUDA case is collected and skipped with a visible reason.
"""

import os
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# calibrations are kept on disk between runs; the tests keep theirs apart from the user's
os.environ.setdefault("WARP_SCAFFOLD_CACHE", tempfile.mkdtemp(prefix="warp-scaffold-tests-"))


def _cuda_params():
    from scaffold.runtime.device import cuda_devices

    names = cuda_devices()
    if names:
        return [pytest.param(n, id=n) for n in names]
    return [pytest.param("cuda", id="cuda", marks=pytest.mark.skip(reason="no CUDA device"))]


@pytest.fixture(params=[pytest.param("cpu", id="cpu"), *_cuda_params()])
def device(request):
    """A Warp device name: 'cpu', then each CUDA device (skipped where there is none)."""
    return request.param
