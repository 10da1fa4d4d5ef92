"""`densetact`'s allocator settings: large freed blocks kept for reuse, the user's own settings respected.

Each case runs in its own Python process: the settings last for the life of a process."""

import os
import subprocess
import sys

import pytest

# Allocates and frees a 40 MB array 100 times (about a training step's activations); prints whether the
# settings were applied, the bytes glibc held in mmapped blocks while one array was alive (mallinfo2's
# hblkhd), the page faults the loop took, and what a child process sees of the settings.
PROBE = """
import ctypes, os, resource, subprocess, sys
import numpy as np
from lerobot_densetact.cli.allocator import keep_freed_blocks

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost"
    )]

mallinfo2 = getattr(ctypes.CDLL(None), "mallinfo2", None)  # glibc 2.33 on
if mallinfo2 is not None:
    mallinfo2.restype = MallInfo2
applied = keep_freed_blocks()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    a = np.ones((8, 50, 2, 96, 128), np.float32)
    mapped = mallinfo2().hblkhd if mallinfo2 is not None else -1
    del a
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
child = subprocess.run(
    [sys.executable, "-c", "import os; print(os.environ.get('MALLOC_MMAP_THRESHOLD_'))"],
    capture_output=True, text=True, check=True,
).stdout.strip()
print(applied, mapped, faults, child)
"""


def probe(**env: str) -> tuple[bool, int, int, str]:
    clean = {
        k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES", "DENSETACT_"))
    }
    out = subprocess.run(
        [sys.executable, "-c", PROBE],
        env=clean | env,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout.split()
    if out[1] == "-1":
        pytest.skip("no mallinfo2 (glibc before 2.33)")
    return out[0] == "True", int(out[1]), int(out[2]), out[3]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_here_and_in_the_processes_started():
    applied, mapped, faults, child = probe()
    off, mapped_off, faults_off, child_off = probe(DENSETACT_MALLOC_TUNING="0")
    assert applied and child == str(256 * 2**20)
    assert not off and child_off == "None"
    # glibc's own settings map each 40 MB array afresh and unmap it when freed; kept, it comes from the heap
    # and the heap keeps it for the next one, so it is faulted in once instead of 100 times
    assert mapped_off >= 8 * 50 * 2 * 96 * 128 * 4 and mapped < 2**20, (mapped, mapped_off)
    assert faults < faults_off / 2, (faults, faults_off)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_users_own_allocator_settings_stand():
    applied, mapped, _, child = probe(MALLOC_TRIM_THRESHOLD_="4096")
    assert not applied and child == "None"
    assert mapped >= 8 * 50 * 2 * 96 * 128 * 4  # glibc's mmap threshold, not ours


def test_an_unknown_opt_out_value_is_named_with_its_fix(monkeypatch, capsys):
    from lerobot_densetact.cli.main import main

    monkeypatch.setenv("DENSETACT_MALLOC_TUNING", "maybe")
    with pytest.raises(SystemExit) as stop:
        main(["simulate", "--help"])
    assert stop.value.code == 2
    assert "DENSETACT_MALLOC_TUNING='maybe' is neither on nor off: set it to 0" in capsys.readouterr().err
