"""Datasets and a checkpoint that several test modules share, each built once per test run.

Building them takes most of the time of the tests that use them (``small_checkpoint`` runs
``lerobot-train``), hence session scope; under pytest-xdist (``-n 2``) the workers share them too
(:func:`built_once`), so that no worker builds again what another built.
"""

import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

# LeRobot reads a dataset's parquet files through `datasets.Dataset.from_parquet`, which keeps an Arrow copy
# of each under HF_DATASETS_CACHE (~/.cache/huggingface/datasets) and never removes it, so the copies of
# every run's temporary datasets would pile up in the user's home. The tests, and the LeRobot commands they
# start, keep theirs in a folder of their own. Set before anything imports `datasets`, which reads it once.
HF_DATASETS_CACHE = tempfile.mkdtemp(prefix="densetact-tests-datasets-cache-")
os.environ["HF_DATASETS_CACHE"] = HF_DATASETS_CACHE

import pytest  # noqa: E402
from fixtures.prepared import FixtureSpec, lerobot_train_command, make_prepared_dataset  # noqa: E402

from lerobot_densetact.cli.allocator import keep_freed_blocks  # noqa: E402
from lerobot_densetact.sim.virtual_dynamixel import leave_realtime_scheduling  # noqa: E402

# The allocator settings that `densetact` applies to itself and to the commands it starts (lerobot-train in
# the demo): here to the test process and to the lerobot-record and lerobot-train runs the tests start. They
# change where memory lies, not what is computed (tests/test_allocator.py runs without them).
keep_freed_blocks()

