"""Calibrations kept on disk between runs: read back equal, keyed by their inputs, never trusted
when unreadable, and not kept when the cache is off."""

import numpy as np
import pytest

from scaffold.fields import calibration as C


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(C.CACHE_ENV, str(tmp_path))
    C.calibrate.cache_clear()
    yield tmp_path / "calibration"
    C.calibrate.cache_clear()


def _same(a, b):
    np.testing.assert_array_equal(a.level, b.level)
    np.testing.assert_array_equal(a.porosity, b.porosity)
    assert a.reachable == b.reachable and a.scale == b.scale


def test_a_fresh_process_reads_the_calibration_back_bit_for_bit(cache, monkeypatch):
    first = C.calibrate("schwarz-p", "network")
    files = list(cache.glob("*.npz"))
    assert len(files) == 1 and not list(cache.glob(".cal-*"))  # written whole
    C.calibrate.cache_clear()  # as a new process would start

    def not_again(*args):
        raise AssertionError("sampled the unit cell again")

    monkeypatch.setattr(C, "_calibrate", not_again)
    _same(C.calibrate("schwarz-p", "network"), first)
    with pytest.raises(AssertionError):  # other inputs are another entry
        C.calibrate("schwarz-p", "sheet")


def test_an_unreadable_entry_is_computed_again_and_replaced(cache):
    first = C.calibrate("gyroid", "sheet")
    (path,) = cache.glob("*.npz")
    path.write_bytes(b"not a calibration")
    C.calibrate.cache_clear()
    _same(C.calibrate("gyroid", "sheet"), first)
    C.calibrate.cache_clear()
    assert C._load(path, "gyroid", "sheet") is not None


def test_the_key_follows_inputs_and_code(cache, monkeypatch):
    a = C._cache_path("gyroid", "network", (), None)
    assert a == C._cache_path("gyroid", "network", (), None)
    assert a != C._cache_path("gyroid", "network", ((1.0, 1, 0, 0, 1.0, 0.0),), None)
    monkeypatch.setattr(C, "CALIBRATION_SAMPLES", C.CALIBRATION_SAMPLES + 1)
    assert a != C._cache_path("gyroid", "network", (), None)


def test_no_files_when_the_cache_is_off(tmp_path, monkeypatch):
    monkeypatch.setenv(C.CACHE_ENV, "off")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    C.calibrate.cache_clear()
    try:
        assert C.cache_folder() is None
        C.calibrate("schwarz-p", "network")
        assert not any(tmp_path.rglob("*.npz"))
    finally:
        C.calibrate.cache_clear()
