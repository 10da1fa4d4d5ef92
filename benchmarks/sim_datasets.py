"""Prepared simulator datasets for the benchmarks, made with the plugin's own commands.

``densetact simulate`` then ``densetact prepare``, run as a user runs them, so that a benchmark measures
the data the project produces (the tests' synthetic factories are for the tests). A dataset is made once
per ``root`` and reused while its ``meta/split.json`` exists.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from lerobot_densetact.data.prepare import PROGRESS_PATH


def densetact(*args: str) -> None:
    """Run the ``densetact`` console script of this interpreter's environment."""
    exe = Path(sys.executable).with_name("densetact")
    subprocess.run([str(exe), *args], check=True)


def simulated_flow_dataset(
    root: str | Path,
    *,
    material: str = "cloth",
    episodes_per_class: int = 1,
    seed: int = 0,
    width: int = 128,
    height: int = 96,
    method: str = "farneback_quarter",
) -> tuple[str, Path]:
    """(repo_id, root) of the prepared (flow) dataset of simulated trials of every class under ``root``.

    The recording goes to ``root/raw``, its prepared copy to ``root/raw_flow`` (prepare's default). The
    defaults (one trial a class, small sensors, the fast flow method) make a dataset for timing, not for
    accuracy. What an earlier call left is reused: a finished recording or one stopped part way (both
    commands resume), and a prepared copy that is finished or resumable.
    """
    root = Path(root)
    raw, prepared = root / "raw", root / "raw_flow"
    repo_id = f"local/{root.name}"
    if (prepared / "meta" / "split.json").is_file():
        return f"{repo_id}_flow", prepared
    if not (prepared / PROGRESS_PATH).is_file():
        shutil.rmtree(prepared, ignore_errors=True)  # neither finished nor resumable: a killed run's
    root.mkdir(parents=True, exist_ok=True)
    densetact(
        "simulate",
        f"--material={material}",
        f"--episodes_per_class={episodes_per_class}",
        f"--seed={seed}",
        f"--width={width}",
        f"--height={height}",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={raw}",
        "--dataset.video=false",
        "--resume=true",
    )
    densetact(
        "prepare",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={raw}",
        f"--flow_method={method}",
        "--resume=true",
    )
    return f"{repo_id}_flow", prepared
