"""Change detection: a sheet pulled out of the stack mid-rub is noticed from the motors within 1 s, a stack
left alone raises no alarm, and the streaming detector agrees with the batch statistic the benchmark uses."""

import numpy as np
import pytest

from lerobot_densetact.cameras.densetact import DenseTactCameraConfig
from lerobot_densetact.constants import (
    CURRENT_FEATURES,
    FLOW_SHAPE,
    POSITION_FEATURES,
    TACTILE_SENSORS,
    WRENCH_FEATURES,
)
from lerobot_densetact.detector import ChangeDetector, LayerDetector
from lerobot_densetact.detector.change import (
    SQUEEZE_CHANNELS,
    calibrate_frame_change,
    change_statistic,
    frame_distances,
)
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.policies.layer_classifier.pretrained import load_policy
from lerobot_densetact.protocol import PAPER
from lerobot_densetact.robots.densetact_gripper import (
    DenseTactGripper,
    DenseTactGripperConfig,
    DenseTactSimConfig,
)
from lerobot_densetact.sim.trial import simulate_trial
from lerobot_densetact.teleoperators.rubbing import DenseTactRub, DenseTactRubConfig

MOTORS = list(SQUEEZE_CHANNELS)
RUB, RELEASE = PAPER.phase_starts["rub"], PAPER.phase_starts["release"]
REMOVE_AT_S = 17.05  # 8.55 s into the paper's 16 s rub, inside the part the detector watches


def channels(trial) -> dict[str, np.ndarray]:
    """The trial's motor channels as the gripper reports them (degrees, mA, the wrench estimate)."""
    out = {n: np.degrees(trial.joint_pos[:, i]) for i, n in enumerate(POSITION_FEATURES)}
    out.update({n: trial.current[:, i] for i, n in enumerate(CURRENT_FEATURES)})
    out.update({n: trial.wrench_estimate[:, i] for i, n in enumerate(WRENCH_FEATURES)})
    return out


@pytest.fixture(scope="module")
def trials():
    """Two cloth stacks, each rubbed as it is and with a sheet pulled out (physics only, no images)."""
    out = {}
    for layers in (1, 2):
        for remove in (None, REMOVE_AT_S):
            out[layers, remove] = simulate_trial("cloth", layers, 7, render=False, remove_layer_at_s=remove)
    return out


def stream(detector: ChangeDetector, trial) -> list:
    ch = channels(trial)
    return [detector.update(np.array([ch[n][t] for n in detector.names])) for t in range(len(trial))]


def test_a_sheet_pulled_out_is_seen_within_a_second_and_an_unchanged_stack_is_not(trials):
    for layers in (1, 2):
        changed, same = trials[layers, REMOVE_AT_S], trials[layers, None]
        assert changed.layers_after == layers - 1 and same.layers_after is None
        assert changed.layer_removed_at_s == pytest.approx(REMOVE_AT_S)

        detector = ChangeDetector(MOTORS)
        seen = stream(detector, changed)
        change = seen[-1]
        assert change is not None and change.by == "joints", f"{layers}->{layers - 1}: no change seen"
        at_s = changed.t[change.frame]
        assert REMOVE_AT_S <= at_s < REMOVE_AT_S + 1.0, f"{layers}->{layers - 1} seen at {at_s} s"
        assert all(c is None for c, t in zip(seen, changed.t, strict=True) if t < REMOVE_AT_S)

        detector.reset()
        assert all(c is None for c in stream(detector, same)), f"false alarm on {layers} layer(s), unchanged"


def test_the_streaming_statistic_is_the_batch_one(trials):
    trial = trials[2, REMOVE_AT_S]
    detector = ChangeDetector(MOTORS)
    ch = channels(trial)
    values = np.stack([ch[n] for n in MOTORS], axis=1)
    streamed = []
    for row in values:
        detector.update(row)
        streamed.append(detector.statistic)
    batch = change_statistic(values, detector.period_frames, detector.quanta)
    defined = ~np.isnan(batch)
    assert defined.sum() > 150
    np.testing.assert_allclose(np.array(streamed)[defined], batch[defined], rtol=1e-9)


def test_only_the_rub_after_one_period_is_watched():
    detector = ChangeDetector(list(CURRENT_FEATURES))
    assert RUB + PAPER.rub_period_s < detector.first_frame / 10 < RELEASE
    assert detector.last_frame / 10 == pytest.approx(RELEASE)
    # A huge jump before the detector is armed (the closing) is no change of the stack.
    for t in range(detector.first_frame):
        detector.update(np.full(4, 0.0 if t < 60 else 300.0))
    assert detector.change is None


def test_missed_frames_leave_holes_not_false_alarms(trials):
    trial = trials[2, None]
    ch = channels(trial)
    detector = ChangeDetector(MOTORS)
    t = 0
    while t < len(trial):
        skip = 2 if t % 37 == 36 else 0  # now and then two frames are lost before this one
        t += skip
        if t >= len(trial):
            break
        detector.update(np.array([ch[n][t] for n in MOTORS]), steps=1 + skip)
        t += 1
    assert detector.change is None
    assert detector._frames == len(trial)


def test_a_material_without_a_calibration_is_refused():
    with pytest.raises(ValueError, match="No change calibration for 'felt'.*ChangeCalibration"):
        ChangeDetector(list(SQUEEZE_CHANNELS), material="felt")


def test_a_removal_outside_the_rub_or_from_nothing_is_refused():
    with pytest.raises(ValueError, match="outside the rub"):
        simulate_trial("cloth", 2, 0, render=False, remove_layer_at_s=RUB - 1.0)
    with pytest.raises(ValueError, match="layers=0"):
        simulate_trial("cloth", 0, 0, render=False, remove_layer_at_s=RUB + 6.0)


