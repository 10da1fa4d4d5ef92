"""The model card (README.md) saved with every layer-classifier checkpoint and pushed to the Hub.

It states the training data (the dataset, its revision and fingerprint), the inputs, how the flow was
computed (the dataset's ``meta/flow.json``) and, once ``densetact evaluate`` has run, the test accuracy with
its 95% Wilson interval (from ``test_results.json`` beside the weights): tens of test trials leave an
accuracy uncertain by several points, and a reader comparing models needs to see by how much. Built
offline: no Hub call (huggingface_hub's ``ModelCard.validate`` would need the network).

LeRobot 0.7's ``lerobot-train --policy.push_to_hub=true`` replaces this card on the Hub with its generic one,
and any release pushes before the model is evaluated; :func:`push_checkpoint` uploads an evaluated
checkpoint folder with this card.
"""

from __future__ import annotations

import json
from pathlib import Path

from huggingface_hub import HfApi, ModelCard, ModelCardData
from lerobot.configs.train import TRAIN_CONFIG_NAME  # 0.6.1 has it here only
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION

from lerobot_densetact.windows import WINDOWS

from .configuration_layer_classifier import LAYER_CLASSIFIER, LayerClassifierConfig

RESULTS_FILE = "test_results.json"
CARD_FILE = "README.md"
# What LeRobot's own model pushes upload from a saved model: weights, configs, processors, the card.
UPLOAD_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md"]


def make_model_card(
    config: LayerClassifierConfig,
    train_cfg=None,
    dataset_repo_id: str | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    results: dict | None = None,
) -> ModelCard:
    """The card of a model with ``config``; ``train_cfg`` is LeRobot's ``TrainPipelineConfig`` or the
    ``train_config.json`` it saves beside the weights, read as a dict."""
    dataset = dataset_repo_id or config.dataset_repo_id
    training = _training(train_cfg)
    data = ModelCardData(
        license=license or config.license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(
            set(tags or config.tags or []) | {"robotics", "lerobot", LAYER_CLASSIFIER, "tactile", "densetact"}
        ),
        model_name=LAYER_CLASSIFIER,
        datasets=[dataset] if dataset else None,
    )
    lines = [
        f"# Layer classifier ({LAYER_CLASSIFIER})",
        "",
        "Counts the layers of cloth or paper (0, 1, 2 or 3) held between the DenseTact 2.0 fingertips of a "
        "4-motor gripper during a grasp-and-rub trial, after Dhawan et al., *Dynamic Layer Detection of Thin "
        "Materials using DenseTact Optical Tactile Sensors* (arXiv 2409.09849). Trained with "
        "`lerobot-train --policy.type=layer_classifier` from the `lerobot_densetact` plugin.",
        "",
        "## Training data",
        "",
        f"- Dataset: `{dataset or 'unknown'}`, revision {_revision(training)}"
        + (
            f"; fingerprint `{config.dataset_fingerprint}` (a hash of its metadata, "
            "`lerobot_densetact.data.checks.dataset_fingerprint`: the same data under any name or tag)"
            if config.dataset_fingerprint
            else ""
        ),
    ]
    if config.train_episodes is not None:
        lines.append(
            f"- Training episodes: {len(config.train_episodes)} (the `{config.train_split}` split of "
            f"`meta/split.json`); {len(config.holdout_episodes or [])} `{config.holdout_split}` episodes held out."
        )
    else:
        lines.append("- Training episodes: all (the dataset had no split file).")
    if training is not None:
        lines.append(
            f"- Recipe: `{config.recipe}`; optimizer `{training['optimizer']}` lr {training['lr']}, "
            f"batch size {training['batch_size']}, {training['steps']} steps, seed {training['seed']}."
        )
    else:
        lines.append(f"- Recipe: `{config.recipe}`.")
    lines += [
        "",
        "## Inputs",
        "",
        f"- Inputs: {', '.join(f'`{name}`' for name in config.inputs)}; features "
        + ", ".join(f"`{k}` {list(v.shape)}" for k, v in (config.input_features or {}).items()),
        f"- Window: {config.n_frames} frames, stride {config.frame_stride} (starting at the sampled frame); "
        f"padding {'allowed (masked)' if config.pad_windows else 'not allowed'}.",
        f"- Architecture `{config.architecture}`, attention over {config.attention_over}; flow backbone "
        f"`{config.flow_backbone}`, head `{config.head}`; flow magnitude divided by {config.flow_scale_px} px; "
        f"`observation.state` {'mean/std normalised' if config.normalize_state else 'not normalised'}.",
        "",
        "## Optical flow",
        "",
    ]
    if config.flow_info:
        try:
            flow = json.loads(config.flow_info)
            lines += [f"- {key}: `{json.dumps(value)}`" for key, value in flow.items()]
        except json.JSONDecodeError:
            lines.append(f"```\n{config.flow_info}\n```")
    else:
        lines.append("- Not recorded (the dataset had no `meta/flow.json`).")
    lines += ["", "## Evaluation", ""]
    if results:
        acc, n_correct, n = results.get("accuracy"), results.get("n_correct"), results.get("n_episodes")
        interval = results.get("accuracy_interval")
        interval = (
            "95% Wilson interval [{:.4f}, {:.4f}]".format(*interval)
            if interval
            else "no interval stored (rerun `densetact evaluate`)"
        )
        window = WINDOWS.get(results.get("windows"))  # results written before the choice was stored: none
        lines.append(
            f"- Test accuracy: **{acc:.4f}**, {interval} ({n_correct} of {n} test episodes of "
            f"`{results.get('dataset', dataset)}`, split `{results.get('split', 'test')}`), one prediction per "
            f"episode{f', {window}' if window else ''}."
        )
        per_class = results.get("per_class_accuracy") or {}
        if per_class:
            lines.append(
                "- Per-class accuracy: "
                + ", ".join(
                    f"{k} layers {v:.3f}" if v is not None else f"{k} layers n/a"
                    for k, v in per_class.items()
                )
            )
    else:
        lines.append("- Not evaluated yet: run `densetact evaluate --policy.path=<this folder> ...`.")
    lines += [
        "",
        "## Use",
        "",
        "```python",
        "from lerobot_densetact.policies.layer_classifier import LayerClassifierPolicy",
        "policy = LayerClassifierPolicy.from_pretrained(path_or_repo_id)",
        "probs = policy.predict_layers(preprocessed_batch)  # (B, 4): P(0..3 layers)",
        "```",
        "",
    ]
    return ModelCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines))


