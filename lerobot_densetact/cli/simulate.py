"""`densetact simulate`: record a labelled dataset of simulated trials through the real robot stack.

Each trial runs through the same gripper (its Dynamixel driver on the virtual bus, its DenseTact cameras on
simulated frames) and the same rub teleoperator that `lerobot-record` would use, but in lockstep: simulated
time advances exactly one frame per recorded frame, so recording is faster than real time and the same
seed gives the same dataset. The result is an ordinary LeRobotDataset, like `lerobot-record`'s.
"""

import json
import logging
import math
import multiprocessing
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from queue import Empty

from lerobot.configs.video import RGBEncoderConfig
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.utils.constants import ACTION, HF_LEROBOT_HOME, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame, combine_feature_dicts, hw_to_dataset_features
from tqdm import tqdm

from lerobot_densetact.cameras.densetact import DenseTactCameraConfig
from lerobot_densetact.cli.command import run_command
from lerobot_densetact.constants import FPS, MAX_LAYERS, VIDEO_BACKEND
from lerobot_densetact.data.checks import make_room
from lerobot_densetact.data.labels import format_task
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.robots.densetact_gripper import (
    DenseTactGripper,
    DenseTactGripperConfig,
    DenseTactSimConfig,
)
from lerobot_densetact.sim import MATERIALS
from lerobot_densetact.sim.session import trial_seed
from lerobot_densetact.teleoperators.rubbing import DenseTactRub, DenseTactRubConfig

logger = logging.getLogger(__name__)
RECORDING_CRF = 10


@dataclass
class SimulateDatasetConfig:
    repo_id: str = "local/densetact_sim"
    # Where the dataset is written; LeRobot's cache (~/.cache/huggingface/lerobot/<repo_id>) by default.
    root: Path | None = None
    video: bool = True
    # AV1 at crf 10 instead of LeRobot's 30: at crf 30 a small tactile video loses a noticeable part of its
    # optical flow (benchmarks/bench_flow.py); crf 10 keeps the error near 3 percent of the mean magnitude.
    rgb_encoder: RGBEncoderConfig = field(default_factory=lambda: RGBEncoderConfig(crf=RECORDING_CRF))
    push_to_hub: bool = False
    private: bool = False
    tags: list[str] | None = None
    image_writer_threads: int = 4
    # Replace an existing dataset at `root` instead of refusing to touch it.
    overwrite: bool = False


@dataclass
class SimulateConfig:
    dataset: SimulateDatasetConfig = field(default_factory=SimulateDatasetConfig)
    material: str = "cloth"
    layers: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    episodes_per_class: int = 8
    seed: int = 0
    # Tactile image size. The real sensor gives 1024x768; flow is always expressed at that scale.
    width: int = 1024
    height: int = 768
    fps: int = FPS
    grasp_force_threshold: float = 1.4
    # Processes, each with a simulated gripper of its own (default: one per CPU core; 2 on a 2-core
    # machine halves the time). The trials are the same whatever the number.
    num_workers: int | None = None
    teleop: DenseTactRubConfig = field(default_factory=DenseTactRubConfig)

    def __post_init__(self) -> None:
        if self.material not in MATERIALS:
            raise DenseTactError(
                f"Unknown --material={self.material!r}; the simulator has {sorted(MATERIALS)}."
            )
        if self.episodes_per_class < 1:
            raise DenseTactError(f"episodes_per_class must be at least 1, got {self.episodes_per_class}.")
        bad = [k for k in self.layers if not 0 <= k <= MAX_LAYERS]
        if bad or not self.layers:
            raise DenseTactError(
                f"layers must be a non-empty list of counts from 0 to {MAX_LAYERS}, got {self.layers}."
            )
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise DenseTactError(
                f"width, height and fps must be positive, got {self.width}x{self.height} at {self.fps}."
            )


def simulate(cfg: SimulateConfig) -> LeRobotDataset:
    root = Path(cfg.dataset.root) if cfg.dataset.root is not None else HF_LEROBOT_HOME / cfg.dataset.repo_id
    make_room(
        root, cfg.dataset.overwrite, overwrite_flag="--dataset.overwrite=true", root_flag="--dataset.root"
    )
    os.environ.setdefault(
        "SVT_LOG", "1"
    )  # the AV1 encoder's banner, twice per episode, buries the progress bar
    trials = [(k, e) for k in cfg.layers for e in range(cfg.episodes_per_class)]
    frames_per_trial = math.ceil(cfg.teleop.trial_s * cfg.fps - 1e-9)
    workers = max(1, min(cfg.num_workers or os.cpu_count() or 1, len(trials)))
    with tqdm(total=len(trials) * frames_per_trial, desc="simulating trials", unit="frame") as bar:
        if workers == 1:
            record_trials(cfg, trials, cfg.dataset.repo_id, root, bar.update)
        else:
            _record_in_parallel(cfg, trials, root, workers, bar)
    dataset = LeRobotDataset(cfg.dataset.repo_id, root=root, video_backend=VIDEO_BACKEND)
    if cfg.dataset.push_to_hub:
        dataset.push_to_hub(tags=cfg.dataset.tags, private=cfg.dataset.private)
    print(f"Recorded {dataset.num_episodes} simulated trials ({dataset.num_frames} frames) in {dataset.root}")
    return dataset