@pytest.fixture(scope="module")
def rendered():
    """A three-sheet cloth stack, rubbed as it is and with one sheet pulled out, with its tactile frames at
    the size the frame distance was calibrated on (bench_change.py)."""
    return {
        remove: simulate_trial("cloth", 3, 11, width=128, height=96, remove_layer_at_s=remove)
        for remove in (None, REMOVE_AT_S)
    }


def test_the_tactile_frames_see_a_sheet_pulled_out_where_the_joints_barely_move(rendered):
    """3 -> 2 sheets is the hardest change for the joints (1 or 2 encoder ticks); the frames see it."""
    changed, same = rendered[REMOVE_AT_S], rendered[None]
    frames_only = ChangeDetector([])
    for t in range(len(changed)):
        frames_only.update(None, {"left": changed.image_left[t], "right": changed.image_right[t]})
    change = frames_only.change
    assert change is not None and change.by == "tactile images"
    assert REMOVE_AT_S <= changed.t[change.frame] < REMOVE_AT_S + 1.0
    frames_only.reset()
    scores = []
    for t in range(len(same)):
        frames_only.update(None, {"left": same.image_left[t], "right": same.image_right[t]})
        scores.append(frames_only.frame_statistic)
    assert frames_only.change is None, f"false alarm, score {np.nanmax(scores):.2f}"
    # The streamed score is the batch distance the benchmark calibrates on.
    batch = np.fmax(
        frame_distances(same.image_left, frames_only.period_frames),
        frame_distances(same.image_right, frames_only.period_frames),
    )
    batch = (batch - frames_only.frame_centre) / frames_only.frame_spread
    defined = ~np.isnan(batch)
    np.testing.assert_allclose(np.array(scores)[defined], batch[defined], rtol=1e-5)


def test_frame_calibration_is_the_unchanged_trials_largest_score():
    rng = np.random.default_rng(0)
    distances = [rng.normal(1.0, 0.2, 100) for _ in range(4)]
    masks = [np.arange(100) >= 50 for _ in distances]
    centre, spread, threshold = calibrate_frame_change(distances, masks)
    armed = np.concatenate([d[50:] for d in distances])
    assert centre == pytest.approx(np.median(armed)) and spread == pytest.approx(armed.std())
    assert threshold == pytest.approx((armed.max() - centre) / spread)
    with pytest.raises(ValueError, match="No armed frames"):
        calibrate_frame_change(distances, [np.zeros(100, bool) for _ in distances])


def test_the_layer_detector_reports_the_change_and_unsettles(small_checkpoint, trials):
    policy, pre = load_policy(small_checkpoint)
    detector = LayerDetector(policy, pre)
    trial = trials[2, REMOVE_AT_S]
    ch = channels(trial)
    flows = {s: np.zeros(FLOW_SHAPE, np.float32) for s in TACTILE_SENSORS}
    by_name = {**ch, **{n: np.full(len(trial), 0.1) for n in detector.state_names if n not in ch}}
    estimates = []
    for t in range(len(trial)):
        state = np.array([by_name[n][t] for n in detector.state_names], np.float32)
        estimates.append(detector.update_flow(flows, state, motors={n: ch[n][t] for n in ch}))
    first = next(i for i, e in enumerate(estimates) if e.changed)
    assert REMOVE_AT_S <= trial.t[first] < REMOVE_AT_S + 1.0
    assert estimates[first].changed_at == first
    assert all(e.changed and not e.settled for e in estimates[first:])
    assert not any(e.changed for e in estimates[:first])

    detector.reset()
    assert not detector.update_flow(flows, state, motors={n: ch[n][0] for n in ch}).changed
    with pytest.raises(DenseTactError, match="first frame had"):
        detector.update_flow(flows, state, motors={n: ch[n][1] for n in CURRENT_FEATURES})


@pytest.mark.parametrize("remove_at_s", [REMOVE_AT_S, None])
def test_a_sheet_pulled_out_under_the_real_gripper_is_seen(tmp_path, remove_at_s):
    """The whole robot stack in lockstep (driver, virtual bus, cameras), `--robot.sim.remove_layer_at_s`
    pulling a sheet out mid-rub, the change detector fed what get_observation() returns; the same trial
    without it raises no alarm."""
    camera = {"width": 64, "height": 48, "fps": 10}
    config = DenseTactGripperConfig(
        port="sim",
        calibration_dir=tmp_path,
        tactile_left=DenseTactCameraConfig(**camera),
        tactile_right=DenseTactCameraConfig(**camera),
        sim=DenseTactSimConfig(
            lockstep=True, material="paper", layers=2, seed=0, remove_layer_at_s=remove_at_s
        ),
    )
    robot = DenseTactGripper(config)
    robot.connect()
    detector = ChangeDetector(list(SQUEEZE_CHANNELS), material="paper")
    try:
        teleop = DenseTactRub(DenseTactRubConfig())
        teleop.clock = robot.sim.now
        teleop.start_trial()
        times = []
        for _ in range(round(teleop.protocol.trial_s * 10)):
            times.append(robot.sim.world.time_s)
            observation = robot.get_observation()
            detector.update(np.array([observation[n] for n in SQUEEZE_CHANNELS]))
            robot.send_action(teleop.get_action())
            robot.sim.advance(0.1)
        assert robot.sim.removed == (remove_at_s is not None)
        assert robot.sim.world.layers == (1 if remove_at_s is not None else 2)
    finally:
        robot.disconnect()
    if remove_at_s is None:
        assert detector.change is None, f"false alarm at {times[detector.change.frame]} s"
        return
    assert detector.change is not None, "the sheet pulled out was not seen"
    assert REMOVE_AT_S <= times[detector.change.frame] < REMOVE_AT_S + 1.0
