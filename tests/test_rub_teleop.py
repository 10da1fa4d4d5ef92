"""The scripted trial: its phases, and how it finds episode starts inside `lerobot-record`'s loop."""

import math

import numpy as np
import pytest

from lerobot_densetact.teleoperators.rubbing import DenseTactRub, DenseTactRubConfig, trial_pose


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def record_loop(teleop: DenseTactRub, dataset, single_task: str, start_episode_t: float, clock, steps: int):
    """Shaped like `lerobot.scripts.lerobot_record.record_loop` where it calls the teleoperator."""
    actions = []
    for _ in range(steps):
        actions.append(teleop.get_action())
        clock.t += 0.1
    return actions


def test_trial_phases_follow_the_paper():
    cfg = DenseTactRubConfig()
    assert cfg.trial_s == pytest.approx(1.0 + 7.5 + 16.0 + 1.0)
    np.testing.assert_allclose(trial_pose(cfg, 0.5), cfg.open_pose)
    mid_close = trial_pose(cfg, cfg.settle_s + cfg.close_s / 2)
    assert cfg.open_pose[0] < mid_close[0] < cfg.close_pose[0]  # left proximal closes upward
    assert cfg.open_pose[2] > mid_close[2] > cfg.close_pose[2]  # right proximal closes downward
    rub_start = cfg.settle_s + cfg.close_s
    quarter = trial_pose(cfg, rub_start + cfg.rub_period_s / 4)  # sin peaks a quarter period in
    np.testing.assert_allclose(quarter[[1, 3]], np.asarray(cfg.close_pose)[[1, 3]] + 0.12, atol=1e-9)
    np.testing.assert_allclose(quarter[[0, 2]], np.asarray(cfg.close_pose)[[0, 2]])
    np.testing.assert_allclose(trial_pose(cfg, cfg.trial_s + 5), cfg.open_pose)


def test_closing_moves_in_the_papers_150_steps():
    cfg = DenseTactRubConfig()
    times = cfg.settle_s + np.arange(0, cfg.close_s, 0.01)
    left = {round(trial_pose(cfg, t)[0], 9) for t in times}
    assert len(left) == cfg.close_steps


def test_actions_are_degrees_of_the_four_joints():
    teleop = DenseTactRub(DenseTactRubConfig())
    action = teleop.get_action()
    assert list(action) == ["left_proximal.pos", "left_distal.pos", "right_proximal.pos", "right_distal.pos"]
    assert action["left_proximal.pos"] == pytest.approx(math.degrees(-0.9))


def test_every_recording_loop_restarts_the_trial_and_resets_hold_it_open():
    clock = FakeClock()
    teleop = DenseTactRub(DenseTactRubConfig())
    teleop.clock = clock
    steps = 120  # 12 s: stops mid-rub, like an episode cut short
    first = record_loop(teleop, object(), "2 layers of cloth", 1.0, clock, steps)
    reset = record_loop(teleop, None, "2 layers of cloth", 2.0, clock, 30)
    # A re-recorded episode is just the next recording loop.
    second = record_loop(teleop, object(), "2 layers of cloth", 3.0, clock, steps)
    # Each episode holds the trial from its first frame (up to one closing step of clock rounding).
    np.testing.assert_allclose(
        [list(a.values()) for a in first], [list(a.values()) for a in second], atol=math.degrees(0.55 / 150)
    )
    open_pose = teleop.config.open_pose
    assert all(a["left_proximal.pos"] == pytest.approx(math.degrees(open_pose[0])) for a in reset)
    assert first[-1]["left_proximal.pos"] > first[0]["left_proximal.pos"] + 10  # it did close


def test_a_task_that_is_no_label_stops_recording_before_the_first_frame():
    teleop = DenseTactRub(DenseTactRubConfig())
    with pytest.raises(ValueError, match="2 layers of cloth"):
        record_loop(teleop, object(), "pick up the towel", 1.0, FakeClock(), 1)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="4 angles"):
        DenseTactRubConfig(open_pose=[0.0, 1.0])
