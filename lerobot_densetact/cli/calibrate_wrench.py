"""`densetact calibrate-wrench`: fit the calibrated sensor's image-to-wrench estimator.

    densetact calibrate-wrench --backbone=resnet18 --output_path=outputs/wrench/resnet18.safetensors
    densetact calibrate-wrench --source=dataset --dataset.repo_id=me/ft_cal --dataset.root=data/ft_cal \\
        --reference_log=data/ft_cal_nano17.csv --backbone=mobilenet_v3_small --epochs=20
    densetact calibrate-wrench --convert=force_sensor_1.pth --output_path=wrench.safetensors

Pairs tactile frames with reference wrenches, from the simulator (``--source=sim``: simulated trials, each
frame with the simulator's true wrench) or from a recorded LeRobotDataset and a reference force/torque
sensor's log paired by timestamp (``--source=dataset``; the log's format is in docs/wrench.md). Whole
episodes are held out; the command reports the held-out RMSE per axis (and as a fraction of the axis'
range) and saves a checkpoint that ``--robot.tactile_left.wrench_checkpoint`` loads, with the report beside
it (``<output_path>.json``). ``--convert`` turns the lab's ``force_sensor_N.pth`` into such a checkpoint.

The backbones start from random weights (no pretrained weights are downloaded). Their cost and accuracy
are in benchmarks/results/wrench.md.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.cli.options import DatasetRef
from lerobot_densetact.constants import TACTILE_LEFT, TACTILE_SENSORS, WRENCH_AXES
from lerobot_densetact.errors import DenseTactError

logger = logging.getLogger(__name__)


@dataclass
class SimPairs:
    """Simulated trials whose frames are paired with the simulator's true wrench."""

    # How many trials (each about 25 s at 10 Hz: 255 frames); layers cycle 0, 1, 2, 3.
    trials: int = 8
    # cloth or paper (see lerobot_densetact.sim.materials).
    material: str = "cloth"
    # Rendered frame width (px; the crop is resized to the network's input).
    width: int = 512
    # Rendered frame height (px).
    height: int = 384
    # Seed of the first trial; trial i uses seed + i.
    seed: int = 0


@dataclass
class CalibrateWrenchConfig:
    # Where the pairs come from: sim or dataset. Default: dataset when --dataset.repo_id is given, else sim.
    source: str | None = None
    # The simulated trials (--source=sim).
    sim: SimPairs = field(default_factory=SimPairs)
    # A recorded LeRobotDataset (--source=dataset).
    dataset: DatasetRef = field(default_factory=DatasetRef)
    # The reference F/T sensor's log (CSV or NPZ) for --source=dataset; its format is in docs/wrench.md.
    reference_log: str | None = None
    # Added to each frame's timestamp before reading the log (a constant clock offset or sensor latency, s).
    log_offset_s: float = 0.0
    # A frame pairs with the log only if a log sample lies within this many seconds of it.
    max_gap_s: float = 0.05
    # The sensor whose frames are calibrated: tactile_left (the paper's calibrated one) or tactile_right.
    sensor: str = TACTILE_LEFT
    # The network's backbone: densenet161 (the paper's), resnet18, mobilenet_v3_large, mobilenet_v3_small,
    # tiny_cnn.
    backbone: str = "resnet18"
    # Side of the network's input (px); default: the backbone's (640 for densenet161, 224, 96 for tiny_cnn).
    input_size: int | None = None
    # The sensor's field of view [cx, cy, radius] in px of a 1024x768 frame; default: the centred circle of
    # radius 314 px. It is saved in the checkpoint: the estimator crops every frame the same way.
    fov: list[float] | None = None
    # Training epochs.
    epochs: int = 10
    # Frames a training batch holds.
    batch_size: int = 32
    # Adam's learning rate.
    lr: float = 1e-3
    # The fraction of episodes held out to measure the error.
    val_fraction: float = 0.25
    # Seed of the held-out episodes' choice, the network's initial weights and the batches' order.
    seed: int = 0
    # The calibrated ranges the outputs map onto: data (the training references' span, widened a tenth each side) or paper.
    ranges: str = "data"
    # The checkpoint to write (.safetensors, or .pt for torch.save; both load with weights_only).
    output_path: str = "outputs/wrench/wrench.safetensors"
    # Replace an existing checkpoint at --output_path.
    overwrite: bool = False
    # Convert this checkpoint (e.g. the lab's force_sensor_N.pth) to --output_path instead of training.
    convert: str | None = None
    # With --convert: unpickle a file that holds Python objects (runs code from it; only a file you trust).
    trust_pickle: bool = False
    # torch threads (default: torch's choice).
    num_threads: int | None = None
    # Show progress bars.
    progress: bool = True


@dataclass
class CalibrateWrenchResult:
    checkpoint: Path
    report: dict
    report_path: Path | None


