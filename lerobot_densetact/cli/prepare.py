"""`densetact prepare`: tactile optical flow and the train/val/test split, as a training-ready dataset.

    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth
    densetact prepare --dataset.repo_id=me/cloth --dataset.root=data/cloth --method=farneback \\
        --output.root=data/cloth_paper_flow --overwrite=true

Reads a recorded dataset (lerobot-record or densetact simulate) and writes ``<repo_id>_flow`` at
``<root>_flow`` (no videos): ``observation.flow.tactile_left`` / ``observation.flow.tactile_right``
(float32 (2, 96, 128), magnitude and angle), ``observation.state``, ``action``, the tasks, plus
``meta/flow.json`` (how the flow was made), ``meta/split.json`` (the split) and ``meta/stats.json`` from
the train episodes only. See docs/flow.md.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field

import draccus

from lerobot_densetact.data.split import DEFAULT_SPLIT_SEED
from lerobot_densetact.tactile.flow import DEFAULT_FLOW_METHOD, FLOW_METHODS


@dataclass
class DatasetRef:
    """A local LeRobot dataset, named as lerobot-train names it (``--dataset.repo_id``, ``--dataset.root``)."""

    # Dataset identifier, e.g. `me/cloth`.
    repo_id: str = ""
    # Local folder of the dataset (holding meta/info.json). Default: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None


@dataclass
class PrepareConfig:
    # The recorded dataset to read.
    dataset: DatasetRef = field(default_factory=DatasetRef)
    # Where to write the prepared dataset. Default: repo_id `<dataset.repo_id>_flow`, root
    # `<dataset.root>_flow`.
    output: DatasetRef = field(default_factory=DatasetRef)
    # Optical-flow method: farneback (the paper's, slow), farneback_half (default), farneback_quarter,
    # dis_ultrafast. See docs/flow.md.
    method: str = DEFAULT_FLOW_METHOD
    # Replace an existing output dataset.
    overwrite: bool = False
    # Processes computing flow (default: all CPU cores; 1 computes in the main process).
    num_workers: int | None = None
    # Seed of the per-class stratified 70/15/15 train/val/test split over episodes.
    split_seed: int = DEFAULT_SPLIT_SEED
    # Parquet compression of the data files: zstd (default, about 18 percent smaller) or snappy (LeRobot's).
    compression: str = "zstd"
    # Show a progress bar.
    progress: bool = True


def run(cfg: PrepareConfig):
    from lerobot_densetact.data.prepare import prepare_dataset

    if not cfg.dataset.repo_id:
        raise SystemExit("densetact prepare: --dataset.repo_id is required (and usually --dataset.root).")
    return prepare_dataset(
        cfg.dataset.repo_id,
        cfg.dataset.root,
        output_repo_id=cfg.output.repo_id or None,
        output_root=cfg.output.root,
        method=cfg.method,
        overwrite=cfg.overwrite,
        num_workers=cfg.num_workers,
        split_seed=cfg.split_seed,
        compression=cfg.compression,
        progress=cfg.progress,
    )


def main(argv: list[str] | None = None) -> None:
    from lerobot_densetact.data.prepare import PrepareError

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = draccus.parse(config_class=PrepareConfig, args=sys.argv[1:] if argv is None else argv)
    if cfg.method not in FLOW_METHODS:
        raise SystemExit(
            f"densetact prepare: unknown --method={cfg.method!r}; allowed: {', '.join(FLOW_METHODS)}."
        )
    try:
        result = run(cfg)
    except PrepareError as err:
        raise SystemExit(f"densetact prepare: {err}") from None
    split = result.split
    print(
        f"Wrote {result.repo_id} at {result.root}: {result.num_episodes} episodes, {result.num_frames} frames, "
        f"flow method {result.method}, split {len(split['train'])}/{len(split['val'])}/{len(split['test'])} "
        f"train/val/test episodes ({result.seconds:.1f} s)."
    )


if __name__ == "__main__":
    main()
