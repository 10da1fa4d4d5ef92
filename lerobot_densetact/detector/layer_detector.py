"""The layer classifier on a live stream: one robot observation in, the current layer estimate out.

A trial starts at :meth:`LayerDetector.reset`. Each :meth:`~LayerDetector.update` computes the new flow of
each sensor once (from the previous frame, which the detector keeps), turns the frame into the model's
per-frame token once (one CNN pass per sensor, the wrench and joint MLPs) and keeps it in a ring buffer;
then the transformer head runs on the current window. So the cost per frame is one flow pair and one CNN
pass per sensor plus one head pass.

**The head every k frames.** The head's pass grows with the window, and with the paper's 200 frames it
leaves a 30 Hz loop no margin (``benchmarks/results/detector_side_by_side.md``). With ``head_every=k`` a window's head is spread over k
frames, whole encoder layers a frame (``embed_window_in_stages``): a new window starts as the last one
finishes, so an estimate is ready every k frames and equals the one the whole head gives on its window.
``LayerEstimate.age`` says how many frames old that window is (k - 1 to 2k - 2); with k = 1 it is 0.

The window is the one the classifier was trained and evaluated on: ``n_frames`` frames ``frame_stride``
apart, starting at the trial's frame 0 while the trial is younger than a window (frames not seen yet are
padding, exactly as at the end of a short episode), then the most recent full window. The estimate at the
trial's last frame is therefore the one ``densetact evaluate`` scores (``--windows=last``, its default), and
the estimate at the end of the first window the one ``--windows=first`` scores.

Beside the classifier, a :class:`~lerobot_densetact.detector.change.ChangeDetector` watches the tactile
frames and how far the proximal joints have closed, for the stack changing mid-rub. Once it has,
``LayerEstimate.changed`` says so and the estimate no longer counts as settled: its window holds the stack
as it was.

**Frames on time.** The model and the change detector were made for frames ``1/fps`` apart (10 Hz, the
paper's rate). Given each frame's time (the cameras' capture times, which the gripper's observation
carries as frame intervals, or the caller's clock), the detector resamples the stream to that rate: a
frame that comes sooner than ``RESAMPLE_INTERVALS`` intervals after the last one it took is not taken (a
30 Hz loop feeds it every third frame), and a longer gap counts the frames it missed. Without times it
takes every frame as the next one on the grid.
"""

from __future__ import annotations

import json
import logging
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import OBS_STATE

from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FLOW_PREFIX,
    FLOW_SHAPE,
    FRAME_INTERVAL_FEATURES,
    TACTILE_SENSORS,
)
from lerobot_densetact.detector.change import SQUEEZE_CHANNELS, ChangeCalibration, ChangeDetector
from lerobot_densetact.errors import PREPARE_HINT, DenseTactError
from lerobot_densetact.hub import hub_reference, pretrained_folder
from lerobot_densetact.protocol import PAPER, TrialProtocol
from lerobot_densetact.tactile.flow import (
    DEFAULT_FLOW_METHOD,
    FLOW_METHODS,
    FlowComputer,
    native_gray,
    rescale_to_interval,
)

logger = logging.getLogger(__name__)

SETTLING_FILE = "detector.json"  # beside the checkpoint's weights, written by `densetact evaluate`
PAPER_RELEASE = "paper_release"  # the paper's published flow (data/paper_npz.py), made with its Farneback
# A frame sooner than this many nominal intervals after the last one taken is left out (see the module
# docstring): under one, so that a loop a little early on the grid loses no frame; well over a half, so
# that a loop at three times the rate gives every third frame, not every second.
RESAMPLE_INTERVALS = 0.75


