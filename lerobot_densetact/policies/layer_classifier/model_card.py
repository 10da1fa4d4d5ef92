"""The model card (README.md) saved with every layer-classifier checkpoint and pushed to the Hub.

It states the training data, the inputs, how the flow was computed (the dataset's ``meta/flow.json``) and,
once ``densetact evaluate`` has run, the test accuracy (read from ``test_results.json`` beside the weights).
Built offline: no Hub call (huggingface_hub's ``ModelCard.validate`` would need the network).
"""

from __future__ import annotations

import json
from pathlib import Path

from huggingface_hub import ModelCard, ModelCardData

from .configuration_layer_classifier import LAYER_CLASSIFIER, LayerClassifierConfig

RESULTS_FILE = "test_results.json"
CARD_FILE = "README.md"


def make_model_card(
    config: LayerClassifierConfig,
    train_cfg=None,
    dataset_repo_id: str | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    results: dict | None = None,
) -> ModelCard:
    dataset = dataset_repo_id or config.dataset_repo_id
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
        f"- Dataset: `{dataset or 'unknown'}`"
        + (f" (fingerprint `{config.dataset_fingerprint}`)" if config.dataset_fingerprint else ""),
    ]
    if config.train_episodes is not None:
        lines.append(
            f"- Training episodes: {len(config.train_episodes)} (the `{config.train_split}` split of "
            f"`meta/split.json`); {len(config.holdout_episodes or [])} `{config.holdout_split}` episodes held out."
        )
    else:
        lines.append("- Training episodes: all (the dataset had no split file).")
    if train_cfg is not None:
        opt = getattr(train_cfg, "optimizer", None)
        lines.append(
            f"- Recipe: `{config.recipe}`; optimizer `{getattr(opt, 'type', None)}` lr {getattr(opt, 'lr', None)}, "
            f"batch size {train_cfg.batch_size}, {train_cfg.steps} steps, seed {train_cfg.seed}."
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
        f"- Flow backbone `{config.flow_backbone}`, head `{config.head}`; flow magnitude divided by "
        f"{config.flow_scale_px} px; `observation.state` mean/std normalised.",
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
        acc = results.get("accuracy")
        lines.append(
            f"- Test accuracy: **{acc:.4f}** ({results.get('n_correct')} of {results.get('n_episodes')} test "
            f"episodes of `{results.get('dataset', dataset)}`), one prediction per episode."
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
    """Write README.md into ``directory``, including ``test_results.json`` from there if present."""
    directory = Path(directory)
    results_path = directory / RESULTS_FILE
    results = json.loads(results_path.read_text()) if results_path.is_file() else None
    path = directory / CARD_FILE
    path.write_text(str(make_model_card(config, results=results)))
    return path
