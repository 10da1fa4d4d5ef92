"""Noticing that the stack changed mid-rub (a sheet pulled out, the paper's future work), from the motors.

The rub is periodic: with the stack unchanged, each joint's position and current (and the wrench, where
the gripper has an estimator) repeat one rub period later, up to noise and slow drift. Pulling a sheet out
thins the stack, so the current-limited proximal joints close a little further from that frame on
(``World.remove_layer``). So the statistic is each channel's residual against one period earlier, compared with that residual's own
spread over the last second: how unusual this frame's departure from periodicity is, per channel, in the
channel's own units of noise. The largest over the channels, past a threshold calibrated on trials without
a change, is a change.

Self-normalising per trial matters: the residuals of a thick stack are several times larger than those of
one sheet, so a single global scale would tune the threshold to the noisiest stacks and miss the thinnest.
Each channel's spread has a floor of its quantum (an encoder tick, a milliamp), because a saturated current
repeats exactly and would otherwise divide by zero.

The default channels are the proximal joints' positions: how far the fingers have closed on the stack.
They are all that ``lerobot-rollout`` gives a policy of this gripper, and on the development trials of
``benchmarks/bench_change.py`` adding the proximal currents, the normal force or every joint with the whole
wrench did not do better (cloth: 33 of 45 changes seen against 33, 32 and 34; paper: 41 against 38, 38
and 38). The current sits at its 350 mA limit for much of the grasp, so a thinner stack changes it
little; the distal joints and the shear carry the rub itself, and a slip at a reversal that differs from
the period before raised the calibration's largest statistic from 6 to 14. The changes it misses are
those that moved the proximal joints by 1 or 2 encoder ticks (0.09 to 0.18 degrees) against the period
before: the XL330's resolution, not noise, is the limit there. ``benchmarks/results/change*.md``.

Plain numpy: it knows nothing of LeRobot; :class:`~lerobot_densetact.detector.LayerDetector` feeds it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from lerobot_densetact.protocol import PAPER, TrialProtocol

# The default channels (see above), by the gripper's observation names.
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
# The largest statistic of the default channels on 80 simulated trials without a change (cloth and paper,
# 10 a class, seeds of their own), 1.7192, rounded up: `benchmarks/bench_change.py`, results/change.md.
# On hardware, calibrate it on your own unchanged trials: their noise is not the simulator's.
DEFAULT_THRESHOLD = 1.72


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


@dataclass(frozen=True)
class Change:
    """A change of the stack, as the detector saw it."""

    frame: int  # the frame (since reset) at which the statistic first passed the threshold
    statistic: float


class ChangeDetector:
    """Watches a trial's motor stream, one frame at a time, for the stack changing during the rub.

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
        threshold: float = DEFAULT_THRESHOLD,
    ):
        if not names:
            raise ValueError(
                "The change detector needs at least one motor channel (e.g. 'left_proximal.current')."
            )
        self.names = list(names)
        self.quanta = quanta_for(self.names)
        self.threshold = float(threshold)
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
        self.change: Change | None = None
        self.statistic = math.nan

    def update(self, values: np.ndarray | None, steps: int = 1) -> Change | None:
        """Take the frame's channel values (``names`` order); ``steps`` > 1 when frames were missed before
        it, which leaves holes that the periodic comparison skips. Returns the change once seen, else None."""
        for _ in range(steps - 1):
            self._push(None)
        self._push(None if values is None else np.asarray(values, dtype=np.float64))
        return self.change

    def _push(self, values: np.ndarray | None) -> None:
        self._history.append(values)
        frame, self._frames = self._frames, self._frames + 1
        earlier = self._history[0] if len(self._history) > self.period_frames else None
        if values is None or earlier is None:
            self.statistic = math.nan
            return
        residual = values - earlier
        if len(self._residuals) == SPREAD_FRAMES:
            self.statistic = _statistic(np.stack(self._residuals), residual, self.quanta)
            armed = self.first_frame <= frame < self.last_frame
            if armed and self.change is None and self.statistic > self.threshold:
                self.change = Change(frame=frame, statistic=self.statistic)
        self._residuals.append(residual)
