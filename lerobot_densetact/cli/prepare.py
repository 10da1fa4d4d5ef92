"""`densetact prepare`: tactile optical flow and the train/val/test split, as a training-ready dataset.

    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth
    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth --flow_method=farneback \\
        --output.root=data/cloth_paper_flow --overwrite=true
    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth --output.push_to_hub=true
    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth --resume=true   # after a Ctrl-C

Reads a recorded dataset (lerobot-record or densetact simulate) and writes ``<repo_id>_flow`` at
``<root>_flow`` (no videos): ``observation.flow.tactile_left`` / ``observation.flow.tactile_right``
(float32 (2, 96, 128), magnitude and angle), ``observation.state``, ``action``, the tasks, plus
``meta/flow.json`` (how the flow was made), ``meta/split.json`` (the split) and ``meta/stats.json`` from
the train episodes only. Joint positions that are no number are refused, but for the leading frames of an
episode, which get its first finite value (said per episode; ``data.checks.finite_trial``). Stopped (Ctrl-C, an error), it keeps the episodes it has written, and the same
command with ``--resume=true`` computes the rest. The steps are in :mod:`lerobot_densetact.data.prepare`;
see docs/flow.md.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.cli.options import DatasetRef, HubDatasetRef, check_split_flags
from lerobot_densetact.constants import FLOW_FEATURES, FRAME_INTERVAL_FEATURES
from lerobot_densetact.data.split import DEFAULT_FRACTIONS, DEFAULT_SPLIT_SEED
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.tactile.flow import DEFAULT_FLOW_METHOD

logger = logging.getLogger(__name__)


@dataclass
class PreparedDatasetRef(HubDatasetRef):
    """The prepared dataset written, and its Hub flags."""

    # Its identifier. Default: `<dataset.repo_id>_flow`.
    repo_id: str = ""
    # Its folder. Default: `<dataset.root>_flow`, or $HF_LEROBOT_HOME/<dataset.repo_id>_flow without
    # --dataset.root.
    root: str | None = None


@dataclass
class PrepareConfig:
    # The recorded dataset to read.
    dataset: DatasetRef = field(default_factory=DatasetRef)
    # The prepared dataset to write, and whether to upload it (with a DenseTact dataset card: its flow
    # method, split, classes).
    output: PreparedDatasetRef = field(default_factory=PreparedDatasetRef)
    # Optical-flow method: farneback (the paper's, slow), farneback_half (default), farneback_quarter,
    # dis_ultrafast. See docs/flow.md.
    flow_method: str = DEFAULT_FLOW_METHOD
    # Replace an existing output dataset.
    overwrite: bool = False
    # Finish the output that a stopped prepare left: flow for the episodes it lacks, then the split and stats.
    resume: bool = False
    # Processes computing flow (default: one per CPU core; 1 computes in the main process).
    num_workers: int | None = None
    # The per-class split over episodes: `seeded` (a permutation seeded with --split_seed) or `paper` (each
    # class in episode order, cut at int(0.70 n) and int(0.85 n), as the paper's code splits; see
    # docs/flow.md), with --split_fractions.
    split_rule: str = "seeded"
    # Seed of the `seeded` split's permutation.
    split_seed: int = DEFAULT_SPLIT_SEED
    # The train, val and test fractions of each class.
    split_fractions: list[float] = field(default_factory=lambda: list(DEFAULT_FRACTIONS))
    # Parquet compression of the data files: zstd (default, smaller; benchmarks/bench_flow.py) or snappy
    # (LeRobot's).
    compression: str = "zstd"
    # Show a progress bar.
    progress: bool = True

    def __post_init__(self) -> None:
        if self.resume and self.overwrite:
            raise DenseTactError(
                "--resume=true keeps the unfinished output and --overwrite=true replaces it: give one of them."
            )
        check_split_flags(self.split_rule, self.split_fractions)


def prepare(cfg: PrepareConfig):
    """Read the recorded dataset, write the prepared one, return a :class:`PrepareResult` saying where.

    Every input is checked before anything is written; the output is never overwritten unless
    ``cfg.overwrite``, and a folder that is no dataset never."""
    import datasets
    from lerobot.datasets import LeRobotDatasetMetadata
    from tqdm.auto import tqdm

    from lerobot_densetact.data import checks
    from lerobot_densetact.data.prepare import (
        PROGRESS_PATH,
        PrepareResult,
        Progress,
        check_resumable,
        default_output,
        finish_prepared,
        nominal_interval_s,
        unfinished_message,
        write_flow_dataset,
    )
    from lerobot_densetact.data.simulated import read_manifest
    from lerobot_densetact.data.storage import check_compression
    from lerobot_densetact.tactile.flow import get_flow_method

    start = time.perf_counter()
    cfg.dataset.require()
    try:
        flow_method = get_flow_method(cfg.flow_method)
    except ValueError as err:
        raise DenseTactError(str(err)) from None
    check_compression(cfg.compression)
    source_root = checks.resolve_root(cfg.dataset.repo_id, cfg.dataset.root)
    default_repo, default_root = default_output(
        cfg.dataset.repo_id, source_root if cfg.dataset.root is not None else None
    )
    output_repo_id = cfg.output.repo_id or default_repo
    output_root = Path(cfg.output.root).expanduser() if cfg.output.root is not None else default_root
    if cfg.output.push_to_hub:
        from lerobot_densetact.data.card import check_pushable

        check_pushable(output_repo_id, "--output.push_to_hub", "--output.repo_id")

    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=source_root)
    checks.check_tactile_features(meta.features, source_root)
    tasks = checks.episode_tasks(meta)
    layers = checks.episode_layers(tasks)
    for warning in checks.label_warnings(tasks, layers, cfg.split_fractions, cfg.split_rule):
        logger.warning(warning)
    held = checks.recorded_joint_repairs(meta, source_root)
    unfinished = Progress.read(output_root) if output_root.is_dir() else None
    if cfg.resume and unfinished is None and output_root.exists():
        raise DenseTactError(
            f"--resume=true: {output_root} holds no unfinished densetact prepare (no {PROGRESS_PATH}). "
            "Choose another --output.root, or --overwrite=true to replace it."
        )
    if unfinished is not None and not cfg.resume and not cfg.overwrite:
        raise DenseTactError(unfinished_message(output_root, unfinished))
    if unfinished is not None and cfg.resume:
        check_resumable(output_root, unfinished, meta, source_root, flow_method.name)
    if unfinished is None or not cfg.resume:
        checks.make_room(output_root, cfg.overwrite, source_root=source_root)

    # LeRobot's per-episode bookkeeping shows a `datasets` progress bar of its own for every episode saved.
    datasets.disable_progress_bars()
    workers = (os.cpu_count() or 1) if cfg.num_workers is None else int(cfg.num_workers)
    with tqdm(
        total=len(tasks), desc=f"flow ({flow_method.name})", unit="episode", disable=not cfg.progress
    ) as bar:
        flow_stats, frame_sizes = write_flow_dataset(
            meta,
            source_root,
            output_repo_id,
            output_root,
            flow_method.name,
            tasks,
            workers,
            bar.update,
            resume=unfinished if cfg.resume else None,
            started=start,
            held=held,
        )
    image_features = {s: meta.features[checks.IMAGE_FEATURES[s]] for s in frame_sizes}
    rescaled_to = nominal_interval_s(meta)
    flow_meta = {
        **flow_method.to_metadata(),
        "features": dict(FLOW_FEATURES),
        # Each pair's flow magnitude times (1/fps) / its frame interval (tactile.flow.rescale_to_interval),
        # from the recording's FRAME_INTERVAL_FEATURES; null where it has none (flow per frame pair).
        "rescaled_to_interval_s": rescaled_to,
        "frame_interval_features": None if rescaled_to is None else dict(FRAME_INTERVAL_FEATURES),
        "source": {
            "repo_id": cfg.dataset.repo_id,
            "root": str(source_root.resolve()),
            # The settings of the `densetact simulate` run that recorded it; None for any other recording.
            "simulation": (read_manifest(source_root) or {}).get("run"),
            "frames": {s: ft["dtype"] for s, ft in image_features.items()},
            "frame_size": {s: [list(x) for x in sorted(v)] for s, v in frame_sizes.items()},
            "video_info": {s: ft.get("info") for s, ft in image_features.items() if ft["dtype"] == "video"},
        },
        # Episodes whose leading non-finite joint positions were held at their first finite value.
        "joints_held": {"rule": checks.JOINT_REPAIR_RULE, "episodes": {str(ep): n for ep, n in held.items()}},
        # Every run's, a stopped one's included.
        "seconds": round(
            time.perf_counter() - start + (unfinished.earlier_seconds if cfg.resume and unfinished else 0), 2
        ),
    }
    split = finish_prepared(
        output_root,
        layers,
        flow_stats,
        flow_meta,
        split_seed=cfg.split_seed,
        fractions=cfg.split_fractions,
        compression=cfg.compression,
        split_rule=cfg.split_rule,
    )
    if cfg.output.push_to_hub:
        from lerobot.datasets import LeRobotDataset

        from lerobot_densetact.data.card import push_dataset

        push_dataset(LeRobotDataset(output_repo_id, root=output_root), cfg.output.tags, cfg.output.private)
    return PrepareResult(
        held=held,
        root=output_root,
        repo_id=output_repo_id,
        num_episodes=len(tasks),
        num_frames=meta.total_frames,
        method=flow_method.name,
        split=split,
        seconds=time.perf_counter() - start,
    )


def _summary(result) -> str:
    split = result.split
    text = (
        f"Wrote {result.repo_id} at {result.root}: {result.num_episodes} episodes, {result.num_frames} frames, "
        f"flow method {result.method}, split {len(split['train'])}/{len(split['val'])}/{len(split['test'])} "
        f"train/val/test episodes (rule {split['rule']}) ({result.seconds:.1f} s)."
    )
    if result.held:
        text += (
            f" The leading joint positions of {len(result.held)} episode(s) were no number and hold their first "
            f"finite value (episodes {sorted(result.held)}; meta/flow.json, joints_held)."
        )
    return text


def main(argv: list[str] | None = None) -> int:
    return run_command("prepare", PrepareConfig, prepare, argv, _summary)
