"""Noticing that the stack changed mid-rub (a sheet pulled out, the paper's future work).

The rub is periodic: with the stack unchanged, each tactile frame and each joint repeat one rub period
later, up to noise and slow drift. Pulling a sheet out breaks that (``World.remove_layer``): the gels'
shear relaxes and the contact re-forms, and the current-limited proximal joints close a little further.
So both inputs are compared with themselves one period earlier.

**Frames** (the default, whenever the detector is given them). The frame distance is the mean absolute
difference of 64x48 grey frames, the larger of the two sensors', scored against the distance's centre and
spread on unchanged trials. On simulated cloth it rose to 2 to 40 spreads above the centre after a
removal, where unchanged cloth trials stayed under 1.4 (a first look at 24 of them). That distance depends
on the camera, its resolution and its lighting, so its centre, spread and threshold are calibrated on
unchanged trials of one material (:class:`ChangeCalibration`, :func:`calibrate_frame_change`); the defaults
are the simulated sensor's. On the development trials of ``benchmarks/bench_change.py``, adding the joints'
alarms to the frames' saw one change more on paper and one fewer on cloth, and raised two false alarms in
120 unchanged trials where the frames raised none, so given frames the detector judges by them alone.

**Joints** (without frames, e.g. state vectors from a prepared dataset): the proximal joints' positions,
how far the fingers have closed on the stack. Each residual against one period earlier is scored against
its own spread over the last second, in the channel's own units of noise, with a floor of its quantum (an
encoder tick), and the largest over the channels is compared with a threshold calibrated on unchanged
trials. Self-normalising matters here: a thick stack's residuals are several times a single sheet's. On the
development trials, adding the proximal currents, the normal force or every joint with the whole wrench did
not do better (cloth: 42 of 45 changes seen, against 33, 33 and 42 with 12 false alarms in 60; paper: 41,
against 38, 38 and 38): the current sits at its 350 mA limit for much of the grasp, and the distal joints
and the shear carry the rub itself, whose slips at a reversal differ from period to period. The changes the
joints miss moved the proximal joints by 1 or 2 encoder ticks (0.09 to 0.18 degrees) against the period
before: the XL330's resolution is the limit there.

Plain numpy and OpenCV: it knows nothing of LeRobot; :class:`~lerobot_densetact.detector.LayerDetector`
feeds it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from lerobot_densetact.protocol import PAPER, TrialProtocol

# The joint channels (see above), by the gripper's observation names.
SQUEEZE_CHANNELS: tuple[str, ...] = ("left_proximal.pos", "right_proximal.pos")

# XL330 units (ROBOTIS e-Manual): Present_Current in 1 mA steps, 4096 encoder ticks per turn.
CURRENT_QUANTUM_MA = 1.0
POSITION_QUANTUM_DEG = 360.0 / 4096.0
# The wrench estimate's resolution is its noise, not a quantum; this floor only guards a constant signal.
WRENCH_QUANTUM = 1e-3
# The residual's spread is judged over this many frames before the present one (1 s at 10 Hz).
SPREAD_FRAMES = 10
# Frames after the rub's start (one period later) where the previous period still held the settling
# transient; the residual of the rub's first frame against the grasp at rest is not noise.
TRANSIENT_S = 0.25
# Frames are compared as grey images of this size (width, height): small enough to cost nothing, large
# enough to keep the contact patch.
FRAME_SIZE = (64, 48)


@dataclass(frozen=True)
class ChangeCalibration:
    """One material's thresholds, from trials without a change: the joints' largest statistic, and the
    frame distance's centre, spread and largest score (:func:`calibrate_frame_change`)."""

    joint_threshold: float
    frame_centre: float
    frame_spread: float
    frame_threshold: float


