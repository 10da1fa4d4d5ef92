"""Tests of the physical simulator (lerobot_densetact.sim): API, mechanics, physics trends, rendering."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from lerobot_densetact.constants import MAX_LAYERS, OPEN_POSE_RAD
from lerobot_densetact.protocol import RUB_TEST
from lerobot_densetact.sim import MATERIALS, SimMotor, SimulatedTrial, World, simulate_trial
from lerobot_densetact.sim.materials import (
    AREA_LOSS_AT_SLIP,
    REFERENCE_SPEED,
    SLIDE_SPEED,
    Friction,
    Stack,
    sample_params,
)
from lerobot_densetact.sim.motor import RAD_PER_TICK, rad_to_ticks, ticks_to_rad
from lerobot_densetact.sim.trial import PHASE_RUB

REAL_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "densetact_real"
OPEN = OPEN_POSE_RAD
FARNEBACK = (0.5, 2, 8, 2, 5, 1.1, 0)
# a trial with the paper's closing and rub, less idle time around them
SHORT = dict(rub_duration_s=4.0, idle_s=0.1, open_s=0.2, hold_open_s=0.0)


def _arm(world: World) -> None:
    """What the robot writes: mode 5, P 600, I 0, D 500, 350 mA, torque on."""
    for m in world.motors:
        m.operating_mode = 5
        m.position_p_gain, m.position_i_gain, m.position_d_gain = 600, 0, 500
        m.current_limit = 350
        m.torque_enabled = True


def _opening(trial: SimulatedTrial) -> float:
    """Angle between the proximal joints (right - left, measured) at the start of the rub."""
    first = np.nonzero(trial.phase == PHASE_RUB)[0][0]
    return float(trial.joint_pos[first, 2] - trial.joint_pos[first, 0])


def _rub(world: World, periods: float = 1.0, period_s: float = 4.0, close: float = -0.40) -> dict:
    """Grasp by position at ``close`` (a current-limited grasp of ~1.6 N), then the paper's distal rub.

    Returns the chain's shear, the interfaces' summed slip rate, the normal force, the gels' partial-slip
    gains and the interfaces' strengths every 10 ms of the rub, the slip events during it and the world.
    """
    _arm(world)
    for m, q in zip(world.motors, (close, 1.8, -close, -1.8), strict=True):
        m.goal_position = rad_to_ticks(q)
    world.step(2.0)
    shear, slip, normal, gain, strength = [], [], [], [], []
    events0 = world.slip_events
    for i in range(int(round(periods * period_s / 0.01))):
        off = 0.12 * math.sin(2 * math.pi * i * 0.01 / period_s)
        world.motors[1].goal_position = rad_to_ticks(1.8 + off)
        world.motors[3].goal_position = rad_to_ticks(-1.8 + off)
        world.step(0.01)
        shear.append(world.shear_force)
        slip.append(world.slip_speed)
        normal.append(world.normal_force)
        gain.append(world.partial_slip_gain)
        strength.append([i.strength for i in world.stack.interfaces])
    return {
        "shear": np.array(shear),
        "slip": np.array(slip),
        "normal": np.array(normal),
        "gain": np.array(gain),
        "strength": np.array(strength),
        "events": world.slip_events - events0,
        "world": world,
    }


@pytest.fixture(scope="module")
def rubs() -> dict:
    """One rub period of every class, three paired seeds, physics only."""
    return {
        (material, layers, seed): _rub(World(material, layers, seed, width=64, height=48))
        for material in ("cloth", "paper")
        for layers in range(4)
        for seed in range(3)
    }


@pytest.fixture(scope="module")
def stats() -> dict:
    """Closing angles of whole trials (the paper's protocol, shortened rub), a few seeds per class."""
    out: dict = {}
    for material in ("cloth", "paper"):
        for layers in range(4):
            trials = [simulate_trial(material, layers, seed, render=False, **SHORT) for seed in range(4)]
            out[material, layers] = {"opening": np.array([_opening(t) for t in trials])}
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
def test_bare_gels_stick_and_one_sheet_slides(rubs: dict) -> None:
    for material in ("cloth", "paper"):
        for seed in range(3):
            bare, one = rubs[material, 0, seed], rubs[material, 1, seed]
            assert np.mean(bare["slip"] > SLIDE_SPEED) == 0.0  # gel on gel (mu0 1.5) never slides
            assert np.mean(one["slip"] > SLIDE_SPEED) > 0.2, (material, seed)
            # the sliding sheet caps the shear below what the bare gels carry
            assert np.sqrt(np.mean(one["shear"] ** 2)) < 0.9 * np.sqrt(np.mean(bare["shear"] ** 2))


def test_shear_falls_with_layers_and_paper_is_harder_to_tell_apart(rubs: dict) -> None:
    def rms(material: str, layers: int) -> np.ndarray:
        return np.array([np.sqrt(np.mean(rubs[material, layers, s]["shear"] ** 2)) for s in range(3)])

    for material in ("cloth", "paper"):
        means = [rms(material, k).mean() for k in range(4)]
        assert means[0] > means[1] > means[2] >= 0.9 * means[3], (material, means)
    # paper on paper (mu0 0.35) is closer to gel on paper (0.52) than silk on silk (0.20) to gel on silk
    assert (rms("paper", 2) / rms("paper", 1)).mean() > (rms("cloth", 2) / rms("cloth", 1)).mean() + 0.1


def test_every_interface_slips_by_its_own_law(rubs: dict) -> None:
    # one sheet between two rate-strengthening gel contacts: both interfaces share the slip, so the sheet
    # is dragged partway by each gel
    shared = [rubs["cloth", 1, s]["world"].stack.interfaces for s in range(3)]
    assert sum(min(abs(i[0].slip_m), abs(i[1].slip_m)) > 0.1e-3 for i in shared) >= 2
    # velocity-weakening silk on silk takes the slip of a thicker stack: the gel contacts stay put
    for layers in (2, 3):
        for s in range(3):
            ifs = rubs["cloth", layers, s]["world"].stack.interfaces
            total = sum(abs(i.slip_m) for i in ifs)
            gel = abs(ifs[0].slip_m) + abs(ifs[-1].slip_m)
            assert total > 1e-3 and gel < 0.01 * total, (layers, s, [i.slip_m for i in ifs])
    # the shear is what the rate-and-state law needs for the interfaces to slip at the summed rate seen
    w = rubs["paper", 1, 0]["world"]
    f, n = abs(w.shear_force), w.normal_force
    law = sum(
        2 * REFERENCE_SPEED * math.exp(-i.strength / i.friction.a) * math.sinh(f / (i.friction.a * n))
        for i in w.stack.interfaces
    )
    assert law == pytest.approx(w.slip_speed, rel=0.05, abs=1e-9)


def _cattaneo_mindlin_gain(r: np.ndarray) -> np.ndarray:
    """A Hertz contact's tangential displacement over its linear value under a shear of ``r`` times mu P,
    from the traction itself (Cattaneo 1938, Mindlin 1949): over mu p0, sqrt(1 - x^2) less sqrt(k^2 - x^2)
    inside the stick radius k (radii over a), whose integral sets Q / (mu P) and so k; the
    displacement grows as 1 - k^2. The contact area's loss under shear (AREA_LOSS_AT_SLIP r^2, Sahli et al.
    2018) raises the compliance as 1/a."""
    x = np.linspace(0.0, 1.0, 20001)

    def load(k: float) -> float:  # Q / (mu P): 3 times the traction's moment, 1 when nothing sticks
        q = np.sqrt(1.0 - x**2) - np.sqrt(np.clip(k**2 - x**2, 0.0, None))
        return 3.0 * float(np.sum(0.5 * (q[1:] * x[1:] + q[:-1] * x[:-1]) * np.diff(x)))

    out = []
    for ri in np.atleast_1d(r):
        lo, hi = 0.0, 1.0  # load falls from 1 to 0 as the stick radius k grows from 0 to a
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if load(mid) > ri else (lo, mid)
        k = 0.5 * (lo + hi)
        out.append(1.5 * (1.0 - k**2) / ri / math.sqrt(1.0 - AREA_LOSS_AT_SLIP * ri**2))
    return np.array(out)


def test_each_gel_slips_partially_by_the_friction_it_touches(rubs: dict) -> None:
    # The sheets are 40-1600 times stiffer in plane than the gel at the contact's scale, so the slip annulus
    # opens at each gel's own contact, whatever interface slides: the gel's local displacement is Mindlin's
    # under the gel-on-sheet friction even where sheet on sheet takes the slip.
    for material in ("cloth", "paper"):
        for layers in (1, 2, 3):
            for s in range(3):
                run = rubs[material, layers, s]
                f, n = np.abs(run["shear"]), run["normal"]
                busy = f > 0.3 * f.max()  # away from the reversals, where r -> 0 is ill-conditioned
                for side, k in ((0, 0), (1, layers)):
                    r = np.minimum(f[busy] / (run["strength"][busy, k] * n[busy]), 0.999)
                    expected = _cattaneo_mindlin_gain(r[::10])
                    assert run["gain"][busy, side][::10] == pytest.approx(expected, rel=0.01), (
                        material,
                        layers,
                    )
    # Silk on silk (mu0 0.20) slides far below gel on silk (0.56): the gels stay near their linear
    # compliance (r ~ 0.35, a gain near 1.07). The weakest interface's friction would put them at the onset
    # of full slip (a gain of 1.5 and more), overstating the gels' motion.
    for layers in (2, 3):
        run = rubs["cloth", layers, 0]
        f, n = np.abs(run["shear"]), run["normal"]
        busy = f > 0.5 * f.max()
        assert run["gain"][busy].mean() < 1.12
        weakest = np.minimum(f[busy] / (run["strength"][busy].min(axis=1) * n[busy]), 0.999)
        assert _cattaneo_mindlin_gain(weakest[::10]).mean() > 1.4
    # One sheet slides on a gel: that gel's own annulus reaches the onset of full slip.
    assert rubs["cloth", 1, 0]["gain"].max() > 1.5


def test_stick_slip_comes_from_the_aged_contact() -> None:
    def peak_over_plateau(run: dict) -> float:
        shear = np.abs(run["shear"])
        return float(shear.max() / np.median(shear[shear > 0.5 * shear.max()]))

    paper = MATERIALS["paper"]
    aged = _rub(World(paper, 2, 1, width=64, height=48))
    # the contact aged under the grasp breaks away above the level at which it then slides, and the chain
    # (joints' inertia, gels' stiffness) releases the difference in a dynamic slip
    assert aged["events"] >= 1
    assert peak_over_plateau(aged) > 1.2
    # without the state effect (b = 0) there is no peak to release: no dynamic slip
    ageless = dataclasses.replace(
        paper, name="paper_without_aging", on_self=dataclasses.replace(paper.on_self, b=0.0)
    )
    flat = _rub(World(ageless, 2, 1, width=64, height=48))
    assert flat["events"] == 0
    assert peak_over_plateau(flat) < peak_over_plateau(aged) - 0.1


def test_three_layers_are_not_two(rubs: dict) -> None:
    for material in ("cloth", "paper"):
        for s in range(3):
            a, b = rubs[material, 2, s]["shear"], rubs[material, 3, s]["shear"]
            assert np.sqrt(np.mean((b - a) ** 2)) >= 0.01 * np.sqrt(np.mean(a**2)), (material, s)


def test_closing_angle_grows_with_layers_but_overlaps(stats: dict) -> None:
    for material in ("cloth", "paper"):
        means = [stats[material, k]["opening"].mean() for k in range(4)]
        assert means[3] > means[0], (material, means)
        assert np.all(np.diff(means) > -RAD_PER_TICK / 2), (material, means)
        # about the stack's thickness through the finger geometry: ~1 mrad a layer per finger
        per_layer_per_finger = (means[3] - means[0]) / 3 / 2
        assert 0.3e-3 < per_layer_per_finger < 2e-3, (material, per_layer_per_finger)
        for k in range(3):
            a, b = stats[material, k]["opening"], stats[material, k + 1]["opening"]
            assert a.max() >= b.min(), (material, k)  # neighbouring classes overlap


def test_paper_resists_tilt_and_silk_does_not() -> None:
    paper, silk = MATERIALS["paper"], MATERIALS["cloth"]
    assert silk.bending_stiffness_nm < 0.02 * paper.bending_stiffness_nm
    params = sample_params(0)
    assert Stack(paper, 3, params).bending_stiffness_nm_per_rad == pytest.approx(
        3 * Stack(paper, 1, params).bending_stiffness_nm_per_rad
    )
    # it loads the joints: the same rub of three sheets with and without their bending stiffness
    limp = dataclasses.replace(paper, name="limp_paper", bending_stiffness_nm=0.0)
    stiff_run = _rub(World(paper, 3, 2, width=64, height=48), periods=0.5)
    limp_run = _rub(World(limp, 3, 2, width=64, height=48), periods=0.5)
    currents = [[m.current_ma for m in r["world"].motors] for r in (stiff_run, limp_run)]
    assert not np.allclose(currents[0], currents[1])


def test_grazing_contact_stays_physical() -> None:
    # rub_test.py's position grasp stops 0.05 rad short of +-0.45 rad, where the bare gels barely touch here:
    # a light contact, where one e-fold of slip rate is a micronewton of shear, must stay bounded by friction
    tr = simulate_trial("cloth", 1, 0, protocol=RUB_TEST, render=False)
    assert np.all(np.isfinite(tr.shear_trace)) and np.all(np.isfinite(tr.wrench_left))
    fx, fy = tr.wrench_left[:, 0], tr.wrench_left[:, 1]
    assert np.all(np.abs(fy) <= 2.0 * np.maximum(fx, 0.0) + 1e-9)


def test_wrench_estimate_errs_on_every_axis() -> None:
    w = World("cloth", 1, 5, width=64, height=48)
    _arm(w)
    for m, q in zip(w.motors, (-0.40, 1.8, 0.40, -1.8), strict=True):
        m.goal_position = rad_to_ticks(q)
    w.step(2.0)
    true = w.wrench("left")
    assert true[2] == 0.0  # the planar model has no out-of-plane force ...
    est = np.array([w.estimated_wrench() for _ in range(50)])
    assert np.all(est.std(axis=0) > 0)  # ... but no estimated axis is constant
    assert np.all(np.abs(est.mean(axis=0) - true) > 0)
    assert abs(est[:, 0].mean() - true[0]) < 0.1 * true[0]  # and the normal force stays close


def test_nothing_reads_the_layer_count() -> None:
    # draws depend on the seed only
    assert sample_params(11) == World("cloth", 0, 11, width=64, height=48).params
    assert (
        World("cloth", 1, 11, width=64, height=48).params == World("paper", 4, 11, width=64, height=48).params
    )
    # sheets with no thickness, no compliance and friction too high to slip are physically absent: the
    # layer count must then change nothing at all, images included
    stuck = Friction(mu0=50.0, a=0.02, b=0.01, dc_m=10e-6)
    ghost = dataclasses.replace(
        MATERIALS["cloth"],
        name="ghost",
        thickness_m=0.0,
        compress_max=0.0,
        shear_modulus_pa=1e15,
        bending_stiffness_nm=0.0,
        on_gel=stuck,
        on_self=stuck,
    )
    kw = dict(width=64, height=48, rub_duration_s=2.0, settle_s=0.2)
    runs = [simulate_trial(ghost, k, 3, **kw) for k in (0, 1, 3)]
    # 0 layers is gel on gel (mu0 1.5): it creeps where the ghost does not, so compare 1 with 3 exactly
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
    cx, cy = r.spot_centre(st)
    spot = np.hypot(xx - cx, yy - cy) < 0.6 * r.px_per_m * st["radius_m"]
    assert pressed[spot].mean() > gray[spot].mean() + 15  # the contact spot brightens


@pytest.mark.slow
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
