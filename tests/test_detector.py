"""The streaming detector gives, frame by frame, what the classifier gives on the same window; it bridges
repeated and missing frames, names bad input, and its settling threshold keeps the full window's accuracy
on the trials it was calibrated on."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from lerobot.utils.constants import OBS_STATE

from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FRAME_INTERVAL_FEATURES,
    TACTILE_SENSORS,
    WRENCH_FEATURES,
)
from lerobot_densetact.data.labels import parse_task
from lerobot_densetact.data.reader import EpisodeReader
from lerobot_densetact.data.split import load_split
from lerobot_densetact.detector import LayerDetector, Settling
from lerobot_densetact.detector.settling import calibrate_settling, stream_episode, write_calibration
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.eval.predict import predict_episode, window
from lerobot_densetact.policies.layer_classifier.pretrained import load_policy
from lerobot_densetact.tactile.flow import FlowComputer, rescale_to_interval

WIDTH, HEIGHT = 128, 96


@pytest.fixture(scope="module")
def policy_and_pre(small_checkpoint):
    return load_policy(small_checkpoint)


@pytest.fixture(scope="module")
def episode(small_dataset, policy_and_pre):
    policy, _ = policy_and_pre
    keys = [*policy.config.input_keys]
    return EpisodeReader(small_dataset, keys).episode(load_split(small_dataset)["test"][0])


def _model_on(policy, pre, arrays, start, end):
    """The classifier's probabilities on the window from ``start`` of the episode cut at ``end``."""
    cut = {k: v[start:end] for k, v in arrays.items()}
    batch = window(cut, 0, policy.config.n_frames, policy.config.frame_stride)
    batch["task"] = [""]
    return policy.predict_layers(pre(batch))[0].numpy()


def _flows(arrays, t):
    return {s: arrays[FLOW_FEATURES[s]][t] for s in TACTILE_SENSORS}


def test_each_estimate_is_the_classifier_on_the_window_seen_so_far(policy_and_pre, episode):
    policy, pre = policy_and_pre
    detector = LayerDetector(policy, pre)
    span = policy.config.window_span
    length = len(episode[OBS_STATE])
    assert length > span + 3  # the test covers the first window and a sliding one
    estimates = []
    for t in range(length):
        estimate = detector.update_flow(_flows(episode, t), episode[OBS_STATE][t])
        estimates.append(estimate)
        start = max(0, t + 1 - span)
        expected = _model_on(policy, pre, episode, start, t + 1)
        np.testing.assert_allclose(estimate.probabilities, expected, atol=1e-5, err_msg=f"frame {t}")
        assert estimate.layers == int(expected.argmax())
        assert estimate.seen == pytest.approx(min(1.0, (t + 1) / span))
        assert estimate.frames == t + 1 and estimate.bridged == 0
    # The calibration's batched replay of a recorded episode gives the same estimates.
    flows = {s: episode[FLOW_FEATURES[s]] for s in TACTILE_SENSORS}
    batched, first_window = stream_episode(detector, flows, episode[OBS_STATE])
    np.testing.assert_allclose(batched, np.stack([e.probabilities for e in estimates]), atol=1e-5)
    assert first_window == span
    detector.reset()
    first = detector.update_flow(_flows(episode, 0), episode[OBS_STATE][0])
    np.testing.assert_allclose(first.probabilities, _model_on(policy, pre, episode, 0, 1), atol=1e-5)


def test_the_batched_replay_of_a_model_attending_over_the_batch_is_the_streamed_one(policy_and_pre, episode):
    """With attention over the batch axis (the published model's), windows batched together would attend to
    each other: the settling calibration's and the timelines' replay must take them one at a time."""
    import dataclasses

    from lerobot_densetact.policies.layer_classifier import LayerClassifierPolicy

    policy, pre = policy_and_pre
    over_batch = LayerClassifierPolicy(dataclasses.replace(policy.config, attention_over="batch")).eval()
    over_batch.load_state_dict(policy.state_dict())
    detector = LayerDetector(over_batch, pre)
    streamed = [
        detector.update_flow(_flows(episode, t), episode[OBS_STATE][t]).probabilities
        for t in range(len(episode[OBS_STATE]))
    ]
    flows = {s: episode[FLOW_FEATURES[s]] for s in TACTILE_SENSORS}
    batched, _ = stream_episode(detector, flows, episode[OBS_STATE])
    np.testing.assert_allclose(batched, np.stack(streamed), atol=1e-5)


