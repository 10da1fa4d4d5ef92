"""Datasets and a checkpoint that several test modules share, each built once per session.

Building them takes most of the time of the tests that use them (``small_checkpoint`` runs
``lerobot-train``), hence session scope.
"""

import subprocess
from pathlib import Path

import pytest
from fixtures.prepared import FixtureSpec, lerobot_train_command, make_prepared_dataset


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """A prepared fixture dataset, ``local/small``: 3 trials a class of 20 frames, split 50/25/25."""
    root = tmp_path_factory.mktemp("datasets") / "small"
    return make_prepared_dataset(root, FixtureSpec(episodes_per_class=3, frames=20), repo_id="local/small")


@pytest.fixture(scope="session")
def noflow_dataset(tmp_path_factory) -> Path:
    """``local/noflow``: one 8-frame trial a class, state and action only (as before ``densetact prepare``)."""
    root = tmp_path_factory.mktemp("datasets") / "noflow"
    spec = FixtureSpec(episodes_per_class=1, frames=8, with_flow=False)
    return make_prepared_dataset(root, spec, repo_id="local/noflow")


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory, small_dataset) -> Path:
    """The last checkpoint (``pretrained_model``) of 6 ``lerobot-train`` steps on ``small_dataset``; its
    output is saved beside ``checkpoints`` as ``train_log.txt``."""
    out = tmp_path_factory.mktemp("train") / "small"
    cmd = lerobot_train_command(
        small_dataset,
        out,
        "--policy.n_frames=8",
        "--steps=6",
        "--batch_size=4",
        "--num_workers=0",
        "--log_freq=1",
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    (out / "train_log.txt").write_text(proc.stdout + proc.stderr)
    return out / "checkpoints" / "last" / "pretrained_model"
