"""One whole grasp-and-rub trial, as :mod:`lerobot_densetact.protocol` defines it, recorded at the camera
rate."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..protocol import PAPER, TrialProtocol
from .checks import check_positive
from .materials import Material, RecordingSession, TrialParams
from .motor import MODE_CURRENT_POSITION, RAD_PER_TICK, rad_to_ticks
from .world import World

# Phases of a trial, as recorded in ``SimulatedTrial.phase`` ("rest" is the hold after the rub, "opening" the
# release and the hold open after it).
PHASE_IDLE, PHASE_CLOSING, PHASE_SETTLE, PHASE_RUB, PHASE_OPENING, PHASE_REST = 0, 1, 2, 3, 4, 5
PHASE_NAMES = ("idle", "closing", "settle", "rub", "opening", "rest")


@dataclass
class SimulatedTrial:
    """Arrays at the camera rate (T frames) and what the trial drew and did.

    ``joint_pos`` is measured (the encoders, quantised to ticks), ``joint_cmd`` the commanded positions
    as the script computed them (rad, before the bus quantises them to ticks: what the paper logged).
    ``current`` is Present_Current (mA). ``wrench_*`` are the true wrenches (see :meth:`World.wrench`).
    Images are empty arrays (T, 0, 0, 3) when the trial was run with ``render=False``.
    ``wrench_estimate`` is the calibrated (left) sensor's wrench as its estimator reported it at each frame
    (gain, offset, noise): what a recording's ``tactile_left.*`` features hold, and what the force stop read.
    ``closing_force_n`` is the true normal force when the closing ended (at the stop, or at the end of the
    closing window), ``closing_force_estimate_n`` the value the stop rule judged then (the mean of its window,
    or the latest reading with ``force_stop="instant"``, in N of pressing force also for ``"as_run"``; nan
    for a position grasp).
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
    closing_steps: int  # how many closing moves were made before the stop (close_steps without one)
    closing_reached: bool  # whether the force stop rule was met
    force_threshold: float
    fps: float
    physics_hz: float
    # the chain's shear force (N) and the interfaces' summed slip rate (m/s) at each command of the rub
    # (every protocol.rub_step_s)
    shear_trace: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slip_trace: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slip_events: int = 0
    closing_force_n: float = math.nan
    closing_force_estimate_n: float = math.nan
    wrench_estimate: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    protocol: TrialProtocol = PAPER
    # When a sheet was pulled out of the stack mid-rub (``remove_layer_at_s``), and how many were left.
    layer_removed_at_s: float | None = None
    layers_after: int | None = None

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
    protocol: TrialProtocol = PAPER,
    width: int = 1024,
    height: int = 768,
    fps: float = 10.0,
    physics_hz: float = 1000.0,
    render: bool = True,
    compression: str = "fast",
    force_threshold: float | None = None,
    running_mean: int | None = None,
    closing_steps: int | None = None,
    closing_step_s: float | None = None,
    rub_amplitude_rad: float | None = None,
    rub_period_s: float | None = None,
    rub_duration_s: float | None = None,
    idle_s: float | None = None,
    settle_s: float | None = None,
    open_s: float | None = None,
    hold_open_s: float | None = None,
    remove_layer_at_s: float | None = None,
    recording_session: RecordingSession | None = None,
) -> SimulatedTrial:
    """Run one trial of ``protocol`` (:data:`~lerobot_densetact.protocol.PAPER` by default).

    The script does what the robot stack does: Operating_Mode 5, P 600, I 0, D 500, current limit 350 mA,
    torque on; then the protocol's schedule. Closing step ``s`` reads the calibrated (left) sensor's normal
    force, feeds it to the protocol's :class:`~lerobot_densetact.protocol.ForceStop` and, unless the rule is
    met, commands the next pose of :attr:`~lerobot_densetact.protocol.TrialProtocol.closing_poses`; after a
    stop the command is held for the rest of the closing window, as the gripper holds it when recording.
    The rub adds the protocol's sine to both distal commands around the pose where closing ended, updating
    the goals every ``protocol.rub_step_s``; after the rest the release returns to the open pose, one command
    every ``protocol.release_step_s`` (linearly, or by ``move_to_pose``).

    The force reading is the sensor's estimate (the true Fx through the trial's gain, offset and noise: see
    :meth:`World.estimated_wrench`), as the paper's threshold was judged on its image-to-wrench network's
    output. As in a recording, the sensor gives one estimate per camera frame (``fps``) and each closing step
    reads the latest one, so at 10 Hz and 50 ms steps every estimate counts twice, as the reference's ROS
    callback repeated a slow sensor's wrench.

    The keyword overrides are shorthands for ``protocol.replace(...)``: ``force_threshold``,
    ``running_mean`` (the force window), ``closing_steps``, ``closing_step_s``, ``rub_amplitude_rad``,
    ``rub_period_s``, ``rub_duration_s`` (rub_periods = rub_duration_s / rub_period_s), ``idle_s``,
    ``settle_s``, ``open_s`` (the release) and ``hold_open_s``.

    ``remove_layer_at_s`` pulls one sheet out of the stack (:meth:`World.remove_layer`) at that time into
    the trial, which must fall in the rub: the stack a detector must notice changing under its fingers (the
    paper's future work). The labels stay the trial's ``layers``; ``layers_after`` says what was left.
    ``recording_session``: what the trial shares with the others of its recording session (:class:`World`).
    """
    check_positive("fps", fps)
    overrides = {
        "force_threshold": force_threshold,
        "force_window": running_mean,
        "close_steps": closing_steps,
        "close_step_s": closing_step_s,
        "rub_amplitude": rub_amplitude_rad,
        "rub_period_s": rub_period_s,
        "idle_s": idle_s,
        "settle_s": settle_s,
        "release_s": open_s,
        "hold_open_s": hold_open_s,
    }
    changes = {k: v for k, v in overrides.items() if v is not None}
    if changes:
        protocol = protocol.replace(**changes)
    if rub_duration_s is not None:
        protocol = protocol.replace(rub_periods=rub_duration_s / protocol.rub_period_s)
    starts = protocol.phase_starts
    if remove_layer_at_s is not None:
        if not starts["rub"] <= remove_layer_at_s < starts["release"]:
            raise ValueError(
                f"remove_layer_at_s={remove_layer_at_s} is outside the rub ({starts['rub']:g} s to "
                f"{starts['release']:g} s into the trial): a sheet is pulled out of a stack that is being rubbed."
            )
        if layers == 0:
            raise ValueError("remove_layer_at_s needs a layer to remove; this trial has layers=0.")
    world = World(
        material,
        layers,
        seed,
        width,
        height,
        physics_hz,
        compression=compression,
        recording_session=recording_session,
    )
    p = world.params
    for m in world.motors:
        m.operating_mode = MODE_CURRENT_POSITION
        m.position_p_gain, m.position_i_gain, m.position_d_gain = 600, 0, 500
        m.current_limit = 350
        m.torque_enabled = True
    open_pose = np.asarray(protocol.open_pose, dtype=np.float64)
    cmd = open_pose.copy()

    rec: dict[str, list] = {k: [] for k in ("t", "il", "ir", "pos", "cmd", "cur", "wl", "wr", "we", "phase")}
    state = {"now": 0.0, "k": 0, "phase": PHASE_IDLE, "reading": math.nan}

    def write(c: np.ndarray) -> None:
        cmd[:] = c
        for m, v in zip(world.motors, c, strict=True):
            m.goal_position = rad_to_ticks(float(v))

    def capture() -> None:
        if state["k"] >= n_frames:
            return
        rec["t"].append(world.time_s)
        if render:
            rec["il"].append(world.render("left"))
            rec["ir"].append(world.render("right"))
        rec["pos"].append([(m.present_position - 2048) * RAD_PER_TICK for m in world.motors])
        rec["cmd"].append(cmd.copy())
        rec["cur"].append([m.present_current for m in world.motors])
        rec["wl"].append(world.wrench("left"))
        rec["wr"].append(world.wrench("right"))
        estimate = world.estimated_wrench()  # one estimate per frame, as the recorded sensor gives
        rec["we"].append(estimate)
        state["reading"] = float(estimate[0])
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

    # frames at k / fps for k < trial_s * fps: as many as a recorded episode of trial_s holds
    n_frames = math.ceil(starts["done"] * fps - 1e-9)
    write(open_pose)
    run_until(starts["closing"])

    # ---- closing: one step of close_step_s each; read, judge, move
    state["phase"] = PHASE_CLOSING
    poses = protocol.closing_poses
    rule = protocol.force_stop_rule()
    by_force = protocol.grasp == "force"
    reached = False
    moves = protocol.close_steps
    force_n, estimate_n = math.nan, math.nan
    for step in range(protocol.close_steps):
        run_until(starts["closing"] + step * protocol.close_step_s)
        if by_force and rule.update(state["reading"]):
            reached, moves = True, step
            force_n, estimate_n = world.normal_force, rule.value
            break
        write(poses[step + 1])
    closed = cmd.copy()
    if reached:
        state["phase"] = PHASE_SETTLE  # the grasp holds for the rest of the closing window
    run_until(starts["settle"])
    if not reached:
        force_n = world.normal_force
        estimate_n = rule.value if by_force else math.nan
        if protocol.grasp == "position":
            moves = int(np.count_nonzero(np.any(np.diff(poses, axis=0) != 0, axis=1)))
    state["phase"] = PHASE_SETTLE
    run_until(starts["rub"])

    # ---- rub: one command every rub_step_s, the last one cut short at the rub's end
    state["phase"] = PHASE_RUB
    t0 = state["now"]
    dt = protocol.rub_step_s
    n_ctrl = max(0, math.ceil(protocol.rub_s / dt - 1e-6))
    shear, slip = [], []
    slips0 = world.slip_events
    removed_at = None
    for i in range(n_ctrl):
        t_next = t0 + min((i + 1) * dt, protocol.rub_s)
        if removed_at is None and remove_layer_at_s is not None and t_next > remove_layer_at_s + 1e-9:
            run_until(remove_layer_at_s)
            world.remove_layer()
            removed_at = world.time_s
        write(protocol.rub_pose(i * dt, closed))
        run_until(t_next)
        shear.append(world.shear_force)
        slip.append(world.slip_speed)
    write(closed)
    slips = world.slip_events - slips0
    if protocol.rest_s > 0:
        state["phase"] = PHASE_REST
    run_until(starts["release"])

    # ---- release, then hold open
    state["phase"] = PHASE_OPENING
    t1 = state["now"]
    release = protocol.release_commands(closed)
    for i in range(1, len(release)):
        write(release[i])
        run_until(t1 + i * protocol.release_step_s)
    write(protocol.pose_at(starts["hold"], closed))
    run_until(max(state["now"], starts["done"]))

    h, w = (height, width) if render else (0, 0)
    empty = np.zeros((len(rec["t"]), h, w, 3), np.uint8)
    return SimulatedTrial(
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
        closing_steps=moves,
        closing_reached=reached,
        force_threshold=float(protocol.force_threshold),
        fps=float(fps),
        physics_hz=float(physics_hz),
        shear_trace=np.asarray(shear, np.float64),
        slip_trace=np.asarray(slip, np.float64),
        slip_events=int(slips),
        closing_force_n=float(force_n),
        closing_force_estimate_n=float(estimate_n),
        wrench_estimate=np.asarray(rec["we"], np.float64).reshape(-1, 6),
        protocol=protocol,
        layer_removed_at_s=removed_at,
        layers_after=world.layers if removed_at is not None else None,
    )
