"""Accuracy, per-class accuracy and the confusion matrix over episodes."""

from __future__ import annotations

import numpy as np

from lerobot_densetact.constants import NUM_CLASSES


def metrics(labels: np.ndarray, preds: np.ndarray) -> dict:
    from sklearn.metrics import confusion_matrix

    cm = confusion_matrix(labels, preds, labels=list(range(NUM_CLASSES)))
    per_class = {str(k): (float(cm[k, k] / cm[k].sum()) if cm[k].sum() else None) for k in range(NUM_CLASSES)}
    return {
        "accuracy": float((labels == preds).mean()) if len(labels) else float("nan"),
        "n_correct": int((labels == preds).sum()),
        "n_episodes": int(len(labels)),
        "per_class_accuracy": per_class,
        "confusion_matrix": cm.tolist(),
    }
