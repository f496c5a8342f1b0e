"""The fkcal command's allocator policy (fkcal/allocator.py): freed blocks stay in the heap."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys

import pytest

import fkcal.allocator as allocator
from fkcal.cli import main

GLIBC = sys.platform.startswith("linux") and hasattr(ctypes.CDLL(None), "mallinfo2")

# How many mmapped blocks hold a 160 MB array allocated after the call (mallinfo2's hblks).
PROBE = """
import ctypes, sys
import numpy as np
from fkcal.allocator import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "policy" else None

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2().hblks
a = np.ones(20_000_000)
print(applied, libc.mallinfo2().hblks - before)
"""


def _probe(mode: str, env: dict[str, str]) -> str:
    res = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, env=env, check=True)
    return res.stdout.strip()


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt/mallinfo2")
def test_a_large_array_comes_from_the_heap_under_the_policy():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    assert _probe("none", env) == "None 1"  # glibc's default: the array is its own mmap
    assert _probe("policy", env) == "True 0"  # in the heap, reused once freed


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt/mallinfo2")
def test_the_users_malloc_settings_win():
    env = dict(os.environ, MALLOC_ARENA_MAX="2")
    assert _probe("policy", env) == "False 1"
    assert not allocator.keep_freed_memory({"GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=65536"})
    assert not allocator.keep_freed_memory({"MALLOC_TRIM_THRESHOLD_": "0"})


def test_the_command_applies_it_before_it_runs(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: calls.append(True) or True)
    assert main(["calibrate", "--robot", "/nonexistent/robot.toml", "--data", "/nonexistent/d.csv"]) == 2
    assert calls == [True]
    capsys.readouterr()
