"""`densetact`'s allocator settings: large freed blocks kept for reuse, the user's own settings respected.

Each case runs in its own Python process: the settings last for the life of a process."""

import os
import subprocess
import sys

import pytest

# Allocates and frees a 40 MB array 100 times (about a training step's activations); prints whether the
# settings were applied, the page faults the loop took, and what a child process sees of them.
PROBE = """
import os, resource, subprocess, sys
import numpy as np
from lerobot_densetact.cli.allocator import keep_freed_blocks
applied = keep_freed_blocks()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    a = np.ones((8, 50, 2, 96, 128), np.float32)
    del a
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
child = subprocess.run(
    [sys.executable, "-c", "import os; print(os.environ.get('MALLOC_MMAP_THRESHOLD_'))"],
    capture_output=True, text=True, check=True,
).stdout.strip()
print(applied, faults, child)
"""


def probe(**env: str) -> tuple[bool, int, str]:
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
    return out[0] == "True", int(out[1]), out[2]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_here_and_in_the_processes_started():
    applied, faults, child = probe()
    off, faults_off, child_off = probe(DENSETACT_MALLOC_TUNING="0")
    assert applied and child == str(256 * 2**20)
    assert not off and child_off == "None"
    # glibc's defaults map each 40 MB array afresh (400 to 900 faults each on the machine this was written on);
    # kept, the block is faulted in once
    assert faults_off > 10_000 and faults < faults_off / 20, (faults, faults_off)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_users_own_allocator_settings_stand():
    applied, faults, child = probe(MALLOC_TRIM_THRESHOLD_="4096")
    assert not applied and child == "None"
