"""keep_freed_memory sets glibc's two thresholds in the right order, once, and leaves a user's own settings alone."""

import ctypes
import sys

import pytest

from cues3d_ns.method import cpu_memory


class _FakeLibc:
    def __init__(self, accept: bool = True):
        self.calls = []
        self.accept = accept

        def mallopt(param, value):
            self.calls.append((param, value))
            return 1 if self.accept else 0

        self.mallopt = mallopt
        self.gnu_get_libc_version = lambda: b"2.36"


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(cpu_memory, "_state", {"done": None})
    for name in cpu_memory._USER_SETTINGS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    libc = _FakeLibc()
    monkeypatch.setattr(ctypes, "CDLL", lambda *_: libc)
    return libc


def test_sets_mmap_then_trim_threshold_once(fresh):
    assert cpu_memory.keep_freed_memory() == "kept"
    # The mmap threshold first: the trim threshold alone stops glibc adapting its mmap threshold (much slower).
    assert fresh.calls == [(-3, 1 << 30), (-1, (1 << 31) - 1)]
    assert cpu_memory.keep_freed_memory() == "kept"  # process-wide: the second pipeline of a process does nothing
    assert len(fresh.calls) == 2


@pytest.mark.parametrize("name", ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"])
def test_user_settings_win(fresh, monkeypatch, name):
    monkeypatch.setenv(name, "1")
    assert cpu_memory.keep_freed_memory() == f"left to the user's {name}"
    assert fresh.calls == []


def test_refusal_and_other_platforms(fresh, monkeypatch):
    fresh.accept = False
    assert cpu_memory.keep_freed_memory() == "glibc refused the mmap threshold"
    assert fresh.calls == [(-3, 1 << 30)]  # never the trim threshold without the mmap threshold
    monkeypatch.setattr(cpu_memory, "_state", {"done": None})
    monkeypatch.setattr(sys, "platform", "darwin")
    assert cpu_memory.keep_freed_memory() == "not glibc"


def test_real_glibc_accepts_both():
    """On this Linux/glibc machine the real call succeeds (the test process keeps its freed memory afterwards)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc only")
    assert cpu_memory._set_thresholds() == "kept"


def test_wanted_follows_the_option_and_the_device():
    """auto = on for CPU only; on / off whatever the device (the pipeline and iteration_time.py share this rule)."""
    from cues3d_ns.method import cpu_memory

    assert cpu_memory.wanted("auto", "cpu") and not cpu_memory.wanted("auto", "cuda")
    assert cpu_memory.wanted("on", "cuda") and not cpu_memory.wanted("off", "cpu")
