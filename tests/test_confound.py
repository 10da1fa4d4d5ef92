"""Recording order and session drift: the simulator's drift moves nuisance parameters only, the simulate
command orders and drifts its trials as asked, and the pre-contact probe tells a confounded recording."""

import dataclasses

import numpy as np
import pytest

from lerobot_densetact.cli.simulate import (
    SimulateConfig,
    SimulateDatasetConfig,
    recording_order,
    run_settings,
    session_positions,
    simulate,
    trial_sessions,
)
from lerobot_densetact.constants import RECORDED_STATE_FEATURES, STATE_FEATURES
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.eval.baseline import PRE_CONTACT_FEATURES, confound_probe, pre_contact_features
from lerobot_densetact.eval.metrics import pair_accuracy, pair_correct
from lerobot_densetact.sim import World
from lerobot_densetact.sim.materials import (
    RECORDING_SESSION_FIELDS,
    SESSION_DRIFT,
    WRENCH_BIAS_FRACTION,
    WRENCH_RANGE,
    drift_params,
    sample_params,
    sample_recording_session,
)
from lerobot_densetact.teleoperators.densetact_rub import DenseTactRubConfig

DRIFTED = {"friction_common", "gel_modulus_scale", "exposure", "wrench_bias"}


def test_drift_moves_only_the_nuisance_parameters_and_none_in_the_middle():
    params = sample_params(7)
    assert drift_params(params, 0.0) == params
    late = drift_params(params, 0.5)
    changed = {f.name for f in dataclasses.fields(params) if getattr(params, f.name) != getattr(late, f.name)}
    assert changed == DRIFTED
    # The gel softens and the LEDs dim as the session goes on, by the nominal halves at its end.
    np.testing.assert_allclose(
        np.divide(late.gel_modulus_scale, params.gel_modulus_scale), 1 + 0.5 * SESSION_DRIFT.gel_modulus
    )
    assert all(a < b for a, b in zip(late.exposure, params.exposure, strict=True))
    early = drift_params(params, -0.5)
    assert all(
        e < p < la for e, p, la in zip(early.wrench_bias, params.wrench_bias, late.wrench_bias, strict=True)
    )


def test_a_world_late_in_a_drifting_session_draws_the_drifted_parameters():
    plain = World("cloth", 2, seed=3, width=64, height=48)
    late = World("cloth", 2, seed=3, width=64, height=48, session_position=0.5)
    assert late.params == drift_params(plain.params, 0.5) != plain.params


def test_a_session_shares_its_nuisance_draws_and_each_trial_keeps_its_own():
    session = sample_recording_session(99)
    a, b = sample_params(1, session), sample_params(2, session)
    for name in set(RECORDING_SESSION_FIELDS) - {"gel_modulus_scale"}:
        assert getattr(a, name) == getattr(b, name) == getattr(session, name), name
    # The gels' modulus wanders a little from trial to trial within the session (WITHIN_SESSION_MODULUS).
    for trial in (a, b):
        ratio = np.divide(trial.gel_modulus_scale, session.gel_modulus_scale)
        assert np.all(np.abs(ratio - 1) < 0.05) and not np.all(ratio == 1)
    assert a.gel_modulus_scale != b.gel_modulus_scale
    # The trial's own draws are the ones it has in a session of its own.
    alone = sample_params(1)
    assert sample_params(1, None) == alone
    for name in ("friction_interface", "memory_scale", "placement_m", "noise_seed"):
        assert getattr(a, name) == getattr(alone, name) != getattr(b, name), name
    # Sessions differ as trials of sessions of their own do: another session, other draws.
    assert sample_recording_session(98).gel_modulus_scale != session.gel_modulus_scale
    assert World("cloth", 2, 1, width=64, height=48, recording_session=session).params == a


def config(**kw) -> SimulateConfig:
    return SimulateConfig(layers=[0, 1, 2], episodes_per_class=2, **kw)


def test_blocked_and_interleaved_orders_and_the_drift_across_them():
    assert recording_order(config()) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    order = recording_order(config(order="interleaved"))
    assert order == [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1)]
    positions = session_positions(config(order="interleaved", drift=2.0))
    assert positions[(0, 0)] == -1.0 and positions[(2, 1)] == 1.0
    assert [positions[t] for t in order] == sorted(positions.values())
    assert set(session_positions(config()).values()) == {0.0}  # no drift by default
    # A resumed run must be the same session: the order and drift are part of its settings.
    assert run_settings(config(order="interleaved", drift=1.0))["order"] == "interleaved"
    with pytest.raises(DenseTactError, match="--order"):
        config(order="shuffled")


def test_sessions_cut_the_recording_order_and_each_drifts_on_its_own():
    # Blocked, the classes fall into different sessions: a session's conditions follow the label.
    assert trial_sessions(config(sessions=2)) == {
        (0, 0): 0, (0, 1): 0, (1, 0): 0, (1, 1): 1, (2, 0): 1, (2, 1): 1
    }  # fmt: skip
    # Interleaved, every session holds every class.
    sessions = trial_sessions(config(order="interleaved", sessions=2))
    assert {k for (k, _), s in sessions.items() if s == 0} == {k for (k, _), s in sessions.items() if s == 1}
    positions = session_positions(config(sessions=2, drift=2.0))
    assert [positions[t] for t in recording_order(config())] == [-1.0, 0.0, 1.0, -1.0, 0.0, 1.0]
    assert len(set(trial_sessions(config()).values())) == 6  # without --sessions, each trial its own
    assert run_settings(config(sessions=3))["sessions"] == 3
    for bad in (-1, 7):
        with pytest.raises(DenseTactError, match="--sessions"):
            config(sessions=bad)


