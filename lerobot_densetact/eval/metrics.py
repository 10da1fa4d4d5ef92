"""Accuracy with its interval, per class, per neighbouring pair, and the confusion matrix over episodes."""

from __future__ import annotations

import numpy as np

from lerobot_densetact.constants import NUM_CLASSES

# The neighbouring counts, the decisions a user of the count cares about (one sheet more or less).
PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (1, 2), (2, 3))


def metrics(labels: np.ndarray, preds: np.ndarray, probs: np.ndarray | None = None) -> dict:
    """Accuracy with its 95% Wilson interval, per class, the confusion matrix and, given the (N, C)
    probabilities, the accuracy of each neighbouring pair (:func:`pair_accuracy`) with its interval."""
    from sklearn.metrics import confusion_matrix

    labels, preds = np.asarray(labels), np.asarray(preds)
    cm = confusion_matrix(labels, preds, labels=list(range(NUM_CLASSES)))
    per_class = {str(k): (float(cm[k, k] / cm[k].sum()) if cm[k].sum() else None) for k in range(NUM_CLASSES)}
    correct = int((labels == preds).sum())
    out = {
        "accuracy": float((labels == preds).mean()) if len(labels) else float("nan"),
        "accuracy_interval": wilson_interval(correct, len(labels)),
        "n_correct": correct,
        "n_episodes": int(len(labels)),
        "per_class_accuracy": per_class,
        "confusion_matrix": cm.tolist(),
    }
    if probs is not None and len(labels):
        out["pair_accuracy"] = {}
        for a, b in PAIRS:
            right, n = pair_accuracy(labels, probs, (a, b))
            out["pair_accuracy"][f"{a}v{b}"] = {
                "correct": right,
                "n": n,
                "accuracy": right / n if n else None,
                "interval": wilson_interval(right, n),
            }
    return out


def wilson_interval(correct: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval (default 95%) of a proportion ``correct / n``.

    Used rather than the normal approximation because test sets here are small (tens of trials) and
    accuracies sit near 0.25, 0.5 or 1, where ``p +- z sqrt(p(1-p)/n)`` leaves [0, 1] or collapses to a
    point. ``correct`` may be fractional (a tie counted as half a trial, see :func:`pair_accuracy`).
    ``n = 0`` gives the uninformative (0, 1).
    """
    if n <= 0:
        return 0.0, 1.0
    p = correct / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def confusion(labels: np.ndarray, preds: np.ndarray, n_classes: int = NUM_CLASSES) -> np.ndarray:
    """The (n_classes, n_classes) count matrix: row = true class, column = predicted class."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (np.asarray(labels, dtype=np.int64), np.asarray(preds, dtype=np.int64)), 1)
    return cm


def pair_accuracy(labels: np.ndarray, probs: np.ndarray, pair: tuple[int, int]) -> tuple[float, int]:
    """(correct, n) of a two-class decision between ``pair = (a, b)`` on the trials labelled a or b.

    Each such trial is classified as whichever of a and b has the higher probability in ``probs`` (N, C),
    the other classes ignored: the accuracy of the 4-class model used as a binary classifier restricted to
    those two classes' trials. It says whether a pair is separable even when the 4-class argmax goes
    elsewhere. An exact tie (common for a kNN's vote fractions, e.g. both 0) counts as half a correct
    trial, the expectation of a coin flip, so ties neither help nor hurt.
    """
    right = pair_correct(labels, probs, pair)
    return float(right.sum()), len(right)


def pair_correct(labels: np.ndarray, probs: np.ndarray, pair: tuple[int, int]) -> np.ndarray:
    """Per trial labelled a or b (in their order in ``labels``): 1 when :func:`pair_accuracy` counts it
    right, 0 when wrong, 0.5 for a tie; what a paired comparison of two classifiers needs."""
    labels = np.asarray(labels)
    probs = np.asarray(probs, dtype=np.float64)
    a, b = pair
    rows = (labels == a) | (labels == b)
    pa, pb, y = probs[rows, a], probs[rows, b], labels[rows]
    right = np.where(y == a, pa > pb, pb > pa).astype(np.float64)
    right[pa == pb] = 0.5
    return right