@pytest.mark.parametrize("attention", ["time", "batch"])
def test_a_head_spread_over_frames_gives_the_whole_heads_estimate_of_its_window(
    policy_and_pre, episode, attention
):
    """With ``head_every=k`` each frame runs a share of the encoder's layers; what it publishes is the
    estimate the whole head gives on the window it started from, bit for bit, and it says that window's
    age."""
    import dataclasses

    from lerobot_densetact.policies.layer_classifier import LayerClassifierPolicy

    policy, pre = policy_and_pre
    model = LayerClassifierPolicy(dataclasses.replace(policy.config, attention_over=attention)).eval()
    model.load_state_dict(policy.state_dict())
    length = len(episode[OBS_STATE])
    whole = LayerDetector(model, pre)
    every_frame = [whole.update_flow(_flows(episode, t), episode[OBS_STATE][t]) for t in range(length)]
    assert {e.age for e in every_frame} == {0}
    for k in (2, 3, 5):
        spread = LayerDetector(model, pre, head_every=k)
        ages = []
        for t in range(length):
            estimate = spread.update_flow(_flows(episode, t), episode[OBS_STATE][t])
            assert estimate.frames == t + 1
            window_end = estimate.frames - estimate.age
            np.testing.assert_array_equal(estimate.probabilities, every_frame[window_end - 1].probabilities)
            assert estimate.seen == every_frame[window_end - 1].seen
            ages.append(estimate.age)
        assert ages[0] == 0  # the first frame's estimate is never late
        assert max(ages) == 2 * k - 2 and min(ages[k + 1 :]) == k - 1, ages
    with pytest.raises(DenseTactError, match="head_every must be a whole number of frames"):
        LayerDetector(model, pre, head_every=0)


def test_evaluate_scores_what_the_detector_holds_when_the_trial_ends(policy_and_pre, episode):
    """`densetact evaluate`'s default window is the detector's answer at the trial's last frame; `first` is
    its answer once the first window is full."""
    policy, pre = policy_and_pre
    flows = {s: episode[FLOW_FEATURES[s]] for s in TACTILE_SENSORS}
    streamed, first_full = stream_episode(LayerDetector(policy, pre), flows, episode[OBS_STATE])
    assert not np.allclose(streamed[-1], streamed[first_full - 1], atol=1e-4)  # two different answers
    last, _ = predict_episode(policy, pre, episode, "", "last")
    np.testing.assert_allclose(last.numpy(), streamed[-1], atol=1e-5)
    first, _ = predict_episode(policy, pre, episode, "", "first")
    np.testing.assert_allclose(first.numpy(), streamed[first_full - 1], atol=1e-5)


def _observation(images, state, names):
    obs = {name: float(v) for name, v in zip(names, state, strict=True)}
    obs.update(images)
    return obs