# Fixtures that simulate a recording or run a training (seconds to a minute and a half each, measured in
# docs/development.md): the fast lane (`-m "not slow"`) leaves out every test that needs one, as it leaves
# out the tests marked slow where they stand (whose own run takes a second or more).
HEAVY_FIXTURES = {
    "small_checkpoint",  # lerobot-train
    "layer_recording",  # densetact simulate, then prepare, lerobot-train, add-layers and ACT behind it
    "simulated_cloth",
    "trials",
    "merged_parts",
    "prepared",
    "rubs",
    "stats",
    "fitted",
    "uninterrupted",
    "simulated",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HEAVY_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(HF_DATASETS_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def ordinary_scheduling():
    """Put the test process back on ordinary scheduling after a test that encoded video.

    SVT-AV1 moves the thread that opens an encoder to SCHED_FIFO at top priority where it may (as root).
    The pytest process would then keep a core to itself for the rest of the session, and the subprocesses
    it starts (lerobot-record, lerobot-train) would inherit the policy: on 2 cores the simulated gripper's
    other threads and processes starve, and the timing tests measure the starvation.
    """
    yield
    leave_realtime_scheduling()


def built_once(tmp_path_factory, name: str, build: Callable[[Path], Path]) -> Path:
    """``build(folder)``'s path, built in a folder ``name`` once for the whole run: the first pytest-xdist
    worker to ask builds it while the others wait on its lock, then each reads it (the tests treat these
    folders as read-only). Without xdist, a session fixture alone would do the same."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, which holds each worker's own
    folder, built = base / "shared" / name, base / "shared" / f"{name}.built"
    folder.parent.mkdir(exist_ok=True)
    with FileLock(f"{folder}.lock"):
        if not built.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # what a failed build left
            folder.mkdir()
            built.write_text(str(build(folder)))
    return Path(built.read_text())


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """A prepared fixture dataset, ``local/small``: 3 trials a class of 20 frames, split 50/25/25."""
    spec = FixtureSpec(episodes_per_class=3, frames=20)
    return built_once(
        tmp_path_factory, "small", lambda folder: make_prepared_dataset(folder / "small", spec, "local/small")
    )


@pytest.fixture(scope="session")
def noflow_dataset(tmp_path_factory) -> Path:
    """``local/noflow``: one 8-frame trial a class, state and action only (as before ``densetact prepare``)."""
    root = tmp_path_factory.mktemp("datasets") / "noflow"
    spec = FixtureSpec(episodes_per_class=1, frames=8, with_flow=False)
    return make_prepared_dataset(root, spec, repo_id="local/noflow")


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory, small_dataset) -> Path:
    """The last checkpoint (``pretrained_model``) of 6 ``lerobot-train`` steps on ``small_dataset``, which
    also saved steps 2 and 4; its output is saved beside ``checkpoints`` as ``train_log.txt``."""
    return built_once(
        tmp_path_factory, "small_checkpoint", lambda folder: _train_small(folder / "small", small_dataset)
    )


def _train_small(out: Path, small_dataset: Path) -> Path:
    cmd = lerobot_train_command(
        small_dataset,
        out,
        "--policy.n_frames=8",
        "--steps=6",
        "--save_freq=2",  # checkpoints at steps 2, 4 and 6, for evaluate's --checkpoint=best_val
        "--batch_size=4",
        "--num_workers=0",
        "--log_freq=1",
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    (out / "train_log.txt").write_text(proc.stdout + proc.stderr)
    return out / "checkpoints" / "last" / "pretrained_model"


# ---- the layer head and the gate (tests/test_layer_head.py, tests/test_layer_gate.py) -----------------
# One simulated recording of short 1-layer trials serves them all: a detector trained on it (without the
# wrench, which lerobot-rollout does not pass to a policy), the recording with the detector's feature
# (`densetact add-layers`), and a tiny ACT trained on that copy.

LAYER_TRIAL = {"idle_s": 0.5, "close_steps": 40, "rub_period_s": 2.0, "rub_periods": 2, "release_s": 0.5}
LAYER_SIZE = {"width": 128, "height": 96}
# A 13-frame window: settled before the 4 s rub starts even when lerobot-rollout's loop on a loaded 2-core
# machine gets only 4 of its 10 ticks a second, so the gate decides at the rub's first tick.
LAYER_WINDOW = {"n_frames": 4, "frame_stride": 4}


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now, for a server a test starts."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def layer_frame_batch(t: int) -> dict:
    """A policy batch of one random frame at ``LAYER_SIZE`` (seeded by ``t``), as lerobot-rollout gives a
    policy: both tactile images and the joints' 4 positions."""
    import torch

    from lerobot_densetact.constants import TACTILE_SENSORS

    g = torch.Generator().manual_seed(t)
    h, w = LAYER_SIZE["height"], LAYER_SIZE["width"]
    batch = {f"observation.images.{s}": torch.rand(1, 3, h, w, generator=g) for s in TACTILE_SENSORS}
    batch["observation.state"] = torch.rand(1, 4, generator=g)
    batch["task"] = [""]
    return batch


def _run(cmd: list[str], out: Path) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    (out / "train_log.txt").write_text(proc.stdout + proc.stderr)


@pytest.fixture(scope="session")
def layer_recording(tmp_path_factory) -> Path:
    """``local/layer_sim``: 3 simulated 1-layer cloth trials of 7 s (70 frames, 128x96 images, no video)."""
    from lerobot_densetact.cli.simulate import SimulateConfig, SimulateDatasetConfig, simulate
    from lerobot_densetact.teleoperators.densetact_rub import DenseTactRubConfig

    def build(folder: Path) -> Path:
        root = folder / "layer_sim"
        dataset = SimulateDatasetConfig(
            repo_id="local/layer_sim", root=root, video=False, num_image_writer_threads_per_camera=0
        )
        simulate(
            SimulateConfig(
                dataset=dataset,
                layers=[1],
                episodes_per_class=3,
                seed=3,
                num_workers=1,
                teleop=DenseTactRubConfig(**LAYER_TRIAL),
                **LAYER_SIZE,
            )
        )
        return root

    return built_once(tmp_path_factory, "layer_recording", build)


@pytest.fixture(scope="session")
def layer_detector(tmp_path_factory, layer_recording) -> Path:
    """A tiny layer_classifier (flow and joints, no wrench) after 8 steps on the prepared recording: all its
    trials hold 1 layer, so it answers 1 layer, which makes the gate's decisions known in advance."""
    return built_once(
        tmp_path_factory, "layer_detector", lambda folder: _train_detector(folder, layer_recording)
    )


def _train_detector(out: Path, layer_recording: Path) -> Path:
    from lerobot_densetact.cli.options import DatasetRef
    from lerobot_densetact.cli.prepare import PrepareConfig, PreparedDatasetRef, prepare

    prepared = prepare(
        PrepareConfig(
            DatasetRef("local/layer_sim", layer_recording),
            PreparedDatasetRef("local/layer_sim_flow", str(out / "layer_sim_flow")),
            flow_method="farneback_quarter",
            num_workers=1,
            progress=False,
        )
    )
    cmd = lerobot_train_command(
        prepared.root,
        out / "run",
        "--policy.inputs=[flow_left,flow_right,joints]",
        f"--policy.n_frames={LAYER_WINDOW['n_frames']}",
        f"--policy.frame_stride={LAYER_WINDOW['frame_stride']}",
        "--policy.flow_channels=[4,8,8,8]",
        "--policy.flow_hidden_dim=16",
        "--policy.dim_feedforward=32",
        "--policy.n_layers=1",
        "--policy.optimizer_lr=0.003",
        "--steps=8",
        "--batch_size=4",
        "--num_workers=0",
        "--log_freq=4",
    )
    _run(cmd, out)
    return out / "run" / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="session")
def layer_dataset(tmp_path_factory, layer_recording, layer_detector) -> Path:
    """The recording with ``observation.environment_state`` from the detector and, as lerobot-rollout will
    give it, only the joints' .pos as ``observation.state`` (``densetact add-layers --rollout_state=true``)."""
    from lerobot_densetact.cli.add_layers import AddLayersConfig, LayersDatasetRef, add_layers
    from lerobot_densetact.cli.options import DatasetRef

    def build(folder: Path) -> Path:
        source = DatasetRef("local/layer_sim", layer_recording)
        output = LayersDatasetRef("local/layer_sim_layers", str(folder / "layer_sim_layers"))
        cfg = AddLayersConfig(
            source, output, detector_path=str(layer_detector), rollout_state=True, progress=False
        )
        return add_layers(cfg).root

    return built_once(tmp_path_factory, "layer_dataset", build)


@pytest.fixture(scope="session")
def layer_act(tmp_path_factory, layer_dataset) -> Path:
    """A tiny ACT after 4 lerobot-train steps on the tactile images, the joints and the layer feature."""
    return built_once(tmp_path_factory, "layer_act", lambda folder: _train_act(folder, layer_dataset))


def _train_act(out: Path, layer_dataset: Path) -> Path:
    import sys

    from lerobot_densetact.cli.options import tracking_off_flag

    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=act",
        "--dataset.repo_id=local/layer_sim_layers",
        f"--dataset.root={layer_dataset}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
        "--policy.dim_model=32",
        "--policy.n_heads=2",
        "--policy.dim_feedforward=64",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.use_vae=false",
        "--policy.chunk_size=5",
        "--policy.n_action_steps=5",
        f"--output_dir={out / 'run'}",
        "--steps=4",
        "--batch_size=2",
        "--num_workers=0",
        "--log_freq=2",
        tracking_off_flag(),
    ]
    _run(cmd, out)
    return out / "run" / "checkpoints" / "last" / "pretrained_model"
