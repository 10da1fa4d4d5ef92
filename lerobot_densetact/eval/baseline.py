"""The static-grasp baseline, in the manner of the ReSkin work (Tirumala et al. 2022): kNN on joints +
wrench averaged over the frames just before the rub starts (the settled grasp), fitted on the training
episodes. It answers the question the paper asks: does the dynamic rub tell more than a static grasp?

The confound probe uses the same kNN on what the trial records before the fingertips touch the material:
nothing there can know the stack, so a probe above chance has learned when a trial was recorded (the gel
warming, the LEDs dimming, the wrench estimate's offsets drifting), and on data recorded class by class that
is the label. It is what a user with real data runs to see whether their recording order is a confound.

The rub start is detected from the data, never from the label: the first frame where the distal joints
have moved more than a quarter of their largest excursion from the closed pose; when the distal joints
never move, the end of closing (the proximal joints' speed falls below 10% of its peak) is used.
"""

from __future__ import annotations

import numpy as np

from lerobot_densetact.constants import CURRENT_FEATURES, NUM_CLASSES, POSITION_FEATURES, WRENCH_FEATURES
from lerobot_densetact.eval.metrics import wilson_interval

DISTAL = ("left_distal.pos", "right_distal.pos")
PROXIMAL = ("left_proximal.pos", "right_proximal.pos")


def rub_start(state: np.ndarray, names: list[str]) -> int:
    """The frame where the rub starts, from the joints (see the module docstring)."""
    distal = state[:, [names.index(n) for n in DISTAL]]
    excursion = np.abs(distal - distal[0]).max(axis=1)
    if excursion.max() > 1e-3:
        return int(np.argmax(excursion > 0.25 * excursion.max()))
    proximal = state[:, [names.index(n) for n in PROXIMAL]]
    speed = np.abs(np.diff(proximal, axis=0)).sum(axis=1)
    if speed.max() <= 0:
        return 0
    peak = int(np.argmax(speed))
    slow = np.flatnonzero(speed[peak:] < 0.1 * speed.max())
    return int(peak + slow[0] + 1) if slow.size else len(state) - 1


def static_grasp_features(state: np.ndarray, names: list[str], n_frames: int = 5) -> np.ndarray:
    """Joints + wrench averaged over the ``n_frames`` frames before the rub starts."""
    t = rub_start(state, names)
    lo, hi = max(0, t - n_frames), max(1, t)
    cols = [names.index(n) for n in (*POSITION_FEATURES, *WRENCH_FEATURES)]
    return state[lo:hi, cols].mean(axis=0)


PRE_CONTACT_FEATURES = (*POSITION_FEATURES, *CURRENT_FEATURES, *WRENCH_FEATURES)
# Above this normal force (a third of the paper's 1.4 N grasp stop) in most trials' first frames, they are
# not free air: recordings trimmed to start at the grasp, as the paper's reference code trims its own.
FREE_AIR_FORCE_N = 0.5


def pre_contact_features(state: np.ndarray, names: list[str], n_frames: int = 5) -> np.ndarray:
    """Joints, motor currents and wrench averaged over a trial's first ``n_frames`` frames, while the
    gripper still idles open (the trial's first second, ``protocol``'s idle; closing starts after it): the
    confound probe's features."""
    cols = [names.index(n) for n in PRE_CONTACT_FEATURES]
    return state[:n_frames, cols].mean(axis=0)


def confound_probe(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray, k: int
) -> dict:
    """The kNN on pre-contact features, fitted on the training episodes and scored on the test episodes.

    ``confounded`` when the lower end of the accuracy's 95% Wilson interval is above chance, taken as the
    test set's most frequent class (what always answering that class scores). ``skipped``, and never
    confounded, when most trials already press on something in their first frames (normal force above
    ``FREE_AIR_FORCE_N``): those frames can know the stack."""
    method = "kNN (k={k}) on joints + currents + wrench averaged over the trial's first frames"
    fx = np.abs(np.concatenate([train_x, test_x])[:, PRE_CONTACT_FEATURES.index(WRENCH_FEATURES[0])])
    if np.median(fx) >= FREE_AIR_FORCE_N:
        return {
            "method": method.format(k=k),
            "skipped": f"the trials' first frames press with a median {np.median(fx):.2f} N: not free air",
            "confounded": False,
        }
    knn, k = fit_static_grasp_knn(np.asarray(train_x), np.asarray(train_y), k)
    test_y = np.asarray(test_y)
    predictions = knn.predict(np.asarray(test_x))
    correct, n = int((predictions == test_y).sum()), len(test_y)
    lo, hi = wilson_interval(correct, n)
    chance = float(np.bincount(test_y).max() / n)
    return {
        "method": method.format(k=k),
        "accuracy": correct / n,
        "n_correct": correct,
        "n_episodes": n,
        "accuracy_interval": [lo, hi],
        "chance": chance,
        "confounded": bool(lo > chance),
        "predictions": predictions.tolist(),
    }


def fit_static_grasp_knn(train_x: np.ndarray, train_y: np.ndarray, k: int):
    """The baseline's classifier: kNN on standardised static-grasp features (k at most the train size)."""
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    k = max(1, min(k, len(train_x)))
    return make_pipeline(StandardScaler(), KNeighborsClassifier(n_neighbors=k)).fit(train_x, train_y), k


def static_grasp_baseline(
    train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, k: int, grasp_frames: int
) -> dict:
    """Fit the kNN on the training episodes' static-grasp features and predict the test episodes."""
    knn, k = fit_static_grasp_knn(np.asarray(train_x), np.asarray(train_y), k)
    votes = knn.predict_proba(np.asarray(test_x))
    probabilities = np.zeros((len(votes), NUM_CLASSES))
    probabilities[:, knn.classes_.astype(int)] = votes  # a class absent from training gets no votes
    return {
        "method": f"kNN (k={k}) on joints + wrench averaged over the {grasp_frames} frames before the rub",
        "predictions": knn.predict(np.asarray(test_x)).tolist(),
        "probabilities": probabilities.tolist(),
    }