def calibrate_wrench(cfg: CalibrateWrenchConfig) -> CalibrateWrenchResult:
    """Pair frames with reference wrenches, fit, report the held-out error, save; or ``--convert``."""
    import torch

    from lerobot_densetact.tactile.wrench import (
        Cropper,
        WrenchEstimator,
        WrenchEstimatorConfig,
        fit_wrench_estimator,
        get_backbone,
    )

    output = Path(cfg.output_path).expanduser()
    if output.exists() and not cfg.overwrite:
        raise DenseTactError(
            f"{output} exists: pass --overwrite=true to replace it, or another --output_path."
        )
    if cfg.num_threads is not None:
        torch.set_num_threads(int(cfg.num_threads))
    if cfg.convert is not None:
        estimator = WrenchEstimator.from_checkpoint(cfg.convert, trust_pickle=cfg.trust_pickle)
        estimator.save(output)
        WrenchEstimator.from_checkpoint(output)  # what was written loads as it will be loaded
        report = {
            "converted_from": str(cfg.convert),
            "backbone": estimator.config.backbone,
            "head": estimator.config.head,
        }
        return CalibrateWrenchResult(output, report, None)

    spec = get_backbone(cfg.backbone)
    if cfg.sensor not in TACTILE_SENSORS:
        raise DenseTactError(f"--sensor must be one of {list(TACTILE_SENSORS)}, got {cfg.sensor!r}.")
    source = cfg.source or ("dataset" if cfg.dataset.repo_id else "sim")
    input_size = int(cfg.input_size or spec.input_size)
    if input_size < 16:
        raise DenseTactError(f"--input_size must be at least 16 px, got {input_size}.")
    if cfg.fov is not None and (len(cfg.fov) != 3 or not cfg.fov[2] > 0):
        raise DenseTactError(f"--fov must be [cx, cy, radius] in px of a 1024x768 frame, got {cfg.fov}.")
    fov = None if cfg.fov is None else tuple(float(v) for v in cfg.fov)
    est_config = WrenchEstimatorConfig(input_size=input_size, backbone=spec.name, fov=fov)
    crop = Cropper(est_config)  # the estimator's input: every frame is cropped once, before the fit
    start = time.perf_counter()
    if source == "sim":
        crops, wrenches, episodes = sim_pairs(cfg.sim, cfg.sensor, crop, cfg.progress)
        where = {"source": "sim", **vars(cfg.sim)}
    elif source == "dataset":
        crops, wrenches, episodes, where = dataset_pairs(cfg, crop)
    else:
        raise DenseTactError(f"--source must be sim or dataset, got {cfg.source!r}.")
    logger.info(
        "%d paired frames of %d episodes (%.1f s)",
        len(crops),
        len(np.unique(episodes)),
        time.perf_counter() - start,
    )
    fit = fit_wrench_estimator(
        crops,
        wrenches,
        episodes,
        est_config,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        val_fraction=cfg.val_fraction,
        seed=cfg.seed,
        ranges=cfg.ranges,
        progress=cfg.progress,
    )
    fit.estimator.save(output)
    report = {"checkpoint": str(output), "pairs": where, "sensor": cfg.sensor, **fit.to_dict()}
    report_path = output.with_name(output.name + ".json")
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    return CalibrateWrenchResult(output, report, report_path)


def sim_pairs(sim: SimPairs, sensor: str, crop, progress: bool = True):
    """(crops (N, S, S, 3) uint8, true wrenches (N, 6), episode (N,)) of ``sim.trials`` simulated trials."""
    from tqdm.auto import tqdm

    from lerobot_densetact.sim.trial import simulate_trial

    if sim.trials < 2:
        raise DenseTactError(f"--sim.trials must be at least 2 (one is held out), got {sim.trials}.")
    side = "left" if sensor == TACTILE_LEFT else "right"
    crops, wrenches, episodes = [], [], []
    for i in tqdm(range(sim.trials), desc="simulate", unit="trial", disable=not progress):
        try:
            trial = simulate_trial(sim.material, i % 4, sim.seed + i, width=sim.width, height=sim.height)
        except ValueError as e:
            raise DenseTactError(f"--sim: {e}") from None
        images = trial.image_left if side == "left" else trial.image_right
        crops.append(np.stack([crop(im) for im in images]))
        wrenches.append(trial.wrench_left if side == "left" else trial.wrench_right)
        episodes.append(np.full(len(images), i))
    return np.concatenate(crops), np.concatenate(wrenches), np.concatenate(episodes)


