"""Noticing that the stack changed mid-rub (a sheet pulled out, the paper's future work).

The rub is periodic: with the stack unchanged, each tactile frame and each joint repeat one rub period
later, up to noise and slow drift. Pulling a sheet out breaks that (``World.remove_layer``): the gels'
shear relaxes and the contact re-forms, and the current-limited proximal joints close a little further.
So both inputs are compared with themselves one period earlier.

**One period earlier is a time, not a frame count.** A live loop (``lerobot-record``, ``lerobot-rollout``,
a user's own loop, hardware) does not deliver frames on a perfect grid: the cameras' frames are stamped on
their own clock, a busy loop is late, a 30 Hz loop delivers three frames a rub step. Each frame is placed
at its own time since the trial's first frame (the cameras' capture times where the observation carries
them, else the caller's clock, else the frame count over ``fps``), and compared with the frames near one
period before it (below). A hole in the frames longer than ``STALL_INTERVALS`` intervals is a stall of the
loop: the rub's commanded motion stalled with it, so neither the frames just after it nor those a period
later (whose reference it spoiled) are judged.

**Frames** (the default, whenever the detector is given them). The frame distance is the mean absolute
difference of 64x48 grey frames from the path the sensor traced one period earlier: the straight segments
between consecutive frames within ``PATH_SPAN`` frame intervals of that time, the nearest point of the
nearest segment. A live rub runs on the loop's ticks: each commanded step lands when its tick does, and a
30 Hz camera's latest frame is up to 33 ms old, so the frame nearest in time to one period earlier is at a
slightly different phase of the rub. Where the fingers move fastest that alone moved the nearest frame by
more than any slip did (live unchanged trials alarmed at the rub's mid-stroke); the path between the
neighbouring frames holds the phase the present frame is at. The larger of the two sensors' distances is
then divided by its own median over the previous ``LEVEL_WINDOW_S``: the sensor's noise and lighting set
the distance's level, which differs between trials and cameras, and a change raises the distance well above
its level. The ratio's threshold is calibrated on unchanged trials for 1 false alarm in 200 of them
(:func:`calibrate_threshold`, ``densetact calibrate-change`` on a user's own recordings, per material:
:class:`ChangeCalibration`); the defaults are the simulated sensor's, calibrated on live trials.

**Joints** (without frames, e.g. state vectors from a prepared dataset): the proximal joints' positions,
how far the fingers have closed on the stack. Each residual against the frame nearest one period earlier
(within ``MATCH_TOLERANCE`` frame intervals) is scored against its own spread over the last second, in the
channel's own units of noise, with a floor of its quantum (an encoder tick), and the largest over the
channels is compared with a threshold calibrated on unchanged trials. Self-normalising matters here: a
thick stack's residuals are several times a single sheet's. The current sits at its 350 mA limit for much
of the grasp, and the distal joints and the shear carry the rub itself, whose slips at a reversal differ
from period to period, so neither is watched. The changes the
joints miss moved the proximal joints by 1 or 2 encoder ticks (0.09 to 0.18 degrees) against the period
before: the XL330's resolution is the limit there.

Plain numpy and OpenCV: it knows nothing of LeRobot; :class:`~lerobot_densetact.detector.LayerDetector`
feeds it.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from lerobot_densetact.protocol import PAPER, TrialProtocol

# The joint channels (see above), by the gripper's observation names.
SQUEEZE_CHANNELS: tuple[str, ...] = ("left_proximal.pos", "right_proximal.pos")

# XL330 units (ROBOTIS e-Manual): Present_Current in 1 mA steps, 4096 encoder ticks per turn. One tick in
# the observation's degrees is LeRobot's normalisation of it, (ticks - mid) * 360 / (resolution - 1)
# (``MotorsBus._normalize``), so that a residual of one tick over a still past is a ratio of exactly 1.
CURRENT_QUANTUM_MA = 1.0
POSITION_QUANTUM_DEG = 360.0 / (4096 - 1)
# The wrench estimate's resolution is its noise, not a quantum; this floor only guards a constant signal.
WRENCH_QUANTUM = 1e-3
# The residual's spread is judged over this many frames before the present one (1 s at 10 Hz).
SPREAD_FRAMES = 10
# Time after the rub's start (one period later) where the previous period still held the settling
# transient; the residual of the rub's first frame against the grasp at rest is not noise.
TRANSIENT_S = 0.25
# Frames are compared as grey images of this size (width, height): small enough to cost nothing, large
# enough to keep the contact patch.
FRAME_SIZE = (64, 48)
# The joints' reference is the frame nearest one period earlier within this many frame intervals. Over
# half an interval, so that a loop on time always has one; under one, so that a frame a step away
# (another rub phase) is not taken for it.
MATCH_TOLERANCE = 0.6
# The frames' reference is the path through the frames within this many frame intervals of one period
# earlier: the segments on either side of that time, and no further (bench_change.py's dev trials: a
# span of 1.5 let unchanged frames match a neighbouring phase and alarmed more, not less).
PATH_SPAN = 1.0
# The frame distance is judged against its median over this window (at least LEVEL_FRAMES of it); grey
# levels below DISTANCE_FLOOR are no noise any camera has, so a perfectly still image does not divide by 0.
LEVEL_WINDOW_S = 2.0
LEVEL_FRAMES = 5
DISTANCE_FLOOR = 0.01
# The share of unchanged trials a calibrated threshold lets raise a false alarm: 60 unchanged trials then
# expect 0.3 of them (the aim is at most 1 in 60).
FALSE_ALARM_RATE = 1.0 / 200.0
EULER_GAMMA = 0.5772156649015329
# Times that differ by less than a microsecond are the same time (sums of frame intervals round).
SAME_TIME_S = 1e-6
# A hole longer than this many frame intervals is a stall of the loop; the frames within STALL_SETTLE_S
# after it, and those whose reference lies there, are not judged.
STALL_INTERVALS = 1.5
STALL_SETTLE_S = 0.5


@dataclass(frozen=True)
class ChangeCalibration:
    """One material's thresholds, from trials without a change (:func:`calibrate_threshold`): for the
    joints' statistic and for the frame distance's ratio to its level."""

    joint_threshold: float
    frame_ratio_threshold: float

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(asdict(self), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> ChangeCalibration:
        path = Path(path)
        try:
            values = json.loads(path.read_text())
            return cls(**{k: float(values[k]) for k in cls.__dataclass_fields__})
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(
                f"{path} is no change calibration ({type(e).__name__}: {e}; an older version's file has no "
                "frame_ratio_threshold): write one with `densetact calibrate-change` on unchanged trials."
            ) from None


# The simulated sensor's, per material: `benchmarks/bench_change.py --calibrate live` on 40 live unchanged
# trials a material (10 a class, seeds of their own, frames rendered at 128x96; cloth's since each gel's
# partial slip follows its own interface, results/change_live_v3.md; paper's results/change_paper.md). Per
# material because the sheets' stick-slip differs from period to period, and differently for each.
# On hardware, calibrate your own (`densetact calibrate-change`): your camera, its size and its lighting
# are not the simulator's.
CALIBRATIONS: dict[str, ChangeCalibration] = {
    "cloth": ChangeCalibration(joint_threshold=1.000, frame_ratio_threshold=3.448),
    "paper": ChangeCalibration(joint_threshold=2.609, frame_ratio_threshold=4.326),
}


def quanta_for(names: list[str]) -> np.ndarray:
    """Each channel's floor, from its name (``*.current`` in mA, ``*.pos`` in degrees, wrench axes)."""
    return np.array(
        [
            CURRENT_QUANTUM_MA
            if n.endswith(".current")
            else POSITION_QUANTUM_DEG
            if n.endswith(".pos")
            else WRENCH_QUANTUM
            for n in names
        ]
    )


