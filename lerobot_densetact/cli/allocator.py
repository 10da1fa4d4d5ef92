"""glibc's allocator told to keep the large blocks a step frees, so that the next step reuses them.

glibc serves each allocation above its mmap threshold (128 KiB at start, rising by itself to at most 32 MiB)
with a fresh ``mmap`` and unmaps it on ``free`` (mallopt(3)), so every such block costs a page fault per
page the first time it is written. A training step's activations and a prepared episode's flow are larger
than that and are allocated and freed again and again, so the faults are much of the time a step spends in
the kernel. With the blocks kept (an mmap threshold of 256 MiB, and freed memory given back to the system
only above 1 GiB) the results are bit for bit the same: allocation changes where memory lies, not what is
computed. benchmarks/results/demo.md measures the time and the peak memory both ways."""

import ctypes
import os
import sys

from lerobot_densetact.errors import DenseTactError

# mallopt(3)'s parameters, and the environment variables by which glibc reads the same at a process's start.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
SETTINGS = {
    "MALLOC_MMAP_THRESHOLD_": (M_MMAP_THRESHOLD, 256 * 2**20),
    "MALLOC_TRIM_THRESHOLD_": (M_TRIM_THRESHOLD, 2**30),
}
# Set to 0 to keep glibc's own settings (to compare, or where the memory kept matters more than the time).
OPT_OUT = "DENSETACT_MALLOC_TUNING"
OFF, ON = ("0", "false", "off", "no"), ("1", "true", "on", "yes", "")


def keep_freed_blocks() -> bool:
    """Apply :data:`SETTINGS` to this process and, through the environment, to the processes it starts
    (``lerobot-train``, spawned workers). Does nothing off glibc, where ``DENSETACT_MALLOC_TUNING=0``, or
    where the user set either variable (theirs stands). Returns whether it applied them."""
    choice = os.environ.get(OPT_OUT, "").strip().lower()
    if choice not in OFF + ON:
        raise DenseTactError(
            f"{OPT_OUT}={os.environ[OPT_OUT]!r} is neither on nor off: set it to 0 to keep glibc's own allocator "
            f"settings, or unset it."
        )
    if not sys.platform.startswith("linux") or choice in OFF:
        return False
    if any(name in os.environ for name in SETTINGS) or "GLIBC_TUNABLES" in os.environ:
        return False
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None:  # not glibc
        return False
    applied = True
    for name, (param, value) in SETTINGS.items():
        if mallopt(param, value):
            os.environ[name] = str(value)
        else:  # a value this glibc refuses: it keeps its own
            applied = False
    return applied