@pytest.mark.slow
def test_simulate_records_the_interleaved_order_with_its_drift(tmp_path):
    short = DenseTactRubConfig(idle_s=0.5, close_steps=20, rub_periods=1, release_s=0.2)

    def record(name: str, drift: float, sessions: int = 0):
        root = tmp_path / name
        cfg = SimulateConfig(
            dataset=SimulateDatasetConfig(
                repo_id="local/mix", root=root, video=False, num_image_writer_threads_per_camera=0
            ),
            layers=[0, 3],
            episodes_per_class=2,
            width=64,
            height=48,
            teleop=short,
            num_workers=1,
            order="interleaved",
            drift=drift,
            sessions=sessions,
        )
        return simulate(cfg), session_positions(cfg), recording_order(cfg)

    dataset, positions, order = record("drift", 4.0)
    plain, _, _ = record("plain", 0.0)
    tasks = [dataset.meta.episodes["tasks"][e][0] for e in range(dataset.num_episodes)]
    assert tasks == ["0 layers of cloth", "3 layers of cloth"] * 2
    # Before contact the wrench estimate reads its offset only: the drifted recording's is the plain one's
    # moved by the drift at each trial's place in the session, climbing from the first trial to the last.
    fz = RECORDED_STATE_FEATURES.index("tactile_left.fz")
    shifts = []
    for ds in (dataset, plain):
        state = np.asarray(ds.hf_dataset["observation.state"])
        episode = np.asarray(ds.hf_dataset["episode_index"])
        shifts.append([state[episode == e][:3, fz].mean() for e in range(4)])
    expected = [
        positions[t] * SESSION_DRIFT.wrench_bias * WRENCH_BIAS_FRACTION * WRENCH_RANGE[2] for t in order
    ]
    np.testing.assert_allclose(np.subtract(*shifts), expected, atol=1e-4)

    # In two sessions (the first two trials recorded, then the last two) the lighting and the cameras'
    # gain are the session's: before contact, the two frames of a session match to the sensor's noise, and
    # the sessions' do not.
    sessioned, _, _ = record("sessions", 0.0, sessions=2)
    episode = np.asarray(sessioned.hf_dataset["episode_index"])
    first = [
        float(np.mean([sessioned[int(i)]["observation.images.tactile_left"].numpy() for i in idx]) * 255)
        for idx in (np.flatnonzero(episode == e)[:3] for e in range(4))
    ]
    within = max(abs(first[0] - first[1]), abs(first[2] - first[3]))  # the noise's, about 0.01 of 255
    between = abs(first[0] + first[1] - first[2] - first[3]) / 2  # the sessions' exposure and LEDs
    assert within < 0.05 < 0.1 < between, first


def probe_data(rng, shift: float, n: int):
    labels = np.repeat(np.arange(4), n)
    # Free air: joints, currents and wrench offsets of a few 0.01; in a blocked recording the offsets climb
    # class by class.
    x = rng.normal(scale=0.05, size=(4 * n, len(STATE_FEATURES)))
    x[:, -6:] += 0.05 * shift * labels[:, None]
    return x, labels


@pytest.mark.slow
def test_the_pre_contact_probe_flags_a_drift_that_follows_the_classes_only():
    rng = np.random.default_rng(0)
    train_x, train_y = probe_data(rng, 1.0, 40)
    test_x, test_y = probe_data(rng, 1.0, 15)
    confounded = confound_probe(train_x, train_y, test_x, test_y, k=5)
    assert confounded["confounded"] and confounded["accuracy"] > 0.5 and confounded["chance"] == 0.25
    train_x, train_y = probe_data(rng, 0.0, 40)
    test_x, test_y = probe_data(rng, 0.0, 15)
    clean = confound_probe(train_x, train_y, test_x, test_y, k=5)
    assert not clean["confounded"]


def test_the_probe_stands_aside_when_the_first_frames_already_grasp():
    """Recordings trimmed to start at the grasp have no free-air frames: a probe there would read the stack."""
    rng = np.random.default_rng(1)
    train_x, train_y = probe_data(rng, 0.0, 40)
    test_x, test_y = probe_data(rng, 0.0, 15)
    fx = PRE_CONTACT_FEATURES.index("tactile_left.fx")
    train_x[:, fx] += 1.4
    test_x[:, fx] += 1.4
    probe = confound_probe(train_x, train_y, test_x, test_y, k=5)
    assert "skipped" in probe and not probe["confounded"] and "accuracy" not in probe


def test_pre_contact_features_are_the_first_frames_by_name():
    names = list(RECORDED_STATE_FEATURES)
    state = np.zeros((50, len(names)))
    state[:5, names.index("tactile_left.fx")] = 0.3
    state[5:, names.index("tactile_left.fx")] = 9.0  # contact: not the probe's business
    state[:, names.index("tactile_left.frame_interval_s")] = 7.0  # about the camera: left out
    features = pre_contact_features(state, names, n_frames=5)
    assert len(features) == len(STATE_FEATURES) and features.max() == pytest.approx(0.3)


def test_pair_correct_is_pair_accuracy_per_trial():
    labels = np.array([0, 1, 2, 3, 2, 3])
    probs = np.array(
        [
            [0.6, 0.4, 0, 0],
            [0.5, 0.5, 0, 0],
            [0, 0, 0.2, 0.8],
            [0, 0, 0.1, 0.9],
            [0, 0, 0.7, 0.3],
            [1, 0, 0, 0],
        ]
    )
    np.testing.assert_array_equal(pair_correct(labels, probs, (0, 1)), [1.0, 0.5])
    np.testing.assert_array_equal(pair_correct(labels, probs, (2, 3)), [0.0, 1.0, 1.0, 0.5])  # a tie: half
    assert pair_accuracy(labels, probs, (2, 3)) == (2.5, 4)
