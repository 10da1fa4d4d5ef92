"""The evaluation metrics against values worked out by hand or published."""

import numpy as np
import pytest

from lerobot_densetact.eval.metrics import confusion, metrics, pair_accuracy, wilson_interval


def test_wilson_interval_known_values():
    # 8 of 10: the textbook 95% Wilson interval is (0.490, 0.943).
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4)
    assert hi == pytest.approx(0.9433, abs=1e-4)
    # 0 of 10 and 10 of 10 stay inside [0, 1] and are not a point (unlike the normal approximation).
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_interval_is_symmetric_and_narrows_with_n():
    lo, hi = wilson_interval(5, 10)
    assert lo + hi == pytest.approx(1.0)
    lo100, hi100 = wilson_interval(50, 100)
    assert hi100 - lo100 < hi - lo


def test_confusion_counts_rows_true_columns_predicted():
    cm = confusion(np.array([0, 0, 1, 2, 3, 3]), np.array([0, 1, 1, 3, 2, 3]))
    expected = np.array([[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 1, 1]])
    np.testing.assert_array_equal(cm, expected)
    assert (
        metrics(np.array([0, 0, 1, 2, 3, 3]), np.array([0, 1, 1, 3, 2, 3]))["confusion_matrix"] == cm.tolist()
    )


def test_pair_accuracy_argmax_over_the_two_classes_only():
    labels = np.array([0, 1, 2, 3, 2])
    probs = np.array(
        [
            [0.4, 0.1, 0.5, 0.0],  # 0: 4-class argmax is 2, but 0 beats 1 -> right for 0 vs 1
            [0.3, 0.2, 0.5, 0.0],  # 1: 0 beats 1 -> wrong for 0 vs 1
            [0.0, 0.0, 0.3, 0.7],  # 2: 3 beats 2 -> wrong for 2 vs 3; 2 beats 1
            [0.0, 0.0, 0.2, 0.8],  # 3: right for 2 vs 3
            [0.0, 0.5, 0.25, 0.25],  # 2: a tie with 3 (half), loses to 1
        ]
    )
    assert pair_accuracy(labels, probs, (0, 1)) == (1.0, 2)
    assert pair_accuracy(labels, probs, (2, 3)) == (1.5, 3)
    # 1 vs 2: trial 1 (label 1) loses to 2, trial 2 (label 2) beats 1, trial 4 (label 2) loses to 1.
    assert pair_accuracy(labels, probs, (1, 2)) == (1.0, 3)


def test_pair_accuracy_without_trials_of_the_pair():
    assert pair_accuracy(np.array([0, 0]), np.eye(4)[[0, 0]], (2, 3)) == (0.0, 0)


def test_metrics_give_the_interval_and_each_neighbouring_pair():
    labels = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    probs = np.full((8, 4), 0.1)
    probs[[0, 1, 2, 4, 5, 6], [0, 0, 0, 2, 2, 3]] = 0.7  # trial 3 (1 layer) is all ties
    probs[7, 2] = 0.7
    preds = probs.argmax(axis=1)
    out = metrics(labels, preds, probs)
    assert out["n_correct"] == 5 and out["accuracy_interval"] == wilson_interval(5, 8)
    pairs = out["pair_accuracy"]
    assert list(pairs) == ["0v1", "1v2", "2v3"]
    assert (pairs["0v1"]["correct"], pairs["0v1"]["n"]) == (2.5, 4)  # 0, 0 right; 1 called 0; a tie
    # 1v2: the two 1-layer trials are ties (0.5 each), both 2-layer trials right; 2v3: one 3 called 2.
    assert (pairs["1v2"]["correct"], pairs["2v3"]["correct"]) == (3.0, 3.0)
    assert pairs["2v3"]["interval"] == wilson_interval(3, 4)
    assert "pair_accuracy" not in metrics(labels, preds)