@cache
def _flow_worker() -> ThreadPoolExecutor:
    """The thread that computes the second sensor's flow; one for the process, so that a detector holds no
    thread of its own (LeRobot copies processor steps, and a thread pool cannot be copied)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="densetact-flow")


os.register_at_fork(after_in_child=_flow_worker.cache_clear)  # a forked child has the pool but not its thread


@dataclass(frozen=True)
class LayerEstimate:
    """What the detector believes after the latest frame."""

    probabilities: np.ndarray  # (4,) for 0, 1, 2, 3 layers
    layers: int  # the most likely count
    confidence: float  # its probability
    seen: float  # fraction of a full window seen since reset, 0..1
    settled: bool  # confident enough to act on (see Settling)
    frames: int  # frames since reset, bridged ones included
    bridged: int  # frames since reset that were repeated or missing and were filled in
    changed: bool = False  # the stack changed mid-rub (a sheet pulled out): the count is the old stack's
    changed_at: int | None = None  # the frame (since reset) at which the change was seen
    time_s: float | None = None  # the latest frame's time since the trial's first, where times are known
    age: int = 0  # frames since the window that ``probabilities`` describe ended (see ``head_every``)


@dataclass(frozen=True)
class Settling:
    """When an estimate may be acted on: once its confidence reaches ``threshold`` (calibrated on
    validation trials by :func:`~lerobot_densetact.detector.settling.calibrate_settling`), or when the
    window is full. Without a calibration only a full window settles."""

    threshold: float = float("inf")

    def settled(self, confidence: float, seen: float) -> bool:
        return seen >= 1.0 or confidence >= self.threshold

    @classmethod
    def load(cls, path: str | Path) -> Settling:
        file = Path(path) / SETTLING_FILE
        if not file.is_file():
            return cls()
        return cls(threshold=float(json.loads(file.read_text())["threshold"]))


class LayerDetector:
    """A trained layer classifier, fed one frame at a time."""

    def __init__(
        self,
        policy,
        preprocessor,
        settling: Settling | None = None,
        protocol: TrialProtocol = PAPER,
        fps: float = 10.0,
        material: str = "cloth",
        change_calibration: ChangeCalibration | None = None,
        head_every: int = 1,
    ):
        """``protocol`` and ``fps``: the trial the gripper runs (the rub teleoperator's), which places the
        rub in time for the change detector; ``material``: what it grasps, whose built-in calibration the
        change detector uses unless given ``change_calibration`` (``densetact calibrate-change``).
        ``head_every``: frames a window's head is spread over (module docstring); 1 runs it whole on every
        frame."""
        if not (isinstance(head_every, int) and head_every >= 1):
            raise DenseTactError(
                f"head_every must be a whole number of frames, 1 or more, got {head_every!r}."
            )
        self.head_every = head_every
        self.policy = policy.eval()
        self.preprocessor = preprocessor
        self.config = policy.config
        self.settling = settling or Settling()
        cfg = self.config
        self.state_names: list[str] = list(cfg.state_feature_names or [])
        self.flow_keys = [k for k in cfg.input_keys if k.startswith(FLOW_PREFIX)]
        self.sensors = [s for s in TACTILE_SENSORS if FLOW_FEATURES[s] in self.flow_keys]
        self.uses_state = OBS_STATE in cfg.input_keys
        if self.uses_state and not self.state_names:
            raise DenseTactError(
                "The checkpoint does not say how its observation.state is named (state_feature_names): "
                "train it with lerobot-train on a dataset from `densetact simulate` or `lerobot-record`."
            )
        flow_info = json.loads(cfg.flow_info) if cfg.flow_info else {}
        self.trained_flow = flow_info.get("method", DEFAULT_FLOW_METHOD)
        # The flow this detector computes from images: the training data's (None: a method it cannot make).
        self.flow_method = {PAPER_RELEASE: "farneback"}.get(self.trained_flow, self.trained_flow)
        if self.flow_method not in FLOW_METHODS:
            self.flow_method = None
        # A model trained on flow rescaled to the recording's nominal interval (`densetact prepare` with the
        # cameras' frame intervals) is given flow rescaled the same way; None: flow as computed.
        self.nominal_interval_s: float | None = flow_info.get("rescaled_to_interval_s")
        sizes = (flow_info.get("source") or {}).get("frame_size") or {}
        self.frame_sizes = {s: [tuple(x) for x in sizes[s]] for s in self.sensors if sizes.get(s)}
        self._flow = {s: FlowComputer(self.flow_method) for s in self.sensors} if self.flow_method else {}
        self.protocol, self.fps, self.material = protocol, float(fps), material
        self.change_calibration = change_calibration
        # Built at the first frame, from the channels that frame holds (a gripper without a wrench model
        # reports none); from state_names when fed state vectors.
        self.change_detector: ChangeDetector | None = None
        self.reset()

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        device: str = "cpu",
        torch_threads: int | None = 1,
        material: str = "cloth",
        protocol: TrialProtocol = PAPER,
        change_calibration: str | Path | ChangeCalibration | None = None,
        head_every: int = 1,
    ) -> LayerDetector:
        """A detector from a layer_classifier checkpoint folder (``.../pretrained_model``) or Hub model repo id
        (``owner/name[@revision]``), with the settling threshold that ``densetact evaluate`` calibrated beside
        it, if any. ``protocol``: the trial the
        gripper runs; ``change_calibration``: a file from ``densetact calibrate-change`` (or the object);
        ``head_every``: see :class:`LayerDetector`.

        ``torch_threads`` sets torch's thread count for the whole process (None leaves it): the model's
        passes on one frame are too small to share, and on a busy 2-core machine torch's default threads
        spin against OpenCV's and made them 5 to 11 times slower (``benchmarks/results/detector.md``)."""
        from lerobot_densetact.policies.layer_classifier.pretrained import load_policy

        if torch_threads is not None:
            torch.set_num_threads(torch_threads)

        if change_calibration is not None and not isinstance(change_calibration, ChangeCalibration):
            try:
                change_calibration = ChangeCalibration.load(change_calibration)
            except ValueError as e:
                raise DenseTactError(str(e)) from None
        if hub_reference(path) is not None:
            path = pretrained_folder(path, "layer_classifier checkpoint")
        policy, pre = load_policy(path, device=device)
        return cls(
            policy,
            pre,
            Settling.load(path),
            protocol=protocol,
            material=material,
            change_calibration=change_calibration,
            head_every=head_every,
        )

    # ---- state ---------------------------------------------------------------------------------------
    def reset(self) -> None:
        """A new trial: forget the previous frames, flows and tokens."""
        cfg = self.config
        self._tokens: deque[torch.Tensor] = deque(maxlen=cfg.window_span)
        self._frames = 0
        self._bridged = 0
        self._taken_s: float | None = None  # the time of the last frame taken, on the caller's clock
        self._clock_s = 0.0  # the cameras' clock, summed from the observations' frame intervals
        self._skipped_intervals: dict[str, float] = {}
        self._estimate_now: LayerEstimate | None = None
        self._head: tuple | None = None  # the head under way: its stages and the frames its window ends at
        self._published: tuple[np.ndarray, int] | None = None  # the latest finished head's output
        self._last_greys: dict[str, np.ndarray] = {}
        self._last_flows: dict[str, np.ndarray] = {}
        for computer in self._flow.values():
            computer.reset()
        if self.change_detector is not None:
            self.change_detector.reset()

    @property
    def last_flows(self) -> dict[str, np.ndarray]:
        """Each sensor's flow of the last frame taken (empty before the first): what the live view draws."""
        return self._last_flows

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.policy.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.policy.load_state_dict(state)

    # ---- inputs --------------------------------------------------------------------------------------
    def update(self, observation: dict, missed_frames: int = 0, time_s: float | None = None) -> LayerEstimate:
        """The estimate after one more robot observation (the dict ``DenseTactGripper.get_observation()``
        returns). ``missed_frames``: frames the caller knows were dropped before this one; their flow is
        bridged by sharing this frame's flow among them. ``time_s``: when the frame was taken, on any
        clock; by default the cameras' own, from the observation's frame intervals where it has them."""
        missing = [s for s in self.sensors if s not in observation]
        if missing:
            raise DenseTactError(
                f"The observation has no {missing} image (it has {sorted(observation)}): the model reads both "
                f"DenseTact sensors; record with the densetact_gripper robot, whose cameras are named "
                f"{list(TACTILE_SENSORS)}."
            )
        state = None
        if self.uses_state:
            absent = [n for n in self.state_names if n not in observation]
            if absent:
                raise DenseTactError(
                    f"The observation has no {absent}: the model reads observation.state named "
                    f"{self.state_names}. Give the gripper a wrench estimator "
                    f"(--robot.tactile_left.wrench_checkpoint) or use a model trained without the wrench."
                )
            state = np.array([observation[n] for n in self.state_names], dtype=np.float32)
        motors = {n: float(observation[n]) for n in SQUEEZE_CHANNELS if n in observation}
        intervals = None
        if self.nominal_interval_s is not None:
            keys = {s: FRAME_INTERVAL_FEATURES[s] for s in self.sensors}
            absent = [k for k in keys.values() if k not in observation]
            if absent:
                raise DenseTactError(
                    f"The observation has no {absent}: the model was trained on flow rescaled to the "
                    f"recording's {self.nominal_interval_s:g} s frame interval with each frame's own interval "
                    f"(`densetact prepare`), so it needs them; the densetact_gripper robot reports them."
                )
            intervals = {s: float(observation[k]) for s, k in keys.items()}
        if time_s is None and FRAME_INTERVAL_FEATURES[TACTILE_SENSORS[0]] in observation:
            if self._taken_s is not None:  # the trial's first frame is its time zero
                self._clock_s += float(observation[FRAME_INTERVAL_FEATURES[TACTILE_SENSORS[0]]])
            time_s = self._clock_s
        images = {s: observation[s] for s in self.sensors}
        return self.update_frames(images, state, missed_frames, motors, intervals, time_s=time_s)

    def update_frames(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray | None,
        missed_frames: int = 0,
        motors: dict[str, float] | None = None,
        intervals_s: dict[str, float] | None = None,
        time_s: float | None = None,
    ) -> LayerEstimate:
        """The estimate after one more frame: ``images`` sensor -> (H, W, 3) uint8 RGB, ``state`` in
        :attr:`state_names` order (None for a model without state inputs). ``motors``: the frame's joint
        positions by name, for the change detector; by default those of ``state``. ``intervals_s``: each
        sensor's time since its previous frame, for a model trained on rescaled flow
        (:attr:`nominal_interval_s`); None takes the frames to be the nominal interval apart. ``time_s``:
        when the frame was taken, on any clock: the stream is resampled to ``fps`` by it (module
        docstring), and the change detector compares by it."""
        if self.flow_method is None:
            raise DenseTactError(
                f"The model was trained on flow made by {self.trained_flow!r}, which the detector cannot compute "
                f"from images (it knows {list(FLOW_METHODS)}); feed it flow with update_flow(), or train on a "
                f"dataset from `densetact prepare`."
            )
        if time_s is not None:
            if self._taken_s is not None:
                gap = (float(time_s) - self._taken_s) * self.fps
                if gap < RESAMPLE_INTERVALS and self._estimate_now is not None:
                    if intervals_s is not None:  # the next frame taken spans this one's interval too
                        for s, dt in intervals_s.items():
                            self._skipped_intervals[s] = self._skipped_intervals.get(s, 0.0) + dt
                    return self._estimate_now
                missed_frames = max(int(missed_frames), round(gap) - 1)
            self._taken_s = float(time_s)
            if intervals_s is not None and self._skipped_intervals:
                intervals_s = {s: dt + self._skipped_intervals.get(s, 0.0) for s, dt in intervals_s.items()}
            self._skipped_intervals = {}
        for sensor in self.sensors:
            self._check_image(sensor, np.asarray(images[sensor]))
        # Each frame in grey at its own size, once: the flow and the change detector both start from it.
        greys = {s: native_gray(images[s]) for s in self.sensors}
        repeated = bool(self._last_greys) and all(
            np.array_equal(greys[s], self._last_greys[s]) for s in self.sensors
        )
        if repeated:  # a camera that gave the same frame again: the motion did not stop
            flows = {s: self._last_flows[s] for s in self.sensors}
        else:
            flows = self._flows_of(greys)
            if self.nominal_interval_s is not None and intervals_s is not None:
                flows = {
                    s: rescale_to_interval(f, intervals_s[s], self.nominal_interval_s)
                    for s, f in flows.items()
                }
        self._last_greys = greys
        rescaled = self.nominal_interval_s is not None and intervals_s is not None
        return self.update_flow(
            flows,
            state,
            missed_frames,
            bridged=repeated,
            motors=motors,
            rescaled=rescaled,
            images=greys,
            time_s=time_s,
        )

    def update_flow(
        self,
        flows: dict[str, np.ndarray],
        state: np.ndarray | None,
        missed_frames: int = 0,
        bridged: bool = False,
        motors: dict[str, float] | None = None,
        rescaled: bool = False,
        images: dict[str, np.ndarray] | None = None,
        time_s: float | None = None,
    ) -> LayerEstimate:
        """The estimate after one more frame given its flow (sensor -> (2, 96, 128), as in a prepared
        dataset) instead of its images: for prepared datasets, and the last step of :meth:`update`.
        ``rescaled``: the flow is already per nominal frame interval, so frames missed before it repeat it
        without sharing its magnitude. ``images``: the frames the flow came from ((H, W, 3) RGB or (H, W)
        grey), and ``time_s`` when they were taken, for the change detector."""
        for sensor in self.sensors:
            if sensor not in flows:
                raise DenseTactError(f"No flow for {sensor}: the model reads {self.sensors}. {PREPARE_HINT}.")
            if tuple(np.shape(flows[sensor])) != FLOW_SHAPE:
                raise DenseTactError(
                    f"The {sensor} flow has shape {np.shape(flows[sensor])}, not {FLOW_SHAPE}. {PREPARE_HINT}."
                )
        self._last_flows = {s: np.asarray(flows[s], dtype=np.float32) for s in self.sensors}
        steps = 1 + max(0, int(missed_frames))
        per_step = dict(self._last_flows)
        if steps > 1 and not rescaled:  # the flow spans several frame intervals: share its magnitude
            for sensor, flow in per_step.items():
                flow = flow.copy()
                flow[0] /= steps
                per_step[sensor] = flow
        token = self._token(per_step, state)
        for _ in range(steps):
            self._tokens.append(token)
        self._watch(state, motors, steps, images, time_s)
        self._frames += steps
        self._bridged += steps - 1 + int(bridged)
        self._estimate_now = self._estimate()
        return self._estimate_now

    def _watch(
        self,
        state: np.ndarray | None,
        motors: dict[str, float] | None,
        steps: int,
        images: dict[str, np.ndarray] | None,
        time_s: float | None,
    ) -> None:
        """Feed the change detector this frame's joints and images (missed frames are holes to it). What
        it watches is what the trial's first frame held; a trial with neither is not watched."""
        if motors is None and state is not None:
            motors = {
                n: float(v) for n, v in zip(self.state_names, state, strict=True) if n in SQUEEZE_CHANNELS
            }
        if self.change_detector is None and self._frames == 0 and (motors or images):
            names = [n for n in SQUEEZE_CHANNELS if n in motors]
            self.change_detector = ChangeDetector(
                names,
                fps=self.fps,
                protocol=self.protocol,
                material=self.material,
                calibration=self.change_calibration,
            )
        if self.change_detector is None:
            return
        absent = [n for n in self.change_detector.names if n not in (motors or {})]
        if images is not None:
            images = {s: images[s] for s in self.sensors}
        if absent:
            raise DenseTactError(
                f"This frame has no {absent}, which the trial's first frame had: the change detector compares "
                f"each channel with the same one a rub period earlier. Give every frame the same entries."
            )
        values = np.array([motors[n] for n in self.change_detector.names]) if motors else None
        self.change_detector.update(values, images, steps=steps, time_s=time_s)

    def _flows_of(self, greys: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Each sensor's flow of its new frame, the sensors' at once: the others' in a worker thread while
        this one computes the first's (OpenCV lets go of the GIL), so that two cores share the flow
        (``benchmarks/results/detector_side_by_side.md``)."""
        first, *others = self.sensors
        pending = {s: _flow_worker().submit(self._flow[s], greys[s]) for s in others}
        flows = {first: self._flow[first](greys[first])}
        flows.update({s: job.result() for s, job in pending.items()})
        return flows

    def _check_image(self, sensor: str, image: np.ndarray) -> None:
        if image.ndim != 3 or image.shape[2] != 3:
            raise DenseTactError(
                f"The {sensor} image has shape {image.shape}; an (H, W, 3) RGB frame is needed."
            )
        size = (int(image.shape[1]), int(image.shape[0]))
        trained = self.frame_sizes.get(sensor)
        if trained and size not in trained:
            w, h = trained[0]
            raise DenseTactError(
                f"The {sensor} frames are {size[0]}x{size[1]}; the model was trained on {w}x{h} frames, and flow "
                f"magnitudes depend on the resolution. Set --robot.{sensor}.width={w} --robot.{sensor}.height={h}, "
                f"or train a model on recordings at this size."
            )

    # ---- the model -----------------------------------------------------------------------------------
    @torch.no_grad()
    def _token(self, flows: dict[str, np.ndarray], state: np.ndarray | None) -> torch.Tensor:
        batch: dict = {FLOW_FEATURES[s]: torch.from_numpy(flows[s]).unsqueeze(0) for s in self.sensors}
        if self.uses_state:
            batch[OBS_STATE] = torch.from_numpy(np.asarray(state, dtype=np.float32)).unsqueeze(0)
        batch["task"] = [""]
        batch = self.preprocessor(batch)
        tokens, _ = self.policy.model.tokens(batch)
        return tokens[0, 0]

    @torch.no_grad()
    def _estimate(self) -> LayerEstimate:
        """This frame's estimate: the current window's, or with ``head_every`` > 1 the latest window whose
        head has finished (its age in frames said), one step of the next window's head run meanwhile."""
        cfg = self.config
        span = cfg.window_span
        # A window's head starts: the trial's first window as far as seen, or the latest full one.
        if self._head is None:
            tokens = list(self._tokens)
            picked = (
                tokens[:: cfg.frame_stride] if self._frames <= span else tokens[-span :: cfg.frame_stride]
            )
            # Only the frames seen: attention and the mean over them are those of the padded window with its
            # padding masked, and no mask is needed.
            x = torch.stack(picked).unsqueeze(0)
            stages = 1 if self._published is None else self.head_every
            self._head = (self.policy.model.embed_window_in_stages(x, stages), self._frames)
        stages, started_at = self._head
        latent = next(stages)
        if latent is not None:
            self._head = None
            probs = torch.softmax(self.policy.model.head(latent), dim=-1)[0].cpu().numpy()
            self._published = (probs.astype(np.float32), started_at)
        probs, window_end = self._published
        layers = int(probs.argmax())
        seen = min(1.0, window_end / span)
        confidence = float(probs[layers])
        change = self.change_detector.change if self.change_detector is not None else None
        return LayerEstimate(
            probabilities=probs,
            layers=layers,
            confidence=confidence,
            seen=seen,
            settled=change is None and self.settling.settled(confidence, seen),
            frames=self._frames,
            bridged=self._bridged,
            changed=change is not None,
            changed_at=None if change is None else change.frame,
            time_s=None if self.change_detector is None else self.change_detector.time_s,
            age=self._frames - window_end,
        )