def dataset_pairs(cfg: CalibrateWrenchConfig, crop):
    """Frames of a recorded dataset paired by timestamp with the reference log: crops, wrenches, episodes
    and where they came from (with the counts of paired and unpaired frames)."""
    import pyarrow.dataset as pa_ds
    from lerobot.datasets import LeRobotDatasetMetadata
    from tqdm.auto import tqdm

    from lerobot_densetact.data import checks
    from lerobot_densetact.data.frames import FrameSource
    from lerobot_densetact.tactile.wrench import pair_by_timestamp, read_reference_log

    if not cfg.dataset.repo_id:
        raise DenseTactError("--source=dataset needs --dataset.repo_id (and usually --dataset.root).")
    if cfg.reference_log is None:
        raise DenseTactError(
            "--source=dataset needs --reference_log=<log.csv|.npz>: the reference F/T sensor's log "
            "(episode_index,timestamp,fx,fy,fz,tx,ty,tz; see docs/wrench.md)."
        )
    root = checks.resolve_root(cfg.dataset.repo_id, cfg.dataset.root)
    checks.require_finalised(root)
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=root)
    key = checks.IMAGE_FEATURES[cfg.sensor]
    if key not in meta.features:
        raise DenseTactError(
            f"{root} has no {key}: record the DenseTact gripper's {cfg.sensor} camera (or pass --sensor)."
        )
    log_episode, log_t, log_wrench = read_reference_log(cfg.reference_log)
    table = pa_ds.dataset(str(root / "data"), format="parquet").to_table(
        columns=["episode_index", "frame_index", "timestamp"]
    )
    all_ep = table.column("episode_index").to_numpy()
    all_frame = table.column("frame_index").to_numpy()
    all_t = table.column("timestamp").to_numpy().astype(np.float64)
    crops, wrenches, episodes = [], [], []
    unpaired = 0
    for row in tqdm(list(meta.episodes), desc="pair frames", unit="episode", disable=not cfg.progress):
        ep, length = int(row["episode_index"]), int(row["length"])
        sel = np.flatnonzero(all_ep == ep)
        sel = sel[np.argsort(all_frame[sel])]
        wrench, paired = pair_by_timestamp(
            np.full(len(sel), ep), all_t[sel], log_episode, log_t, log_wrench, cfg.max_gap_s, cfg.log_offset_s
        )
        unpaired += int((~paired).sum())
        if not paired.any():
            continue
        if meta.features[key]["dtype"] == "video":
            source = FrameSource(
                "video",
                str(root / meta.get_video_file_path(ep, key)),
                float(row[f"videos/{key}/from_timestamp"]),
            )
        else:
            source = FrameSource("image", str(root / meta.get_data_file_path(ep)), key=key)
        for i, frame in enumerate(source.frames(ep, length, int(meta.fps))):
            if i < len(paired) and paired[i]:
                crops.append(crop(frame))
                wrenches.append(wrench[i])
                episodes.append(ep)
    if not crops:
        eps = sorted(set(np.unique(log_episode).tolist()))[:8]
        raise DenseTactError(
            f"No frame of {root} pairs with {cfg.reference_log} (log episodes {eps}, max gap {cfg.max_gap_s} s): "
            "its episode_index must be the dataset's and its timestamp seconds since the episode's first "
            "frame; a constant clock offset is --log_offset_s."
        )
    if unpaired:
        logger.warning("%d frames had no log sample within %g s and were left out.", unpaired, cfg.max_gap_s)
    where = {
        "source": "dataset",
        "repo_id": cfg.dataset.repo_id,
        "root": str(root),
        "reference_log": str(cfg.reference_log),
        "paired_frames": len(crops),
        "unpaired_frames": unpaired,
    }
    return np.stack(crops), np.asarray(wrenches), np.asarray(episodes), where


def format_report(report: dict) -> str:
    if "converted_from" in report:
        return ""
    lines = [
        f"held-out error ({report['val_frames']} frames of episodes {report['val_episodes']}; "
        f"trained on {report['train_frames']}):",
        f"  {'axis':<4} {'RMSE':>10} {'of range':>9} {'mean-RMSE':>10}",
    ]
    units = dict(zip(WRENCH_AXES, ("N", "N", "N", "N m", "N m", "N m"), strict=True))
    for e in report["held_out"]:
        frac = "-" if e["fraction_of_range"] is None else f"{100 * e['fraction_of_range']:.1f}%"
        lines.append(
            f"  {e['axis']:<4} {e['rmse']:>8.4g} {units[e['axis']]:<3}{frac:>7} {e['mean_rmse']:>9.4g}"
        )
    return "\n".join(lines)


def _summary(result: CalibrateWrenchResult) -> str:
    if "converted_from" in result.report:
        return f"Converted {result.report['converted_from']} to {result.checkpoint} ({result.report['backbone']})."
    return (
        f"{format_report(result.report)}\nWrote {result.checkpoint} ({result.report['backbone']} at "
        f"{result.report['input_size']} px) and {result.report_path}; use it with "
        f"--robot.tactile_left.wrench_checkpoint={result.checkpoint}"
    )


def main(argv: list[str] | None = None) -> int:
    return run_command("calibrate-wrench", CalibrateWrenchConfig, calibrate_wrench, argv, _summary)
