"""One whole grasp-and-rub trial with the paper's parameters, recorded at the camera rate."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .materials import Material, TrialParams
from .motor import MODE_CURRENT_POSITION, RAD_PER_TICK, rad_to_ticks
from .world import CLOSE_TARGET_RAD, OPEN_POSE_RAD, World, check_positive

# Phases of a trial, as recorded in ``Trial.phase``.
PHASE_IDLE, PHASE_CLOSING, PHASE_SETTLE, PHASE_RUB, PHASE_OPENING = 0, 1, 2, 3, 4
PHASE_NAMES = ("idle", "closing", "settle", "rub", "opening")


@dataclass
class Trial:
    """Arrays at the camera rate (T frames) and what the trial drew and did.

    ``joint_pos`` is measured (the encoders, quantised to ticks), ``joint_cmd`` the commanded positions
    as the script computed them (rad, before the bus quantises them to ticks: what the paper logged).
    ``current`` is Present_Current (mA). ``wrench_*`` are the true wrenches (see :meth:`World.wrench`).
    Images are empty arrays (T, 0, 0, 3) when the trial was run with ``render=False``.
    """

    material: str
    layers: int
    seed: int
    t: np.ndarray
    image_left: np.ndarray
    image_right: np.ndarray
    joint_pos: np.ndarray
    joint_cmd: np.ndarray
    current: np.ndarray
    wrench_left: np.ndarray
    wrench_right: np.ndarray
    phase: np.ndarray
    params: TrialParams
    closed_cmd: np.ndarray  # the command at which closing stopped (rad)
    closing_steps: int  # how many 50 ms closing steps were taken
    closing_reached: bool  # whether the running mean reached the threshold
    force_threshold: float
    fps: float
    physics_hz: float
    shear_trace: np.ndarray = field(default_factory=lambda: np.zeros(0))  # chain shear at 1 kHz, rub only
    slip_events: int = 0

    def __len__(self) -> int:
        return len(self.t)

    def rub(self) -> np.ndarray:
        """Boolean mask of the frames recorded during the rub."""
        return self.phase == PHASE_RUB


def simulate_trial(
    material: str | Material,
    layers: int,
    seed: int,
    *,
    width: int = 1024,
    height: int = 768,
    fps: float = 10.0,
    physics_hz: float = 1000.0,
    force_threshold: float = 1.4,
    render: bool = True,
    rub_amplitude_rad: float = 0.12,
    rub_period_s: float = 4.0,
    rub_duration_s: float = 16.0,
    closing_steps: int = 150,
    closing_step_s: float = 0.05,
    running_mean: int = 20,
    idle_s: float = 0.5,
    settle_s: float = 1.0,
    open_s: float = 1.0,
    hold_open_s: float = 0.5,
    control_dt_s: float = 0.01,
    compression: str = "fast",
) -> Trial:
    """Run one trial: open, close to the force threshold, rub the distal joints, open.

    The script does what the paper's does: Operating_Mode 5, P 600, I 0, D 500, current limit 350 mA,
    torque on; hold the open pose [-0.9, 1.8, 0.9, -1.8]; step the proximal joints linearly towards
    [-0.35, 0.35] in at most ``closing_steps`` steps of ``closing_step_s``, reading the calibrated (left)
    sensor's normal force once a step and stopping when the mean of the last ``running_mean`` readings
    reaches ``force_threshold``; wait ``settle_s``; add ``rub_amplitude_rad * sin(2 pi t / rub_period_s)``
    to both distal commands (same sign on both motors: the fingers are mirrored, so the tips move in
    opposite directions and rub the stack) for ``rub_duration_s``, updating the goals every
    ``control_dt_s``; then return to the open pose over ``open_s``.

    The force reading is the true Fx seen through the trial's estimator error (gain, offset, noise: see
    :func:`~lerobot_densetact.sim.materials.sample_params`), as the paper's threshold was judged on the
    image-to-wrench network's output.
    """
    check_positive("fps", fps)
    check_positive("force_threshold", force_threshold)
    world = World(material, layers, seed, width, height, physics_hz, compression=compression)
    p = world.params
    est_rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0xF0,)))
    for m in world.motors:
        m.operating_mode = MODE_CURRENT_POSITION
        m.position_p_gain, m.position_i_gain, m.position_d_gain = 600, 0, 500
        m.current_limit = 350
        m.torque_enabled = True
    cmd = np.array(OPEN_POSE_RAD, dtype=np.float64)

    rec: dict[str, list] = {k: [] for k in ("t", "il", "ir", "pos", "cmd", "cur", "wl", "wr", "phase")}
    state = {"now": 0.0, "k": 0, "phase": PHASE_IDLE}

    def write(c: np.ndarray) -> None:
        cmd[:] = c
        for m, v in zip(world.motors, c, strict=True):
            m.goal_position = rad_to_ticks(float(v))

    def capture() -> None:
        rec["t"].append(world.time_s)
        if render:
            rec["il"].append(world.render("left"))
            rec["ir"].append(world.render("right"))
        rec["pos"].append([(m.present_position - 2048) * RAD_PER_TICK for m in world.motors])
        rec["cmd"].append(cmd.copy())
        rec["cur"].append([m.present_current for m in world.motors])
        rec["wl"].append(world.wrench("left"))
        rec["wr"].append(world.wrench("right"))
        rec["phase"].append(state["phase"])

    def run_until(t_end: float) -> None:
        while True:
            t_frame = state["k"] / fps
            if t_frame <= t_end + 1e-9:
                world.step(max(0.0, t_frame - state["now"]))
                state["now"] = max(state["now"], t_frame)
                capture()
                state["k"] += 1
            else:
                world.step(max(0.0, t_end - state["now"]))
                state["now"] = max(state["now"], t_end)
                return

    write(np.array(OPEN_POSE_RAD))
    run_until(idle_s)

    # ---- closing
    state["phase"] = PHASE_CLOSING
    start = np.array(OPEN_POSE_RAD)
    target = np.array(CLOSE_TARGET_RAD)
    readings: deque[float] = deque(maxlen=running_mean)
    reached = False
    steps = 0
    for step in range(1, closing_steps + 1):
        write(start + (target - start) * step / closing_steps)
        run_until(state["now"] + closing_step_s)
        steps = step
        fx = float(world.wrench("left")[0])
        readings.append(fx * p.force_gain + p.force_bias_n + est_rng.normal(0.0, p.force_noise_n))
        if sum(readings) / len(readings) >= force_threshold:
            reached = True
            break
    closed = cmd.copy()

    state["phase"] = PHASE_SETTLE
    run_until(state["now"] + settle_s)

    # ---- rub
    state["phase"] = PHASE_RUB
    t0 = state["now"]
    n_ctrl = int(round(rub_duration_s / control_dt_s))
    shear = []
    slips0 = world.slip_events
    for i in range(n_ctrl):
        tr = i * control_dt_s
        off = rub_amplitude_rad * math.sin(2.0 * math.pi * tr / rub_period_s)
        write(closed + np.array([0.0, off, 0.0, off]))
        run_until(t0 + (i + 1) * control_dt_s)
        shear.append(world.shear_force)
    write(closed)
    slips = world.slip_events - slips0

    # ---- open
    state["phase"] = PHASE_OPENING
    t1 = state["now"]
    n_open = max(1, int(round(open_s / control_dt_s)))
    for i in range(1, n_open + 1):
        write(closed + (start - closed) * i / n_open)
        run_until(t1 + i * control_dt_s)
    run_until(state["now"] + hold_open_s)

    h, w = (height, width) if render else (0, 0)
    empty = np.zeros((len(rec["t"]), h, w, 3), np.uint8)
    return Trial(
        material=world.material.name,
        layers=int(layers),
        seed=int(seed),
        t=np.asarray(rec["t"], np.float64),
        image_left=np.stack(rec["il"]) if render else empty,
        image_right=np.stack(rec["ir"]) if render else empty,
        joint_pos=np.asarray(rec["pos"], np.float64),
        joint_cmd=np.asarray(rec["cmd"], np.float64),
        current=np.asarray(rec["cur"], np.float64),
        wrench_left=np.asarray(rec["wl"], np.float64),
        wrench_right=np.asarray(rec["wr"], np.float64),
        phase=np.asarray(rec["phase"], np.int8),
        params=p,
        closed_cmd=closed,
        closing_steps=steps,
        closing_reached=reached,
        force_threshold=float(force_threshold),
        fps=float(fps),
        physics_hz=float(physics_hz),
        shear_trace=np.asarray(shear, np.float64),
        slip_events=int(slips),
    )
