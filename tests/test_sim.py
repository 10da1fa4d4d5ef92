"""Tests of the physical simulator (lerobot_densetact.sim): API, mechanics, physics trends, rendering."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from lerobot_densetact.sim import MATERIALS, MAX_LAYERS, SimMotor, Trial, World, simulate_trial
from lerobot_densetact.sim.materials import sample_params
from lerobot_densetact.sim.motor import RAD_PER_TICK, rad_to_ticks, ticks_to_rad
from lerobot_densetact.sim.trial import PHASE_RUB

REAL_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "densetact_real"
OPEN = (-0.9, 1.8, 0.9, -1.8)
FARNEBACK = (0.5, 2, 8, 2, 5, 1.1, 0)
# a trial with the paper's closing and rub, less idle time around them
SHORT = dict(rub_duration_s=8.0, idle_s=0.1, settle_s=0.4, open_s=0.2, hold_open_s=0.0)


def _arm(world: World) -> None:
    """What the robot writes: mode 5, P 600, I 0, D 500, 350 mA, torque on."""
    for m in world.motors:
        m.operating_mode = 5
        m.position_p_gain, m.position_i_gain, m.position_d_gain = 600, 0, 500
        m.current_limit = 350
        m.torque_enabled = True


def _shear_rate(trial: Trial) -> float:
    """Mean change of the chain's shear force between camera frames during the rub (N per frame)."""
    return float(np.abs(np.diff(trial.shear_trace[::10])).mean())


def _opening(trial: Trial) -> float:
    """Angle between the proximal joints (right - left, measured) at the start of the rub."""
    first = np.nonzero(trial.phase == PHASE_RUB)[0][0]
    return float(trial.joint_pos[first, 2] - trial.joint_pos[first, 0])


@pytest.fixture(scope="module")
def stats() -> dict:
    """Physics-only trials (no rendering), a few seeds per class, shortened rub."""
    out: dict = {}
    for material in ("cloth", "paper"):
        for layers in range(4):
            trials = [simulate_trial(material, layers, seed, render=False, **SHORT) for seed in range(5)]
            out[material, layers] = {
                "shear": np.array([_shear_rate(t) for t in trials]),
                "opening": np.array([_opening(t) for t in trials]),
            }
    return out


