"""`densetact evaluate`: test accuracy of a trained layer classifier, with figures and a baseline.

    densetact evaluate --policy.path=outputs/train/.../checkpoints/last/pretrained_model \\
        --dataset.repo_id=me/cloth_flow --dataset.root=data/cloth_flow

On the ``test`` split of ``meta/split.json``: one prediction per episode (the window from frame 0, or
``--windows=all`` to average windows), accuracy, per-class accuracy, confusion matrix and t-SNE PNGs, a
static-grasp kNN baseline, ``results.json``; the checkpoint gets ``test_results.json`` and an updated model
card. See docs/classifier.md and :mod:`lerobot_densetact.evaluate`.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field

import draccus

from lerobot_densetact.cli.prepare import DatasetRef


@dataclass
class PolicyRef:
    # Folder of a trained checkpoint (`.../checkpoints/<step>/pretrained_model`).
    path: str = ""


@dataclass
class EvaluateConfig:
    policy: PolicyRef = field(default_factory=PolicyRef)
    # The prepared dataset (from `densetact prepare`, holding meta/split.json), e.g. `me/cloth_flow`.
    dataset: DatasetRef = field(default_factory=DatasetRef)
    # Output folder; default outputs/evaluate/<dataset name>.
    output_dir: str | None = None
    # Which split of meta/split.json to evaluate on.
    split: str = "test"
    # `first`: the window from frame 0 of each episode; `all`: average of windows every n_frames/2 frames.
    windows: str = "first"
    batch_size: int = 4
    # Neighbours of the static-grasp kNN baseline, and the frames before the rub it averages.
    knn_k: int = 5
    grasp_frames: int = 5
    tsne: bool = True
    # Write test_results.json and the updated model card (README.md) beside the checkpoint.
    update_checkpoint: bool = True
    device: str = "cpu"


def run(cfg: EvaluateConfig) -> dict:
    from lerobot_densetact.evaluate import EvaluationOptions, evaluate

    if not cfg.policy.path:
        raise ValueError("Give the checkpoint with --policy.path=<.../pretrained_model>.")
    if not cfg.dataset.repo_id:
        raise ValueError("Give the prepared dataset with --dataset.repo_id=... (and --dataset.root=...).")
    options = EvaluationOptions(
        split=cfg.split,
        windows=cfg.windows,
        batch_size=cfg.batch_size,
        knn_k=cfg.knn_k,
        grasp_frames=cfg.grasp_frames,
        tsne=cfg.tsne,
        update_checkpoint=cfg.update_checkpoint,
    )
    return evaluate(
        cfg.policy.path, cfg.dataset.repo_id, cfg.dataset.root, cfg.output_dir, options, cfg.device
    )


def main(argv: list[str] | None = None) -> int:
    """Run the evaluation; bad inputs print one clear line and exit with status 2."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cfg = draccus.parse(config_class=EvaluateConfig, args=argv)
    try:
        results = run(cfg)
    except ValueError as err:  # bad inputs: one clear line, no traceback
        print(f"densetact evaluate: error: {err}", file=sys.stderr)
        raise SystemExit(2) from err
    line = (
        f"Test accuracy {results['accuracy']:.4f} ({results['n_correct']}/{results['n_episodes']} episodes)"
    )
    if "baseline" in results:
        line += f"; static-grasp kNN baseline {results['baseline']['accuracy']:.4f}"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