def _statistic(past: np.ndarray, now: np.ndarray, quanta: np.ndarray) -> float:
    centre = np.median(past, axis=0)
    mad = 1.4826 * np.median(np.abs(past - centre), axis=0)
    spread = np.maximum(mad, past.std(axis=0)) + quanta
    return float(np.max(np.abs(now - centre) / spread))


def small_grey(image: np.ndarray) -> np.ndarray:
    """An (H, W, 3) uint8 RGB frame, or its (H, W) grey, as the FRAME_SIZE float32 grey image the frame
    distance compares."""
    image = np.ascontiguousarray(image)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, FRAME_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)


def segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of ``x`` from the nearest point (in the least-squares sense) of the straight
    segment from ``a`` to ``b``."""
    d = b - a
    dd = float(np.vdot(d, d))
    lam = 0.0 if dd == 0.0 else min(max(float(np.vdot(x - a, d)) / dd, 0.0), 1.0)
    return float(np.abs(x - a - lam * d).mean())


def path_distance(x: np.ndarray, path: list[np.ndarray]) -> float:
    """``x``'s distance from the path through ``path``'s frames (two or more), in order."""
    return min(segment_distance(x, a, b) for a, b in zip(path[:-1], path[1:], strict=True))


def calibrate_threshold(
    statistics: list[np.ndarray], armed: list[np.ndarray], false_alarm_rate: float = FALSE_ALARM_RATE
) -> float:
    """A threshold from unchanged trials that ``false_alarm_rate`` of new unchanged trials would pass.

    A trial raises a false alarm when its largest armed statistic passes the threshold, so the threshold
    is a quantile of the trials' largest statistics. The largest of N trials alone is passed by about one
    new trial in N + 1 (1 in 41 for 40 calibration trials: 1.5 false alarms in 60); so the trials' maxima
    get the extreme-value (Gumbel) distribution that maxima of many frames follow, fitted by its moments,
    and the threshold is where it is passed by ``false_alarm_rate`` of trials, and never under the largest
    any calibration trial reached.

    ``statistics``: one (T,) array per trial (:attr:`ChangeDetector.frame_statistic` or
    :attr:`ChangeDetector.statistic`, frame by frame, as :func:`watch_trial` returns them); ``armed``: the
    matching boolean masks."""
    maxima = []
    for s, a in zip(statistics, armed, strict=True):
        reached = s[a & np.isfinite(s)]
        if reached.size:
            maxima.append(float(reached.max()))
    if len(maxima) < 2:
        raise ValueError(
            f"{len(maxima)} trial(s) with armed frames to calibrate on, and it takes two or more: give whole "
            "trials that reach the rub's end."
        )
    maxima = np.array(maxima)
    scale = maxima.std(ddof=1) * math.sqrt(6.0) / math.pi
    location = maxima.mean() - EULER_GAMMA * scale
    quantile = location - scale * math.log(-math.log(1.0 - false_alarm_rate))
    return float(max(quantile, maxima.max()))


@dataclass(frozen=True)
class Change:
    """A change of the stack, as the detector saw it."""

    frame: int  # the frame (since reset) at which a statistic first passed its threshold
    time_s: float  # its time since the trial's first frame
    statistic: float
    by: str  # "joints" or "tactile images"


@dataclass
class _Seen:
    time_s: float
    values: np.ndarray | None
    grey: dict[str, np.ndarray] | None


class ChangeDetector:
    """Watches a trial's joints (``names``) and tactile frames, one frame at a time, for the stack changing
    during the rub.

    It is armed from one rub period (plus ``TRANSIENT_S``) and ``SPREAD_FRAMES`` frame intervals after the
    rub starts, as the ``protocol`` (the paper's by default) places it: before that there is no earlier
    period to compare with. With the paper's 16 s rub it watches the last 10.7 s. The first crossing
    latches until :meth:`reset`.
    """

    def __init__(
        self,
        names: list[str],
        fps: float = 10.0,
        protocol: TrialProtocol = PAPER,
        material: str = "cloth",
        calibration: ChangeCalibration | None = None,
    ):
        """``names``: the joint channels it reads (may be empty: frames only). ``fps``: the trial's nominal
        frame rate. ``calibration``: your own (see :class:`ChangeCalibration`); by default the simulated
        sensor's for ``material``."""
        if calibration is None:
            if material not in CALIBRATIONS:
                raise ValueError(
                    f"No change calibration for {material!r}: the simulator's are for {sorted(CALIBRATIONS)}. "
                    f"Pass your own ChangeCalibration, measured on unchanged trials of that material "
                    f"(`densetact calibrate-change`)."
                )
            calibration = CALIBRATIONS[material]
        self.calibration = calibration
        self.names = list(names)
        self.quanta = quanta_for(self.names)
        self.whole = np.array([n.endswith((".pos", ".current")) for n in self.names], bool)
        self.fps = float(fps)
        self.period_s = protocol.rub_period_s
        self.tolerance_s = MATCH_TOLERANCE / self.fps
        self.span_s = PATH_SPAN / self.fps
        starts = protocol.phase_starts
        self.armed_from_s = starts["rub"] + protocol.rub_period_s + TRANSIENT_S + SPREAD_FRAMES / self.fps
        self.armed_until_s = starts["release"]  # the release is no rub: it changes everything
        self.reset()

    def reset(self) -> None:
        """A new trial: its next frame is the trial's first."""
        self._frames = 0
        self._t0: float | None = None
        self.time_s: float | None = None  # the latest frame's time since the trial's first frame
        self._seen: deque[_Seen] = deque()
        self._residuals: deque[np.ndarray] = deque(maxlen=SPREAD_FRAMES)
        self._distances: deque[tuple[float, float]] = deque()  # (time, frame distance) over LEVEL_WINDOW_S
        self._stall_ends: list[float] = []
        self.change: Change | None = None
        self.statistic = self.frame_statistic = self.frame_distance = math.nan
        self.armed = False

    def update(
        self,
        values: np.ndarray | None,
        images: dict[str, np.ndarray] | None = None,
        steps: int = 1,
        time_s: float | None = None,
    ) -> Change | None:
        """Take the frame's joint values (``names`` order) and, if given, its tactile images (sensor ->
        (H, W, 3) uint8 RGB, or the frame's (H, W) grey). ``time_s``: when the frame was taken, in seconds
        on any clock (the trial's first frame is its zero); without it, ``steps`` frame intervals after the
        previous frame (> 1 when frames were missed). Returns the change once seen, else None."""
        if time_s is None:
            t = 0.0 if self.time_s is None else self.time_s + steps / self.fps
        else:
            if self._t0 is None:
                self._t0 = float(time_s)
            t = float(time_s) - self._t0
        if self.time_s is not None and t - self.time_s > STALL_INTERVALS / self.fps:
            self._stall_ends.append(t)
        values = None if values is None or not self.names else np.asarray(values, dtype=np.float64)
        grey = None if images is None else {s: small_grey(im) for s, im in images.items()}
        self._judge(self._frames + max(1, steps) - 1, t, values, grey)
        self._seen.append(_Seen(t, values, grey))
        while self._seen and self._seen[0].time_s < t - self.period_s - 2 * max(
            self.span_s, self.tolerance_s
        ):
            self._seen.popleft()
        self.time_s, self._frames = t, self._frames + max(1, steps)
        return self.change

    def _stalled_near(self, t: float) -> bool:
        return any(0.0 <= t - end <= STALL_SETTLE_S for end in self._stall_ends)

    def _judge(
        self, frame: int, t: float, values: np.ndarray | None, grey: dict[str, np.ndarray] | None
    ) -> None:
        self.statistic = self.frame_statistic = self.frame_distance = math.nan
        before = t - self.period_s
        trusted = not (self._stalled_near(t) or self._stalled_near(before))
        self.armed = trusted and self.armed_from_s <= t < self.armed_until_s
        if values is not None:
            earlier = [
                s for s in self._seen if s.values is not None and abs(s.time_s - before) <= self.tolerance_s
            ]
            if earlier:
                nearest = min(earlier, key=lambda s: abs(s.time_s - before))
                residual = values - nearest.values
                # Positions and currents come in whole ticks and mA: snapped to them, a residual of one
                # tick is one quantum exactly, whether the values went through float64 (live) or float32
                # (a recording), so a threshold set at a tick level is not passed by its rounding error.
                residual = np.where(self.whole, np.round(residual / self.quanta) * self.quanta, residual)
                if len(self._residuals) == SPREAD_FRAMES:
                    self.statistic = _statistic(np.stack(self._residuals), residual, self.quanta)
                    if grey is None:  # given frames, they judge (see the module docstring)
                        self._latch(frame, t, self.statistic, self.calibration.joint_threshold, "joints")
                self._residuals.append(residual)
        if grey is not None:
            path = [
                s.grey
                for s in self._seen
                if s.grey is not None
                and set(s.grey) == set(grey)
                and abs(s.time_s - before) <= self.span_s + SAME_TIME_S
            ]
            if len(path) >= 2:  # one frame alone may be a step off the phase: no judgement
                self.frame_distance = max(
                    path_distance(grey[sensor], [g[sensor] for g in path]) for sensor in grey
                )
                while self._distances and self._distances[0][0] < t - LEVEL_WINDOW_S - SAME_TIME_S:
                    self._distances.popleft()
                if len(self._distances) >= LEVEL_FRAMES:
                    level = float(np.median([d for _, d in self._distances]))
                    self.frame_statistic = self.frame_distance / max(level, DISTANCE_FLOOR)
                    self._latch(
                        frame,
                        t,
                        self.frame_statistic,
                        self.calibration.frame_ratio_threshold,
                        "tactile images",
                    )
                self._distances.append((t, self.frame_distance))

    def _latch(self, frame: int, t: float, statistic: float, threshold: float, by: str) -> None:
        if self.armed and self.change is None and statistic > threshold:
            self.change = Change(frame=frame, time_s=t, statistic=statistic, by=by)


def watch_trial(
    detector: ChangeDetector,
    images: dict[str, np.ndarray] | None,
    values: np.ndarray | None = None,
    times_s: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Run ``detector`` (reset first) over one whole recorded trial and return, per frame, what it saw:
    ``time_s``, ``frame_distance``, ``frame_statistic``, ``statistic`` (the joints') and ``armed``; for
    calibrating thresholds on recorded trials with the very code that judges live ones.

    ``images``: sensor -> (T, H, W, 3) uint8; ``values``: (T, C) joint channels in ``detector.names``
    order; ``times_s``: (T,) each frame's time (None: on the nominal grid)."""
    detector.reset()
    lengths = {len(v) for v in (images or {}).values()} | ({len(values)} if values is not None else set())
    if len(lengths) != 1:
        raise ValueError(f"The trial's streams have different lengths {sorted(lengths)}.")
    (n,) = lengths
    out = {k: np.full(n, np.nan) for k in ("time_s", "frame_distance", "frame_statistic", "statistic")}
    out["armed"] = np.zeros(n, bool)
    for i in range(n):
        detector.update(
            None if values is None else values[i],
            None if images is None else {s: frames[i] for s, frames in images.items()},
            time_s=None if times_s is None else float(times_s[i]),
        )
        out["time_s"][i], out["armed"][i] = detector.time_s, detector.armed
        out["frame_distance"][i], out["frame_statistic"][i] = (
            detector.frame_distance,
            detector.frame_statistic,
        )
        out["statistic"][i] = detector.statistic
    return out


def watch_frames_and_joints(
    images: dict[str, np.ndarray],
    values: np.ndarray,
    times_s: np.ndarray | None,
    fps: float = 10.0,
    protocol: TrialProtocol = PAPER,
) -> dict[str, np.ndarray]:
    """One recorded trial through both of the detector's inputs apart: the frames-only detector's
    ``time_s``, ``frame_distance``, ``frame_statistic`` and ``armed``, and the joints-only one's (``values``: the
    ``SQUEEZE_CHANNELS``) ``joint_statistic`` and ``joint_armed``; what a calibration of either reads."""
    frames = watch_trial(ChangeDetector([], fps=fps, protocol=protocol), images, None, times_s)
    joints = watch_trial(
        ChangeDetector(list(SQUEEZE_CHANNELS), fps=fps, protocol=protocol), None, values, times_s
    )
    return {
        "time_s": frames["time_s"],
        "frame_distance": frames["frame_distance"],
        "frame_statistic": frames["frame_statistic"],
        "armed": frames["armed"],
        "joint_statistic": joints["statistic"],
        "joint_armed": joints["armed"],
    }