# --------------------------------------------------------------------------- API and determinism
def test_trial_arrays_and_determinism() -> None:
    kw = dict(width=64, height=48, rub_duration_s=2.0, settle_s=0.2)
    a = simulate_trial("cloth", 2, 7, **kw)
    b = simulate_trial("cloth", 2, 7, **kw)
    c = simulate_trial("cloth", 2, 8, **kw)
    t = len(a)
    assert t > 20 and a.t.shape == (t,)
    assert np.allclose(np.diff(a.t), 0.1)
    assert a.image_left.shape == (t, 48, 64, 3) and a.image_left.dtype == np.uint8
    assert a.image_right.shape == (t, 48, 64, 3)
    for name in ("joint_pos", "joint_cmd", "current"):
        assert getattr(a, name).shape == (t, 4)
    assert a.wrench_left.shape == (t, 6) and a.wrench_right.shape == (t, 6)
    for field in ("image_left", "image_right", "joint_pos", "joint_cmd", "current", "wrench_left", "t"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert not np.array_equal(a.wrench_left, c.wrench_left)
    assert not np.array_equal(a.image_left, c.image_left)
    # the measured positions are encoder ticks
    ticks = a.joint_pos / RAD_PER_TICK
    assert np.allclose(ticks, np.round(ticks), atol=1e-6)
    # the trial pressed (threshold reached) and opened again at the end
    assert a.closing_reached
    assert a.wrench_left[a.phase == PHASE_RUB, 0].min() > 0.5
    assert abs(a.wrench_left[-1, 0]) < 1e-9


def test_world_initial_state_and_step_carry() -> None:
    w = World("paper", 3, 1, width=64, height=48)
    assert len(w.motors) == 4 and all(isinstance(m, SimMotor) for m in w.motors)
    for m, q in zip(w.motors, OPEN, strict=True):
        assert not m.torque_enabled
        assert m.position_p_gain == 400 and m.position_i_gain == 0 and m.position_d_gain == 0
        assert m.current_limit == 1750 and m.goal_current == 1750
        assert m.present_position == rad_to_ticks(q)
        assert abs(ticks_to_rad(m.present_position) - q) < RAD_PER_TICK
    assert w.layers == 3 and w.time_s == 0.0
    assert w.normal_force == 0.0 and np.allclose(w.wrench("left"), 0.0)
    # many small steps add up exactly; torque off leaves the joints where they are
    for _ in range(1000):
        w.step(0.00037)
    assert w.time_s == pytest.approx(0.37, abs=1e-12)
    assert [m.present_position for m in w.motors] == [rad_to_ticks(q) for q in OPEN]
    assert all(m.present_current == 0 for m in w.motors)


def test_force_limited_grasp_is_stable_and_saturates() -> None:
    w = World("cloth", 1, 3, width=64, height=48)
    _arm(w)
    # a goal far beyond the contact: the fingers press until the proximal currents saturate
    goals = (0.3, 1.8, -0.3, -1.8)
    for m, q in zip(w.motors, goals, strict=True):
        m.goal_position = rad_to_ticks(q)
    w.step(3.0)
    assert w.normal_force > 1.4
    prox = [w.motors[0].present_current, w.motors[2].present_current]
    assert prox[0] == 350 and prox[1] == -350  # left closes with +current, right with -current
    angles = []
    for _ in range(100):
        w.step(0.005)
        angles.append([m.present_position for m in w.motors])
    angles = np.array(angles)
    assert np.ptp(angles, axis=0).max() <= 2  # settled: no oscillation beyond encoder dither
    assert all(abs(m.present_velocity) <= 2 for m in w.motors)
    # the proximal joints stop far short of the goal (the gels are in the way)
    assert rad_to_ticks(0.3) - w.motors[0].present_position > 400
    # the wrench: normal along x, pressing, and equal and opposite across the contact
    wl, wr = w.wrench("left"), w.wrench("right")
    assert wl[0] > 1.4 and wr[0] > 1.4 and wl[0] == pytest.approx(wr[0], rel=0.05)


def test_nominal_grasp_with_robot_gains_is_well_damped() -> None:
    w = World("cloth", 0, 0, width=64, height=48)
    _arm(w)
    target = (-0.45, 1.8, 0.45, -1.8)
    for m, q in zip(w.motors, target, strict=True):
        m.goal_position = rad_to_ticks(q)
    trace = []
    for _ in range(300):
        w.step(0.01)
        trace.append(w.motors[0].angle_rad)
    trace = np.array(trace)
    # monotonic approach (no overshoot-and-return beyond a tick) and a settled, force-limited contact
    assert np.all(np.diff(trace) > -RAD_PER_TICK)
    assert 0.2 < w.normal_force < 3.0


def test_remove_layer_mid_grasp() -> None:
    w = World("cloth", 2, 4, width=64, height=48)
    _arm(w)
    for m, q in zip(w.motors, (-0.46, 1.8, 0.46, -1.8), strict=True):
        m.goal_position = rad_to_ticks(q)
    w.step(2.0)
    before = w.normal_force
    w.remove_layer()
    assert w.layers == 1
    w.step(0.002)
    assert w.normal_force < before
    w.remove_layer()
    assert w.layers == 0
    with pytest.raises(ValueError, match="no layer"):
        w.remove_layer()


# --------------------------------------------------------------------------- physics trends
def test_shear_falls_with_layers_and_two_vs_three_is_closest(stats: dict) -> None:
    for material in ("cloth", "paper"):
        means = [stats[material, k]["shear"].mean() for k in range(4)]
        assert means[0] > means[1] > means[2] > means[3], (material, means)
        gaps = [means[k] - means[k + 1] for k in range(3)]
        assert gaps[2] == min(gaps), (material, gaps)


def test_paper_harder_to_tell_apart_than_cloth(stats: dict) -> None:
    def separation(material: str, k: int) -> float:
        a, b = stats[material, k]["shear"], stats[material, k + 1]["shear"]
        return (a.mean() - b.mean()) / (np.sqrt((a.var() + b.var()) / 2) + 1e-9)

    assert separation("paper", 1) < separation("cloth", 1)
    cloth_range = stats["cloth", 0]["shear"].mean() - stats["cloth", 3]["shear"].mean()
    paper_range = stats["paper", 0]["shear"].mean() - stats["paper", 3]["shear"].mean()
    assert paper_range < cloth_range


def test_closing_angle_grows_with_layers_but_overlaps(stats: dict) -> None:
    for material in ("cloth", "paper"):
        means = [stats[material, k]["opening"].mean() for k in range(4)]
        assert means[3] > means[0], (material, means)
        assert np.all(np.diff(means) > -RAD_PER_TICK / 2), (material, means)
        for k in range(3):
            a, b = stats[material, k]["opening"], stats[material, k + 1]["opening"]
            assert a.max() >= b.min(), (material, k)  # neighbouring classes overlap


def test_stick_slip_and_saturation_at_the_weakest_interface() -> None:
    w = World("cloth", 2, 5, width=64, height=48)
    _arm(w)
    closed = np.array([-0.45, 1.8, 0.45, -1.8])
    for m, q in zip(w.motors, closed, strict=True):
        m.goal_position = rad_to_ticks(q)
    w.step(1.5)
    shear, normal = [], []
    for i in range(1600):
        off = 0.12 * math.sin(2 * math.pi * i * 0.005 / 4.0)
        w.motors[1].goal_position = rad_to_ticks(closed[1] + off)
        w.motors[3].goal_position = rad_to_ticks(closed[3] + off)
        w.step(0.005)
        shear.append(w.shear_force)
        normal.append(w.normal_force)
    shear, normal = np.abs(np.array(shear)), np.array(normal)
    weak = w.stack.weakest()
    assert weak.kind == "material-material"
    assert np.all(shear <= weak.mu_s * normal + 1e-9)  # saturates at the weakest interface
    assert shear.max() > 0.8 * weak.mu_k * normal.mean()  # ... and reaches it
    assert weak.slips > 0 and w.slip_events == weak.slips


def test_nothing_reads_the_layer_count() -> None:
    # draws depend on the seed only
    assert sample_params(11) == World("cloth", 0, 11, width=64, height=48).params
    assert (
        World("cloth", 1, 11, width=64, height=48).params == World("paper", 4, 11, width=64, height=48).params
    )
    # sheets with no thickness, no compliance and friction too high to slip are physically absent: the
    # layer count must then change nothing at all, images included
    ghost = dataclasses.replace(
        MATERIALS["cloth"],
        name="ghost",
        thickness_m=0.0,
        compress_max=0.0,
        shear_modulus_pa=1e15,
        mu_s_gel=50.0,
        mu_k_gel=49.0,
        mu_s_self=50.0,
        mu_k_self=49.0,
    )
    kw = dict(width=64, height=48, rub_duration_s=2.0, settle_s=0.2)
    runs = [simulate_trial(ghost, k, 3, **kw) for k in (0, 1, 3)]
    # 0 layers is gel on gel (mu 2): it slips where the ghost does not, so compare 1 with 3 exactly
    for field in ("image_left", "image_right", "joint_pos", "current", "wrench_left", "wrench_right"):
        assert np.array_equal(getattr(runs[1], field), getattr(runs[2], field)), field


# --------------------------------------------------------------------------- rendering
def test_render_dome_pattern_and_contact_spot() -> None:
    w = World("cloth", 1, 2, width=256, height=192)
    free = w.render("left")
    assert free.shape == (192, 256, 3) and free.dtype == np.uint8
    gray = cv2.cvtColor(free, cv2.COLOR_RGB2GRAY)
    assert gray[:8, :8].max() == 0 and gray[-4:, -8:].max() == 0  # black outside the dome
    yy, xx = np.mgrid[0:192, 0:256]
    inside = np.hypot(xx - 0.51 * 256, yy - 0.57 * 192) < 0.3 * 192
    assert 50 < gray[inside].mean() < 160 and gray[inside].std() > 20  # bright, patterned dome
    assert not np.array_equal(w.render("left"), w.render("right"))
    _arm(w)
    for m, q in zip(w.motors, (-0.40, 1.8, 0.40, -1.8), strict=True):
        m.goal_position = rad_to_ticks(q)
    w.step(2.5)
    st = w.contact_state("left")
    assert st["normal_n"] > 1.0 and st["radius_m"] > 2e-3
    pressed = cv2.cvtColor(w.render("left"), cv2.COLOR_RGB2GRAY).astype(float)
    r = w._renderers["left"]
    cx = r.cx + r.r_img * (2 / math.pi) * st["theta_rad"]
    cy = r.cy + r.px_per_m * st["offset_m"]
    spot = np.hypot(xx - cx, yy - cy) < 0.6 * r.px_per_m * st["radius_m"]
    assert pressed[spot].mean() > gray[spot].mean() + 15  # the contact spot brightens


def test_rub_flow_falls_with_layers() -> None:
    flows = {}
    for layers in (0, 3):
        vals = []
        for seed in (0, 1):
            tr = simulate_trial(
                "cloth", layers, seed, width=256, height=192, rub_duration_s=4.0, settle_s=0.3
            )
            frames = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in tr.image_left[tr.rub()]]
            mags = []
            for a, b in zip(frames[:-1], frames[1:], strict=True):
                f = cv2.calcOpticalFlowFarneback(a, b, None, *FARNEBACK)
                mags.append(np.hypot(f[..., 0], f[..., 1]).mean())
            vals.append(np.mean(mags))
        flows[layers] = np.mean(vals)
    assert flows[0] > 1.3 * flows[3], flows