# The simulated sensor's, per material: `benchmarks/bench_change.py` on 40 unchanged trials of each (10 a
# class, seeds of their own, frames rendered at 128x96), the thresholds rounded up. Per material because
# paper's slips at a reversal differ from period to period and set a threshold that hid cloth's hardest
# change. On hardware, calibrate your own: your camera, its size and its lighting are not the simulator's.
CALIBRATIONS: dict[str, ChangeCalibration] = {
    "cloth": ChangeCalibration(
        joint_threshold=1.0, frame_centre=0.585, frame_spread=0.224, frame_threshold=1.05
    ),
    "paper": ChangeCalibration(
        joint_threshold=1.72, frame_centre=0.587, frame_spread=0.293, frame_threshold=8.78
    ),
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


def change_statistic(
    stream: np.ndarray, period_frames: int, quanta: np.ndarray, spread_frames: int = SPREAD_FRAMES
) -> np.ndarray:
    """The statistic at every frame of a whole (T, C) stream; NaN where it is not defined yet.

    The batch form of :class:`ChangeDetector`'s per-frame one (asserted equal in the tests), for
    calibrating thresholds on recorded trials."""
    stream = np.asarray(stream, dtype=np.float64)
    residual = np.full_like(stream, np.nan)
    residual[period_frames:] = stream[period_frames:] - stream[:-period_frames]
    out = np.full(len(stream), np.nan)
    for i in range(period_frames + spread_frames, len(stream)):
        out[i] = _statistic(residual[i - spread_frames : i], residual[i], quanta)
    return out


def _statistic(past: np.ndarray, now: np.ndarray, quanta: np.ndarray) -> float:
    centre = np.median(past, axis=0)
    mad = 1.4826 * np.median(np.abs(past - centre), axis=0)
    spread = np.maximum(mad, past.std(axis=0)) + quanta
    return float(np.max(np.abs(now - centre) / spread))


def small_grey(image: np.ndarray) -> np.ndarray:
    """An (H, W, 3) uint8 RGB frame as the FRAME_SIZE float32 grey image the frame distance compares."""
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, FRAME_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)


def frame_distances(frames: np.ndarray, period_frames: int) -> np.ndarray:
    """(T,) mean absolute difference of each frame from the one ``period_frames`` earlier (NaN before)."""
    grey = np.stack([small_grey(f) for f in frames])
    out = np.full(len(grey), np.nan)
    out[period_frames:] = np.abs(grey[period_frames:] - grey[:-period_frames]).mean(axis=(1, 2))
    return out


def calibrate_frame_change(
    distances: list[np.ndarray], armed: list[np.ndarray]
) -> tuple[float, float, float]:
    """(centre, spread, threshold) for the frame distance from unchanged trials: the median and standard
    deviation of their armed frames' distances (each sensor's, pooled), and the largest score any reached.
    ``distances``: one (T,) array per trial and sensor; ``armed``: the matching boolean masks."""
    pooled = np.concatenate([d[a] for d, a in zip(distances, armed, strict=True)])
    pooled = pooled[np.isfinite(pooled)]
    if pooled.size == 0:
        raise ValueError("No armed frames to calibrate on: give whole trials that reach the rub's end.")
    centre, spread = float(np.median(pooled)), float(pooled.std()) or 1e-6
    return centre, spread, float(((pooled - centre) / spread).max())


@dataclass(frozen=True)
class Change:
    """A change of the stack, as the detector saw it."""

    frame: int  # the frame (since reset) at which a statistic first passed its threshold
    statistic: float
    by: str  # "joints" or "tactile images"