def record_trials(
    cfg: SimulateConfig,
    trials: list[tuple[int, int]],
    repo_id: str,
    root: Path,
    progress: Callable[[int], object],
    parallel_encoding: bool = True,
) -> None:
    """Record ``trials`` ((layers, episode) pairs) into a new dataset at ``root``, one episode each.

    ``parallel_encoding`` is LeRobot's: encode the two tactile videos of an episode in two processes. A
    worker of a parallel run turns it off: its processes would start as it was started, by spawning, and
    each would import torch and LeRobot anew (seconds of CPU per episode, taken from the other workers'
    simulated grippers); the workers already keep every core busy.
    """
    camera = {"width": cfg.width, "height": cfg.height, "fps": cfg.fps}
    robot = DenseTactGripper(
        DenseTactGripperConfig(
            port="sim",
            id="densetact_sim",
            tactile_left=DenseTactCameraConfig(**camera),
            tactile_right=DenseTactCameraConfig(**camera),
            grasp_force_threshold=cfg.grasp_force_threshold,
            sim=DenseTactSimConfig(material=cfg.material, layers=trials[0][0], seed=cfg.seed, lockstep=True),
        )
    )
    teleop = DenseTactRub(cfg.teleop)
    teleop.clock = robot.sim.now
    features = combine_feature_dicts(
        hw_to_dataset_features(robot.action_features, ACTION, cfg.dataset.video),
        hw_to_dataset_features(robot.observation_features, OBS_STR, cfg.dataset.video),
    )
    dataset = LeRobotDataset.create(
        repo_id,
        cfg.fps,
        root=root,
        robot_type=robot.name,
        features=features,
        use_videos=cfg.dataset.video,
        image_writer_threads=cfg.dataset.image_writer_threads,
        rgb_encoder=cfg.dataset.rgb_encoder,
        video_backend=VIDEO_BACKEND,
    )
    frames_per_trial = math.ceil(cfg.teleop.trial_s * cfg.fps - 1e-9)
    robot.connect()
    teleop.connect()
    try:
        for layers, episode in trials:
            task = format_task(cfg.material, layers)
            robot.sim.new_trial(cfg.material, layers, trial_seed(cfg.seed, cfg.material, layers, episode))
            teleop.start_trial()
            for _ in range(frames_per_trial):
                observation = robot.get_observation()
                action = teleop.get_action()
                robot.send_action(action)
                dataset.add_frame(
                    {
                        **build_dataset_frame(dataset.features, observation, prefix=OBS_STR),
                        **build_dataset_frame(dataset.features, action, prefix=ACTION),
                        "task": task,
                    }
                )
                robot.sim.advance(1.0 / cfg.fps)
                progress(1)
            dataset.save_episode(parallel_encoding=parallel_encoding)
    finally:
        dataset.finalize()
        if robot.is_connected:
            robot.disconnect()
        teleop.disconnect()


def _worker(cfg: SimulateConfig, trials, repo_id: str, root: Path, queue, index: int) -> None:
    try:
        record_trials(cfg, trials, repo_id, root, queue.put, parallel_encoding=False)
        queue.put(("done", index))
    except BaseException as e:  # the parent re-raises it once the saved episodes are merged
        queue.put(("error", index, f"{type(e).__name__}: {e}"))


def _saved_episodes(root: Path) -> int:
    """Episodes a worker saved, read from its metadata only (opening the dataset would ask the Hub for
    whatever an interrupted worker did not write)."""
    info = root / "meta" / "info.json"
    return json.loads(info.read_text()).get("total_episodes", 0) if info.exists() else 0


def _record_in_parallel(cfg: SimulateConfig, trials, root: Path, workers: int, bar: tqdm) -> None:
    """One simulated gripper per process, each on its share of the trials, merged into one dataset.

    Each trial's seed depends on the trial alone, so the episodes are the same whatever the number of
    workers; only their order in the dataset follows it (worker by worker)."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    parts = [
        (f"{cfg.dataset.repo_id}_part{i}", root.with_name(f".{root.name}.part{i}")) for i in range(workers)
    ]
    for _, part in parts:
        shutil.rmtree(part, ignore_errors=True)
    procs = [
        ctx.Process(target=_worker, args=(cfg, trials[i::workers], repo_id, part, queue, i))
        for i, (repo_id, part) in enumerate(parts)
    ]
    for proc in procs:
        proc.start()
    errors, running, exited = [], set(range(workers)), set()
    while running:
        try:
            message = queue.get(timeout=1.0)
        except Empty:
            # A worker's last message is in the queue before it exits; one that is still running a full
            # silent second after its exit was seen died without a word (killed, crashed): its share ends.
            for i in running & exited:
                running.discard(i)
                errors.append(f"worker {i} exited with code {procs[i].exitcode} without a report")
            exited = {i for i in running if procs[i].exitcode is not None}
            continue
        if isinstance(message, tuple) and message[0] in ("done", "error"):
            running.discard(message[1])
            if message[0] == "error":
                errors.append(message[2])
        else:
            bar.update(message)
    for proc in procs:
        proc.join()
    saved = [(r, p) for r, p in parts if _saved_episodes(p)]
    try:
        if saved:
            aggregate_datasets(
                [r for r, _ in saved], cfg.dataset.repo_id, roots=[p for _, p in saved], aggr_root=root
            )
    finally:
        for _, part in parts:
            shutil.rmtree(part, ignore_errors=True)
    if errors:
        raise RuntimeError(
            f"Simulating failed ({'; '.join(errors)}). The episodes saved before are in {root}."
        )


def main(argv: list[str] | None = None) -> int:
    return run_command("simulate", SimulateConfig, simulate, argv, log_level=logging.WARNING)