@pytest.mark.skipif(not REAL_DIR.is_dir(), reason="real DenseTact frames not available")
def test_rendered_frame_resembles_real_frame() -> None:
    cap = cv2.VideoCapture(str(REAL_DIR / "run_2_raw.avi"))
    ok, frame = cap.read()
    cap.release()
    assert ok
    real = cv2.cvtColor(cv2.resize(frame, (1024, 768), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    sim = World("cloth", 1, 0).render("left")

    def dome_radius(img: np.ndarray) -> float:
        return math.sqrt((cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) > 30).sum() / math.pi)

    assert dome_radius(sim) == pytest.approx(dome_radius(real), rel=0.12)
    g_real = cv2.cvtColor(real, cv2.COLOR_RGB2GRAY)
    g_sim = cv2.cvtColor(sim, cv2.COLOR_RGB2GRAY)
    assert g_sim.mean() == pytest.approx(g_real.mean(), rel=0.25)
    # blue on the left of the dome, red at the bottom, in both
    for img in (real, sim):
        left = img[380:420, 230:270].reshape(-1, 3).mean(0)
        bottom = img[680:720, 460:500].reshape(-1, 3).mean(0)
        assert left[2] > left[0] and bottom[0] > bottom[2]


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"material": "wood"}, r"allowed: \['cloth', 'paper'\]"),
        ({"layers": -1}, rf"0 to {MAX_LAYERS}"),
        ({"layers": MAX_LAYERS + 1}, rf"0 to {MAX_LAYERS}"),
        ({"width": 0}, "width"),
        ({"height": -5}, "height"),
        ({"physics_hz": 0.0}, "physics_hz"),
        ({"physics_hz": 100.0}, "physics_hz"),
    ],
)
def test_bad_world_input(kwargs: dict, match: str) -> None:
    args = {"material": "cloth", "layers": 1, "seed": 0, "width": 64, "height": 48} | kwargs
    with pytest.raises(ValueError, match=match):
        World(**args)


def test_bad_trial_and_call_input() -> None:
    with pytest.raises(ValueError, match="fps"):
        simulate_trial("cloth", 1, 0, fps=0.0, width=64, height=48)
    with pytest.raises(ValueError, match=r"allowed: \['cloth', 'paper'\]"):
        simulate_trial("silk", 1, 0, width=64, height=48)
    with pytest.raises(ValueError, match="0 to 5"):
        simulate_trial("paper", 9, 0, width=64, height=48)
    w = World("cloth", 1, 0, width=64, height=48)
    with pytest.raises(ValueError, match=r"\['left', 'right'\]"):
        w.render("middle")
    with pytest.raises(ValueError, match=r"\['left', 'right'\]"):
        w.wrench("up")
    with pytest.raises(ValueError, match="dt_s"):
        w.step(-1.0)