def _texture(rng, shift):
    base = rng.integers(0, 255, (HEIGHT // 4, WIDTH // 4), dtype=np.uint8)
    big = np.kron(base, np.ones((4, 4), np.uint8))
    img = np.roll(big, shift, axis=0)
    return np.repeat(img[:, :, None], 3, axis=2)


@pytest.fixture
def image_detector(policy_and_pre):
    policy, pre = policy_and_pre
    flow_info = {
        "method": "farneback_quarter",
        "source": {"frame_size": {s: [[WIDTH, HEIGHT]] for s in TACTILE_SENSORS}},
    }
    trained, policy.config.flow_info = policy.config.flow_info, json.dumps(flow_info)
    yield LayerDetector(policy, pre)
    policy.config.flow_info = trained


def test_observations_give_the_flow_a_prepared_dataset_would_hold(image_detector, episode):
    detector = image_detector
    frames = [_texture(np.random.default_rng(0), 2 * t) for t in range(4)]
    flow = FlowComputer("farneback_quarter")
    reference = LayerDetector(detector.policy, detector.preprocessor)
    for t, frame in enumerate(frames):
        state = episode[OBS_STATE][t]
        got = detector.update(_observation({s: frame for s in TACTILE_SENSORS}, state, detector.state_names))
        f = flow(frame)
        want = reference.update_flow({s: f for s in TACTILE_SENSORS}, state)
        np.testing.assert_allclose(got.probabilities, want.probabilities, atol=1e-6)


def test_each_sensor_gets_the_flow_of_its_own_frames(image_detector, episode):
    """The sensors' flows are computed at once, one in a worker thread: each must still be its own
    sensor's."""
    detector = image_detector
    names = detector.state_names
    frames = {
        s: [_texture(np.random.default_rng(k), shift * t) for t in range(3)]
        for k, (s, shift) in enumerate(zip(TACTILE_SENSORS, (2, 5), strict=True))
    }
    detector.reset()
    for t in range(3):
        detector.update(
            _observation({s: frames[s][t] for s in TACTILE_SENSORS}, episode[OBS_STATE][t], names)
        )
    for sensor, flows in detector.last_flows.items():
        reference = FlowComputer("farneback_quarter")
        want = [reference(frame) for frame in frames[sensor]][-1]
        np.testing.assert_array_equal(flows, want, err_msg=sensor)
    assert not np.array_equal(*detector.last_flows.values())


def test_a_model_trained_on_rescaled_flow_gets_each_frame_rescaled_by_its_interval(policy_and_pre, episode):
    """As `densetact prepare` rescaled the training flow with the recorded frame intervals, the detector
    rescales each live frame's flow with the interval the gripper reports for it, and places the frame in
    time by it."""
    policy, pre = policy_and_pre
    flow_info = {
        "method": "farneback_quarter",
        "source": {"frame_size": {s: [[WIDTH, HEIGHT]] for s in TACTILE_SENSORS}},
        "rescaled_to_interval_s": 0.1,
    }
    trained, policy.config.flow_info = policy.config.flow_info, json.dumps(flow_info)
    try:
        detector, reference = LayerDetector(policy, pre), LayerDetector(policy, pre)
        assert detector.nominal_interval_s == 0.1
        flow = FlowComputer("farneback_quarter")
        for t, interval in enumerate((0.1, 0.1, 0.2, 0.1)):
            frame = _texture(np.random.default_rng(3), 2 * t)
            state = episode[OBS_STATE][t]
            obs = _observation({s: frame for s in TACTILE_SENSORS}, state, detector.state_names)
            obs.update({FRAME_INTERVAL_FEATURES[s]: interval for s in TACTILE_SENSORS})
            got = detector.update(obs)
            f = rescale_to_interval(flow(frame), interval, 0.1)
            # A 0.2 s interval is a frame missed on the 10 Hz grid: the rescaled flow stands for both.
            missed = round(interval / 0.1) - 1
            want = reference.update_flow({s: f for s in TACTILE_SENSORS}, state, missed, rescaled=True)
            assert got.frames == want.frames
            np.testing.assert_allclose(got.probabilities, want.probabilities, atol=1e-6)
        del obs[FRAME_INTERVAL_FEATURES["tactile_right"]]
        with pytest.raises(DenseTactError, match="tactile_right.frame_interval_s"):
            detector.update(obs)
    finally:
        policy.config.flow_info = trained


def test_repeated_and_missing_frames_are_bridged_and_counted(image_detector, episode):
    detector = image_detector
    names = detector.state_names
    a, b = _texture(np.random.default_rng(1), 0), _texture(np.random.default_rng(1), 3)
    state = episode[OBS_STATE][0]
    detector.update(_observation({s: a for s in TACTILE_SENSORS}, state, names))
    moving = detector.update(_observation({s: b for s in TACTILE_SENSORS}, state, names))
    repeated = detector.update(_observation({s: b for s in TACTILE_SENSORS}, state, names))
    assert repeated.bridged == 1 and repeated.frames == 3
    # The repeated frame keeps the motion of the last one instead of reporting a sudden stop.
    assert np.array_equal(detector._tokens[-1], detector._tokens[-2])
    late = detector.update(_observation({s: a for s in TACTILE_SENSORS}, state, names), missed_frames=2)
    assert late.frames == 6 and late.bridged == 3
    assert moving.frames == 2


def test_bad_observations_name_the_fix(image_detector, episode):
    detector = image_detector
    names = detector.state_names
    frame = _texture(np.random.default_rng(2), 0)
    state = episode[OBS_STATE][0]
    with pytest.raises(DenseTactError, match="tactile_right"):
        detector.update(_observation({"tactile_left": frame}, state, names))
    no_wrench = _observation({s: frame for s in TACTILE_SENSORS}, state, names)
    for name in WRENCH_FEATURES:
        del no_wrench[name]
    with pytest.raises(DenseTactError, match="wrench_checkpoint"):
        detector.update(no_wrench)
    small = frame[::2, ::2]
    with pytest.raises(
        DenseTactError, match=rf"trained on {WIDTH}x{HEIGHT}.*--robot.tactile_left.width={WIDTH}"
    ):
        detector.update(_observation({s: small for s in TACTILE_SENSORS}, state, names))
    with pytest.raises(DenseTactError, match="densetact prepare"):
        detector.update_flow({"tactile_left": np.zeros((2, 48, 64), np.float32)}, state)


def test_a_checkpoint_whose_flow_cannot_be_made_from_images_says_so(policy_and_pre, episode):
    policy, pre = policy_and_pre  # the fixture's flow is synthetic: no method to make it from images
    detector = LayerDetector(policy, pre)
    frame = _texture(np.random.default_rng(3), 0)
    with pytest.raises(DenseTactError, match="synthetic-fixture.*update_flow"):
        detector.update(
            _observation({s: frame for s in TACTILE_SENSORS}, episode[OBS_STATE][0], detector.state_names)
        )


def test_settling_keeps_the_full_window_accuracy_on_its_trials(small_dataset, policy_and_pre, tmp_path):
    policy, pre = policy_and_pre
    detector = LayerDetector(policy, pre)
    keys = policy.config.input_keys
    reader = EpisodeReader(small_dataset, keys)
    split = load_split(small_dataset)
    tasks = {}
    for path in sorted((small_dataset / "meta" / "episodes").glob("*/*.parquet")):
        for row in pq.read_table(path, columns=["episode_index", "tasks"]).to_pylist():
            tasks[row["episode_index"]] = row["tasks"][0]
    episodes = sorted(split["train"] + split["val"])  # more trials than val alone, for a stronger check
    data = []
    for ep in episodes:
        arrays = reader.episode(ep)
        data.append(
            (
                {s: arrays[FLOW_FEATURES[s]] for s in TACTILE_SENSORS},
                arrays[OBS_STATE],
                parse_task(tasks[ep]).layers,
            )
        )
    calibration = calibrate_settling(detector, data, fps=10)
    assert calibration.episodes == len(episodes)
    assert calibration.settled_accuracy >= calibration.full_window_accuracy
    span = policy.config.window_span
    runs = []  # each trial's estimates over its first window: (layers, confidence, seen) per frame
    for flows, state, label in data:
        probs, _ = stream_episode(detector, flows, state)  # what the detector gives frame by frame
        runs.append(
            ([(int(p.argmax()), float(p.max()), (t + 1) / span) for t, p in enumerate(probs[:span])], label)
        )

    def first_settled_accuracy(threshold: float) -> float:
        settling = Settling(threshold)
        firsts = [next(k for k, conf, seen in ests if settling.settled(conf, seen)) for ests, _ in runs]
        return float(np.mean([k == label for k, (_, label) in zip(firsts, runs, strict=True)]))

    # Acting on the first settled estimate costs no accuracy on these trials, and any lower threshold would.
    assert first_settled_accuracy(calibration.threshold) == pytest.approx(calibration.settled_accuracy)
    lower = [conf for ests, _ in runs for _, conf, _ in ests if conf < calibration.threshold]
    if lower:
        assert first_settled_accuracy(max(lower)) < calibration.full_window_accuracy
    write_calibration(tmp_path, calibration)
    assert Settling.load(tmp_path).threshold == calibration.threshold
    assert Settling.load(tmp_path / "nowhere").threshold == float("inf")  # uncalibrated: full windows only


def test_detector_loads_from_a_checkpoint(small_checkpoint, policy_and_pre, episode):
    detector = LayerDetector.from_pretrained(small_checkpoint)
    policy, pre = policy_and_pre
    estimate = detector.update_flow(_flows(episode, 0), episode[OBS_STATE][0])
    np.testing.assert_allclose(estimate.probabilities, _model_on(policy, pre, episode, 0, 1), atol=1e-5)
    assert isinstance(detector.state_dict()["model.head.0.weight"], torch.Tensor)