def write_model_card(config: LayerClassifierConfig, directory: Path) -> Path:
    """Write README.md into ``directory``, with ``test_results.json`` and ``train_config.json`` from there
    where present (``lerobot-train`` saves the second just after the weights, so the card written then lacks
    it, and the one ``densetact evaluate`` writes has it)."""
    directory = Path(directory)
    results, train_cfg = (_read_json(directory / name) for name in (RESULTS_FILE, TRAIN_CONFIG_NAME))
    path = directory / CARD_FILE
    path.write_text(str(make_model_card(config, train_cfg=train_cfg, results=results)))
    return path


def push_checkpoint(directory: str | Path, repo_id: str, private: bool | None = None) -> str:
    """Upload a saved (and, best, evaluated) checkpoint folder to the Hub model repo ``repo_id``, its card
    rewritten first; return the commit's URL."""
    directory = Path(directory)
    write_model_card(LayerClassifierConfig.from_pretrained(directory), directory)
    api = HfApi()
    api.create_repo(repo_id=repo_id, private=private, exist_ok=True)
    commit = api.upload_folder(
        repo_id=repo_id,
        repo_type="model",
        folder_path=directory,
        commit_message="Upload the layer classifier, its processors, model card and test results",
        allow_patterns=UPLOAD_PATTERNS,
        ignore_patterns=["*.tmp", "*.log"],
    )
    return commit.commit_url


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _training(train_cfg) -> dict | None:
    if train_cfg is None:
        return None

    def get(*keys):
        value = train_cfg
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else getattr(value, key, None)
        return value

    return {
        "optimizer": get("optimizer", "type"),
        "lr": get("optimizer", "lr"),
        "batch_size": get("batch_size"),
        "steps": get("steps"),
        "seed": get("seed"),
        "revision": get("dataset", "revision"),
    }


def _revision(training: dict | None) -> str:
    if training is None:
        return "not recorded (no training config given or saved beside the weights)"
    if training["revision"]:
        return f"`{training['revision']}` (`--dataset.revision`)"
    # What LeRobotDataset loads when no revision is given: the tag of its dataset format, which every push
    # moves to the new commit.
    return f"`{CODEBASE_VERSION}` (LeRobot's default: the tag of its dataset format, moved by every push)"
