"""The test results written back beside the checkpoint they were measured on."""

from __future__ import annotations

import json
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def write_results_beside_checkpoint(policy, path: Path, results: dict) -> None:
    """``test_results.json`` beside the weights, and the model card rewritten with the test accuracy and its
    95% Wilson interval (stored, so that the card and a reader of the JSON quote the same one)."""
    from lerobot_densetact.policies.layer_classifier.model_card import RESULTS_FILE, write_model_card

    keep = (
        "dataset",
        "split",
        "windows",
        "accuracy",
        "n_correct",
        "n_episodes",
        "accuracy_interval",
        "per_class_accuracy",
        "confusion_matrix",
    )
    summary = {k: results[k] for k in keep}
    if "baseline" in results:
        summary["baseline_accuracy"] = results["baseline"]["accuracy"]
    try:
        (path / RESULTS_FILE).write_text(json.dumps(summary, indent=2))
        write_model_card(policy.config, path)
    except OSError as err:
        logger.warning(f"Could not write the results beside the checkpoint {path}: {err}")
