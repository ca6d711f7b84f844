import logging
import os
import sys

import pytest

from drive.numerics import pin_numeric_paths

PINNED = ("NPY_DISABLE_CPU_FEATURES", "ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS")


@pytest.fixture
def clean_env(monkeypatch):
    for name in PINNED:  # set first, so that teardown restores each as it was, absent included
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    return monkeypatch


def test_avx512_machines_get_the_avx2_paths_and_others_nothing(clean_env, tmp_path):
    plain, avx512 = tmp_path / "plain", tmp_path / "avx512"
    plain.write_text("flags\t\t: fpu sse2 avx avx2 fma\n")
    avx512.write_text("flags\t\t: fpu sse2 avx avx2 fma avx512f avx512dq avx512bw\n")
    assert pin_numeric_paths(plain) == {} and not any(name in os.environ for name in PINNED)
    pinned = pin_numeric_paths(avx512)
    assert set(pinned) == set(PINNED)
    assert os.environ["ATEN_CPU_CAPABILITY"] == "avx2" and "AVX512" in os.environ["NPY_DISABLE_CPU_FEATURES"]


def test_a_variable_the_user_set_is_kept(clean_env, tmp_path):
    avx512 = tmp_path / "cpuinfo"
    avx512.write_text("flags\t\t: avx2 avx512f\n")
    clean_env.setenv("ATEN_CPU_CAPABILITY", "default")
    assert "ATEN_CPU_CAPABILITY" not in pin_numeric_paths(avx512)
    assert os.environ["ATEN_CPU_CAPABILITY"] == "default"


def test_numpy_or_torch_loaded_before_drive_is_warned_about(clean_env, tmp_path, caplog):
    avx512, plain = tmp_path / "avx512", tmp_path / "plain"
    avx512.write_text("flags\t\t: avx2 avx512f\n")
    plain.write_text("flags\t\t: avx2\n")
    assert "numpy" in sys.modules  # the tests import it before this runs
    with caplog.at_level(logging.WARNING, logger="drive.numerics"):
        pin_numeric_paths(plain)
        assert not caplog.records  # nothing to pin, nothing to warn about
        pin_numeric_paths(avx512)
    assert len(caplog.records) == 1 and "numpy" in caplog.records[0].getMessage()
    assert "ATEN_CPU_CAPABILITY='avx2'" in caplog.records[0].getMessage()


def test_nothing_is_warned_about_when_drive_comes_first(clean_env, tmp_path, caplog):
    avx512 = tmp_path / "avx512"
    avx512.write_text("flags\t\t: avx2 avx512f\n")
    for name in ("numpy", "torch"):  # as a fresh interpreter that imports drive first sees them
        clean_env.delitem(sys.modules, name, raising=False)
    with caplog.at_level(logging.WARNING, logger="drive.numerics"):
        assert set(pin_numeric_paths(avx512)) == set(PINNED)
    assert not caplog.records


def test_the_simulator_sees_the_pinned_numpy():
    """On an AVX-512 machine numpy's own arctan differs from the C library's unless pinned; pinned, they agree."""
    import math

    import numpy as np

    x = np.random.default_rng(0).uniform(-10.0, 10.0, 20_000)
    assert np.array_equal(np.arctan(x), np.array([math.atan(value) for value in x]))
    assert np.array_equal(np.exp(x), np.array([math.exp(value) for value in x]))
