"""`densetact simulate`: record a labelled dataset of simulated trials through the real robot stack.

Each trial runs through the same gripper (its Dynamixel driver on the virtual bus, its DenseTact cameras on
simulated frames) and the same rub teleoperator that `lerobot-record` would use, but in lockstep: simulated
time advances exactly one frame per recorded frame, so recording is faster than real time and the same
seed gives the same dataset. The result is an ordinary LeRobotDataset, like `lerobot-record`'s.
"""

import logging
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
from lerobot.configs.video import RGBEncoderConfig
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame, combine_feature_dicts, hw_to_dataset_features
from tqdm import tqdm

from lerobot_densetact.cameras.densetact import DenseTactCameraConfig
from lerobot_densetact.constants import FPS
from lerobot_densetact.data.labels import MAX_LAYERS, format_task
from lerobot_densetact.robots.densetact_gripper import (
    DenseTactGripper,
    DenseTactGripperConfig,
    DenseTactSimConfig,
)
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
    # optical flow (benchmarks/bench_flow.py); crf 10 keeps the error near 3% of the mean magnitude.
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
    teleop: DenseTactRubConfig = field(default_factory=DenseTactRubConfig)

    def __post_init__(self) -> None:
        if self.episodes_per_class < 1:
            raise ValueError(f"episodes_per_class must be at least 1, got {self.episodes_per_class}.")
        bad = [k for k in self.layers if not 0 <= k <= MAX_LAYERS]
        if bad or not self.layers:
            raise ValueError(
                f"layers must be a non-empty list of counts from 0 to {MAX_LAYERS}, got {self.layers}."
            )
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise ValueError(
                f"width, height and fps must be positive, got {self.width}x{self.height} at {self.fps}."
            )


def trial_seed(seed: int, material: str, layers: int, episode: int) -> int:
    """A seed per trial, so that each trial draws its own friction, placement and lighting."""
    entropy = [seed, layers, episode, sum(ord(c) for c in material)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def simulate(cfg: SimulateConfig) -> LeRobotDataset:
    root = Path(cfg.dataset.root) if cfg.dataset.root is not None else None
    if root is not None and root.exists():
        if not cfg.dataset.overwrite:
            raise FileExistsError(
                f"{root} already exists. Choose another --dataset.root, or pass --dataset.overwrite=true to replace it."
            )
        shutil.rmtree(root)
    camera = DenseTactCameraConfig(width=cfg.width, height=cfg.height, fps=cfg.fps)
    robot = DenseTactGripper(
        DenseTactGripperConfig(
            port="sim",
            id="densetact_sim",
            tactile_left=camera,
            tactile_right=DenseTactCameraConfig(width=cfg.width, height=cfg.height, fps=cfg.fps),
            grasp_force_threshold=cfg.grasp_force_threshold,
            sim=DenseTactSimConfig(material=cfg.material, layers=cfg.layers[0], seed=cfg.seed, lockstep=True),
        )
    )
    teleop = DenseTactRub(cfg.teleop)
    teleop.clock = robot.sim.now
    features = combine_feature_dicts(
        hw_to_dataset_features(robot.action_features, ACTION, cfg.dataset.video),
        hw_to_dataset_features(robot.observation_features, OBS_STR, cfg.dataset.video),
    )
    dataset = LeRobotDataset.create(
        cfg.dataset.repo_id,
        cfg.fps,
        root=root,
        robot_type=robot.name,
        features=features,
        use_videos=cfg.dataset.video,
        image_writer_threads=cfg.dataset.image_writer_threads,
        rgb_encoder=cfg.dataset.rgb_encoder,
    )
    frames_per_trial = math.ceil(cfg.teleop.trial_s * cfg.fps - 1e-9)
    trials = [(k, e) for k in cfg.layers for e in range(cfg.episodes_per_class)]
    robot.connect()
    teleop.connect()
    try:
        with tqdm(total=len(trials) * frames_per_trial, desc="simulating trials", unit="frame") as bar:
            for layers, episode in trials:
                task = format_task(cfg.material, layers)
                bar.set_postfix_str(f"{task}, episode {episode + 1}/{cfg.episodes_per_class}")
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
                    bar.update()
                dataset.save_episode()
    finally:
        dataset.finalize()
        if robot.is_connected:
            robot.disconnect()
        teleop.disconnect()
    if cfg.dataset.push_to_hub:
        dataset.push_to_hub(tags=cfg.dataset.tags, private=cfg.dataset.private)
    print(f"Recorded {dataset.num_episodes} simulated trials ({dataset.num_frames} frames) in {dataset.root}")
    return dataset


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    simulate(draccus.parse(config_class=SimulateConfig, args=argv))
