"""`densetact evaluate`: test accuracy of a trained layer classifier, with figures and a baseline.

    densetact evaluate --policy.path=outputs/train/.../checkpoints/last/pretrained_model \\
        --dataset.repo_id=me/cloth_flow --dataset.root=data/cloth_flow

On the ``test`` split of ``meta/split.json``: one prediction per episode (the window that ends at its last
frame, as the streaming detector holds it when the trial ends; ``--windows=first`` for the window from
frame 0, ``--windows=all`` to average windows), accuracy, per-class accuracy, confusion matrix and t-SNE
PNGs, a static-grasp kNN baseline and the pre-contact confound probe, which warns when the recording order
may be what the model measures (:mod:`lerobot_densetact.eval.baseline`), ``results.json``; the checkpoint
gets ``test_results.json`` and an updated model card, which ``--push_to_hub=true
--repo_id=me/layer_classifier`` uploads with the checkpoint. See docs/classifier.md.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.cli.prepare import DatasetRef
from lerobot_densetact.errors import DenseTactError

logger = logging.getLogger(__name__)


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
    # `last`: the window ending at each episode's last frame (the streaming detector's at the trial's end);
    # `first`: the window from frame 0; `all`: the average of windows every n_frames/2 frames.
    windows: str = "last"
    batch_size: int = 4
    # Neighbours of the static-grasp kNN baseline, and the frames before the rub it averages.
    knn_k: int = 5
    grasp_frames: int = 5
    tsne: bool = True
    # Write test_results.json, the updated model card (README.md) and the streaming detector's settling
    # threshold, calibrated on the val split (detector.json), beside the checkpoint.
    update_checkpoint: bool = True
    device: str = "cpu"
    # Then upload the evaluated checkpoint to the Hub model repo `--repo_id`, with the plugin's model card
    # (training data and its revision, test accuracy with its interval). On LeRobot 0.7,
    # `lerobot-train --policy.push_to_hub=true` uploads LeRobot's generic card, before any evaluation.
    push_to_hub: bool = False
    repo_id: str | None = None
    private: bool = False

    def __post_init__(self) -> None:
        if not self.push_to_hub:
            return
        if not self.update_checkpoint:
            raise DenseTactError(
                "--push_to_hub=true uploads the checkpoint with its test results, which "
                "--update_checkpoint=false keeps from being written: drop one of them."
            )
        if not self.repo_id:
            raise DenseTactError("--push_to_hub=true needs --repo_id=<your Hub user or organisation>/<name>.")
        from lerobot_densetact.data.card import check_pushable

        check_pushable(self.repo_id, "--push_to_hub", "--repo_id")


def evaluate(cfg: EvaluateConfig) -> dict:
    """Predict every episode of ``cfg.split``, score the classifier and the baseline, write the figures and
    ``results.json`` into the output folder; returns the results."""
    import numpy as np
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.utils.constants import HF_LEROBOT_HOME, OBS_STATE
    from tqdm import tqdm

    from lerobot_densetact.constants import NUM_CLASSES
    from lerobot_densetact.data.checks import dataset_fingerprint, require_finalised
    from lerobot_densetact.data.labels import parse_task
    from lerobot_densetact.data.reader import EpisodeReader
    from lerobot_densetact.data.split import load_split
    from lerobot_densetact.eval.baseline import (
        confound_probe,
        pre_contact_features,
        static_grasp_baseline,
        static_grasp_features,
    )
    from lerobot_densetact.eval.checkpoint import write_results_beside_checkpoint
    from lerobot_densetact.eval.metrics import metrics
    from lerobot_densetact.eval.plots import plot_confusion, plot_tsne
    from lerobot_densetact.eval.predict import WINDOWS, predict_episode
    from lerobot_densetact.policies.layer_classifier.pretrained import load_policy

    if not cfg.policy.path:
        raise DenseTactError("Give the checkpoint with --policy.path=<.../pretrained_model>.")
    if not cfg.dataset.repo_id:
        raise DenseTactError("Give the prepared dataset with --dataset.repo_id=... (and --dataset.root=...).")
    if cfg.windows not in WINDOWS:
        raise DenseTactError(f"--windows must be one of {list(WINDOWS)}, got {cfg.windows!r}.")
    # Before LeRobot reads it: it would take an unfinalised dataset for one to download from the Hub.
    require_finalised(
        cfg.dataset.root if cfg.dataset.root is not None else HF_LEROBOT_HOME / cfg.dataset.repo_id
    )
    policy, pre = load_policy(cfg.policy.path, device=cfg.device)
    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root)
    policy.check_dataset(meta)
    model_cfg = policy.config
    root = Path(meta.root)
    split = load_split(root)
    if cfg.split not in split:
        raise DenseTactError(f"{root}/meta/split.json has no {cfg.split!r} split (it has {sorted(split)}).")
    episodes = sorted(int(e) for e in split[cfg.split])
    train_eps = sorted(int(e) for e in split.get("train", []))
    fingerprint = dataset_fingerprint(root)
    if model_cfg.dataset_fingerprint:
        trained_here = model_cfg.dataset_fingerprint == fingerprint
    else:  # a checkpoint from before fingerprints: the repo id is all it says
        trained_here = model_cfg.dataset_repo_id == cfg.dataset.repo_id
    overlap = sorted(set(model_cfg.train_episodes or []) & set(episodes)) if trained_here else []
    if overlap:
        raise DenseTactError(
            f"Episodes {overlap[:10]} of the {cfg.split!r} split of {cfg.dataset.repo_id!r} (fingerprint "
            f"{fingerprint}) were used to train this model: evaluate on that dataset's held-out split "
            f"(--split=test after `densetact prepare` made it), or on another dataset."
        )
    out_dir = (
        Path(cfg.output_dir)
        if cfg.output_dir
        else Path("outputs/evaluate") / cfg.dataset.repo_id.split("/")[-1]
    )
    out_dir.mkdir(parents=True, exist_ok=True)

    names = list((meta.features.get(OBS_STATE) or {}).get("names") or [])
    model_keys = [k for k in (model_cfg.input_features or {}) if k in meta.features]
    has_state = OBS_STATE in meta.features and bool(names)
    reader = EpisodeReader(root, sorted(set(model_keys) | ({OBS_STATE} if has_state else set())))
    tasks = {int(i): t for i, t in zip(meta.episodes["episode_index"], meta.episodes["tasks"], strict=True)}

    def task_of(ep: int) -> str:
        return tasks[ep][0] if isinstance(tasks[ep], list) else tasks[ep]

    state_columns = policy.state_columns(meta)

    def model_inputs(arrays: dict) -> dict:
        """The episode as the model reads it: its state entries by the names it was trained on."""
        inputs = {k: arrays[k] for k in model_keys}
        if state_columns is not None:
            inputs[OBS_STATE] = inputs[OBS_STATE][:, state_columns]
        return inputs

    labels, preds, probs_all, latents, test_grasp, test_early = [], [], [], [], [], []
    for ep in tqdm(episodes, desc=f"Evaluating {cfg.split} episodes", unit="episode"):
        arrays = reader.episode(ep)
        probs, latent = predict_episode(
            policy, pre, model_inputs(arrays), task_of(ep), cfg.windows, cfg.batch_size
        )
        labels.append(parse_task(task_of(ep)).layers)
        preds.append(int(probs.argmax()))
        probs_all.append(probs.tolist())
        latents.append(latent.numpy())
        if has_state:
            test_grasp.append(static_grasp_features(arrays[OBS_STATE], names, cfg.grasp_frames))
            test_early.append(pre_contact_features(arrays[OBS_STATE], names, cfg.grasp_frames))

    labels_np, preds_np = np.asarray(labels), np.asarray(preds)
    results = {
        "dataset": cfg.dataset.repo_id,
        "dataset_root": str(root),
        "dataset_fingerprint": fingerprint,
        "trained_on": {"dataset": model_cfg.dataset_repo_id, "fingerprint": model_cfg.dataset_fingerprint},
        "policy_path": str(cfg.policy.path),
        "split": cfg.split,
        "windows": cfg.windows,
        "window": {"n_frames": model_cfg.n_frames, "frame_stride": model_cfg.frame_stride},
        "episodes": episodes,
        "labels": labels,
        "predictions": preds,
        "probabilities": probs_all,
        **metrics(labels_np, preds_np, np.asarray(probs_all)),
    }
    plot_confusion(
        results["confusion_matrix"],
        f"Layer classifier: test accuracy {results['accuracy']:.3f}",
        out_dir / "confusion_matrix.png",
    )
    figures = {"confusion_matrix": "confusion_matrix.png"}
    if cfg.tsne and plot_tsne(
        np.stack(latents), labels_np, "t-SNE of the classifier's latent", out_dir / "tsne.png"
    ):
        figures["tsne"] = "tsne.png"

    if test_grasp and train_eps:
        train_x, train_early, train_y = [], [], []
        for ep in tqdm(train_eps, desc="Static-grasp baseline: training episodes", unit="episode"):
            layers = parse_task(task_of(ep)).layers
            if layers < NUM_CLASSES:
                state = reader.episode(ep)[OBS_STATE]
                train_x.append(static_grasp_features(state, names, cfg.grasp_frames))
                train_early.append(pre_contact_features(state, names, cfg.grasp_frames))
                train_y.append(layers)
        baseline = static_grasp_baseline(train_x, train_y, test_grasp, cfg.knn_k, cfg.grasp_frames)
        baseline.update(
            metrics(labels_np, np.asarray(baseline["predictions"]), np.asarray(baseline["probabilities"]))
        )
        plot_confusion(
            baseline["confusion_matrix"],
            f"Static-grasp kNN: test accuracy {baseline['accuracy']:.3f}",
            out_dir / "confusion_matrix_baseline.png",
        )
        figures["confusion_matrix_baseline"] = "confusion_matrix_baseline.png"
        if cfg.tsne and plot_tsne(
            np.stack(test_grasp), labels_np, "t-SNE of static-grasp features", out_dir / "tsne_baseline.png"
        ):
            figures["tsne_baseline"] = "tsne_baseline.png"
        results["baseline"] = baseline
        results["confound_probe"] = probe = confound_probe(
            train_early, train_y, test_early, labels_np, cfg.knn_k
        )
        if probe["confounded"]:
            lo, hi = probe["accuracy_interval"]
            logger.warning(
                f"What the trials recorded before the fingertips touched anything predicts the label: "
                f"{probe['accuracy']:.2f} [{lo:.2f}, {hi:.2f}] against {probe['chance']:.2f} by chance. Something "
                f"that drifts while recording (the gel warming, the LEDs, the wrench offsets) coincides with "
                f"the classes, as it does when each class is recorded in its own block: the accuracy above "
                f"may be measuring the recording order. Record the classes interleaved (docs/classifier.md, "
                f'"Recording order").'
            )
    results["figures"] = figures
    val = sorted(int(e) for e in split.get("val", []))
    if cfg.update_checkpoint and val:
        results["settling"] = calibrate_detector(
            policy,
            pre,
            lambda ep: model_inputs(reader.episode(ep)),
            val,
            task_of,
            meta.fps,
            Path(cfg.policy.path),
        )
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    if cfg.update_checkpoint:
        write_results_beside_checkpoint(policy, Path(cfg.policy.path), results)
    if cfg.push_to_hub:
        from lerobot_densetact.policies.layer_classifier.model_card import push_checkpoint

        results["pushed"] = push_checkpoint(cfg.policy.path, cfg.repo_id, cfg.private)
        logger.info(f"Evaluated checkpoint pushed: {results['pushed']}")
    return results


def calibrate_detector(policy, preprocessor, read, episodes, task_of, fps: float, checkpoint: Path) -> dict:
    """Stream the ``episodes`` (the val split) through a :class:`LayerDetector` frame by frame, calibrate
    when its estimate may be acted on, and write ``detector.json`` beside the checkpoint. ``read(ep)``
    gives an episode's model inputs."""
    from dataclasses import asdict

    from lerobot.utils.constants import OBS_STATE
    from tqdm import tqdm

    from lerobot_densetact.constants import FLOW_FEATURES
    from lerobot_densetact.data.labels import parse_task
    from lerobot_densetact.detector import LayerDetector
    from lerobot_densetact.detector.settling import calibrate_settling, write_calibration

    detector = LayerDetector(policy, preprocessor)

    def val_episodes():
        for ep in tqdm(episodes, desc="Calibrating the streaming detector on val episodes", unit="episode"):
            arrays = read(ep)
            flows = {s: arrays[FLOW_FEATURES[s]] for s in detector.sensors}
            state = arrays[OBS_STATE] if detector.uses_state else None
            yield flows, state, parse_task(task_of(ep)).layers

    calibration = calibrate_settling(detector, val_episodes(), fps)
    write_calibration(checkpoint, calibration)
    return asdict(calibration)


def _summary(results: dict) -> str:
    line = (
        f"Test accuracy {results['accuracy']:.4f} ({results['n_correct']}/{results['n_episodes']} episodes)"
    )
    if "baseline" in results:
        line += f"; static-grasp kNN baseline {results['baseline']['accuracy']:.4f}"
    probe = results.get("confound_probe")
    if probe and "skipped" in probe:
        line += f"; pre-contact confound probe skipped ({probe['skipped']})"
    elif probe:
        verdict = "CONFOUNDED, see the warning" if probe["confounded"] else "at chance"
        line += f"; pre-contact confound probe {probe['accuracy']:.4f} ({verdict})"
    return line


def main(argv: list[str] | None = None) -> int:
    return run_command("evaluate", EvaluateConfig, evaluate, argv, _summary)