class ChangeDetector:
    """Watches a trial's joints (``names``) and tactile frames, one frame at a time, for the stack changing
    during the rub.

    It is armed from one rub period (plus ``TRANSIENT_S``) and ``SPREAD_FRAMES`` after the rub starts, as
    the ``protocol`` (the paper's by default) places it: before that there is no earlier period to compare
    with. With the paper's 16 s rub it watches the last 10.7 s. The first crossing latches until
    :meth:`reset`.
    """

    def __init__(
        self,
        names: list[str],
        fps: float = 10.0,
        protocol: TrialProtocol = PAPER,
        material: str = "cloth",
        calibration: ChangeCalibration | None = None,
    ):
        """``names``: the joint channels it reads (may be empty: frames only). ``calibration``: your own
        (see :class:`ChangeCalibration`); by default the simulated sensor's for ``material``."""
        if calibration is None:
            if material not in CALIBRATIONS:
                raise ValueError(
                    f"No change calibration for {material!r}: the simulator's are for {sorted(CALIBRATIONS)}. "
                    f"Pass your own ChangeCalibration, measured on unchanged trials of that material."
                )
            calibration = CALIBRATIONS[material]
        self.calibration = calibration
        self.names = list(names)
        self.quanta = quanta_for(self.names)
        self.threshold = calibration.joint_threshold
        self.frame_centre, self.frame_spread = calibration.frame_centre, calibration.frame_spread
        self.frame_threshold = calibration.frame_threshold
        self.period_frames = max(1, round(protocol.rub_period_s * fps))
        starts = protocol.phase_starts
        self.first_frame = (
            math.ceil((starts["rub"] + protocol.rub_period_s + TRANSIENT_S) * fps) + SPREAD_FRAMES
        )
        self.last_frame = math.floor(starts["release"] * fps)  # the release is no rub: it changes everything
        self.reset()

    def reset(self) -> None:
        self._frames = 0
        self._history: deque[np.ndarray | None] = deque(maxlen=self.period_frames + 1)
        self._residuals: deque[np.ndarray] = deque(maxlen=SPREAD_FRAMES)
        self._frames_seen: deque[dict[str, np.ndarray] | None] = deque(maxlen=self.period_frames + 1)
        self.change: Change | None = None
        self.statistic = self.frame_statistic = math.nan

    def update(
        self, values: np.ndarray | None, images: dict[str, np.ndarray] | None = None, steps: int = 1
    ) -> Change | None:
        """Take the frame's joint values (``names`` order) and, if given, its tactile images (sensor ->
        (H, W, 3) uint8 RGB); ``steps`` > 1 when frames were missed before it, which leaves holes that the
        periodic comparison skips. Returns the change once seen, else None."""
        for _ in range(steps - 1):
            self._push(None, None)
        values = None if values is None or not self.names else np.asarray(values, dtype=np.float64)
        grey = None if images is None else {s: small_grey(im) for s, im in images.items()}
        self._push(values, grey)
        return self.change

    def _push(self, values: np.ndarray | None, grey: dict[str, np.ndarray] | None) -> None:
        self._history.append(values)
        self._frames_seen.append(grey)
        frame, self._frames = self._frames, self._frames + 1
        armed = self.first_frame <= frame < self.last_frame
        self.statistic = self.frame_statistic = math.nan
        full = len(self._history) > self.period_frames
        earlier = self._history[0] if full else None
        if values is not None and earlier is not None:
            residual = values - earlier
            if len(self._residuals) == SPREAD_FRAMES:
                self.statistic = _statistic(np.stack(self._residuals), residual, self.quanta)
                if grey is None:  # given frames, they judge (see the module docstring)
                    self._latch(armed, frame, self.statistic, self.threshold, "joints")
            self._residuals.append(residual)
        before = self._frames_seen[0] if full else None
        if grey is not None and before is not None and set(before) == set(grey):
            distance = max(float(np.abs(grey[s] - before[s]).mean()) for s in grey)
            self.frame_statistic = (distance - self.frame_centre) / self.frame_spread
            self._latch(armed, frame, self.frame_statistic, self.frame_threshold, "tactile images")

    def _latch(self, armed: bool, frame: int, statistic: float, threshold: float, by: str) -> None:
        if armed and self.change is None and statistic > threshold:
            self.change = Change(frame=frame, statistic=statistic, by=by)
