"""The layer probabilities as an observation feature, added inside any policy's preprocessor.

The feature is ``observation.environment_state``: four floats, P(0, 1, 2, 3 layers). That key because it
is the one extra input LeRobot's policies read as it is: ACT gives it an encoder token of its own and does
not normalise it (its normalisation mapping has no ``ENV`` entry), Diffusion and VQ-BeT condition on it.
Packing the probabilities into ``observation.state`` would change the vector the robot reports (under
``lerobot-rollout`` the state is rebuilt from the robot's ``.pos`` readings every tick, so it could not
carry them), and any other ``observation.*`` key is typed STATE and ignored by ACT.

:class:`LayerProbabilitiesStep` holds a :class:`~lerobot_densetact.detector.LayerDetector`, fed one frame a
call, as ``lerobot-rollout`` calls a preprocessor. Saved with the pipeline, it writes the classifier's
config into the pipeline JSON and its weights (and its own normalisation stats) into the step's
safetensors file, so a policy folder carries its detector. Where the batch already has the feature (a
dataset written by ``densetact add-layers``, under ``lerobot-train``) the step passes it through, so that
training and deployment see the same numbers: the detector's estimate from the frames since the trial
started, frame by frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
import numpy as np
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE, POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_densetact.constants import FRAME_INTERVAL_FEATURES, NUM_CLASSES, POSITION_FEATURES
from lerobot_densetact.errors import DenseTactError

LAYER_FEATURE = OBS_ENV_STATE
LAYER_NAMES: list[str] = [f"p_{k}_layers" for k in range(NUM_CLASSES)]
LAYER_STEP = "densetact_layer_probabilities"
ADD_LAYERS_HINT = "write the feature into the dataset with `densetact add-layers` and train on that copy"


def image_to_frame(image: torch.Tensor) -> np.ndarray:
    """A LeRobot image of one frame ((1, 3, H, W) or (3, H, W) float in [0, 1]) as the (H, W, 3) uint8 RGB
    frame the camera gave (LeRobot divided it by 255, so this is exact)."""
    if image.ndim == 4:
        image = image[0]
    return (image.detach().permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()


class DetectorFeed:
    """Feeds a detector from a policy batch of one frame (what ``lerobot-rollout`` gives a policy).

    ``state_names`` names the batch's ``observation.state`` entries. Under ``lerobot-rollout`` (LeRobot 0.6)
    these are only the joints' ``<joint>.pos``: the rollout keeps no other float of the robot, so a
    detector that reads the wrench cannot run there. Entries of the detector's state that it does not read
    (the currents, and the wrench for a joints-only model) are given as 0.
    """

    def __init__(self, detector, state_names: list[str]):
        self.detector = detector
        self.state_names = list(state_names)
        needed = detector.config.state_inputs
        missing = [n for n in needed if n not in self.state_names]
        if missing:
            raise DenseTactError(
                f"The detector reads {missing}, which the observation.state it is given does not hold (it "
                f"holds {self.state_names}; lerobot-rollout passes a policy only the joints' .pos). Use a "
                "detector trained without the wrench: lerobot-train --policy.type=layer_classifier "
                "--policy.inputs=[flow_left,flow_right,joints]."
            )
        self._take = [
            (i, self.state_names.index(n)) for i, n in enumerate(detector.state_names) if n in needed
        ]
        # The cameras' frame intervals, where the batch's state holds them (lerobot-rollout's does not: the
        # flow is then taken to be the nominal interval apart).
        self._intervals = {
            s: self.state_names.index(FRAME_INTERVAL_FEATURES[s])
            for s in detector.sensors
            if FRAME_INTERVAL_FEATURES[s] in self.state_names
        }

    def __call__(self, observation: dict[str, Any]):
        """The detector's estimate after the batch's frame."""
        det = self.detector
        images = {}
        for sensor in det.sensors:
            key = f"{OBS_IMAGES}.{sensor}"
            if key not in observation:
                raise DenseTactError(
                    f"The batch has no {key} (it has {sorted(observation)}): the detector reads the "
                    f"{list(det.sensors)} images. Record with the densetact_gripper robot."
                )
            image = observation[key]
            if image.ndim == 4 and image.shape[0] != 1:
                raise DenseTactError(
                    f"The batch holds {image.shape[0]} frames without {LAYER_FEATURE}: the detector follows "
                    f"one stream a frame at a time, as lerobot-rollout calls it. For a dataset, {ADD_LAYERS_HINT}."
                )
            images[sensor] = image_to_frame(image)
        state = None
        if det.uses_state:
            given = observation[OBS_STATE].reshape(-1).detach().cpu().numpy()
            if given.shape[0] != len(self.state_names):
                raise DenseTactError(
                    f"observation.state has {given.shape[0]} entries, but the layer step was told it holds "
                    f"{self.state_names}; pass its names as state_names."
                )
            state = np.zeros(len(det.state_names), dtype=np.float32)
            for i, j in self._take:
                state[i] = given[j]
        intervals = None
        if self._intervals and len(self._intervals) == len(det.sensors):
            given = observation[OBS_STATE].reshape(-1).detach().cpu().numpy()
            intervals = {s: float(given[j]) for s, j in self._intervals.items()}
        return det.update_frames(images, state, intervals_s=intervals)


def detector_from_config(config_dict: dict, settling_threshold: float | None):
    """A detector with the classifier's architecture, untrained: its weights come from ``load_state_dict``."""
    from lerobot_densetact.detector import LayerDetector, Settling
    from lerobot_densetact.policies.layer_classifier import (
        LayerClassifierConfig,
        LayerClassifierPolicy,
        make_layer_classifier_pre_post_processors,
    )

    config = draccus.decode(LayerClassifierConfig, {**config_dict, "device": "cpu"})
    policy = LayerClassifierPolicy(config)
    pre, _ = make_layer_classifier_pre_post_processors(config)
    threshold = math.inf if settling_threshold is None else settling_threshold
    return LayerDetector(policy, pre, Settling(threshold))


@ProcessorStepRegistry.register(LAYER_STEP)
@dataclass
class LayerProbabilitiesStep(ObservationProcessorStep):
    """Adds ``observation.environment_state`` = P(0..3 layers) from a streaming layer detector.

    Build it with :meth:`from_pretrained` (a layer_classifier checkpoint) or put it into a trained policy's
    saved preprocessor with :func:`add_layer_step`. ``state_names``: what the batch's ``observation.state``
    holds (default: the joints' ``.pos``, what lerobot-rollout gives a policy of this gripper).
    """

    detector_config: dict | None = None
    settling_threshold: float | None = None
    state_names: list[str] = field(default_factory=lambda: list(POSITION_FEATURES))
    detector: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.detector is None:
            if self.detector_config is None:
                raise DenseTactError(
                    f"{LAYER_STEP} needs a detector: build it with LayerProbabilitiesStep.from_pretrained(path)."
                )
            self.detector = detector_from_config(self.detector_config, self.settling_threshold)
        self.feed = DetectorFeed(self.detector, self.state_names)
        self.last_estimate = None

    @classmethod
    def from_pretrained(cls, detector_path: str | Path, state_names: list[str] | None = None):
        from lerobot_densetact.detector import LayerDetector

        detector = LayerDetector.from_pretrained(detector_path, device="cpu")
        names = list(POSITION_FEATURES) if state_names is None else list(state_names)
        return cls(state_names=names, detector=detector)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if LAYER_FEATURE in observation:
            width = observation[LAYER_FEATURE].shape[-1]
            if width != NUM_CLASSES:
                raise DenseTactError(
                    f"The batch's {LAYER_FEATURE} has {width} entries, not the {NUM_CLASSES} layer "
                    "probabilities: the dataset carries another environment state, which this step would "
                    "overwrite. Remove the step or that feature."
                )
            return observation
        self.last_estimate = self.feed(observation)
        like = observation[f"{OBS_IMAGES}.{self.detector.sensors[0]}"]
        observation[LAYER_FEATURE] = torch.from_numpy(self.last_estimate.probabilities).to(like.device)[None]
        return observation

    def reset(self) -> None:
        """A new trial: the detector forgets its frames."""
        self.detector.reset()
        self.last_estimate = None

    def get_config(self) -> dict[str, Any]:
        threshold = self.detector.settling.threshold
        return {
            "detector_config": draccus.encode(self.detector.config),
            "settling_threshold": None if math.isinf(threshold) else float(threshold),
            "state_names": list(self.state_names),
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The classifier's weights (``model.*``) and its preprocessor's stats (``pre.<step>.*``)."""
        state = {f"model.{k}": v.detach().cpu().contiguous() for k, v in self.detector.state_dict().items()}
        for i, step in enumerate(self.detector.preprocessor.steps):
            state.update({f"pre.{i}.{k}": v.cpu().contiguous() for k, v in step.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        model = {k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")}
        self.detector.load_state_dict(model)
        for i, step in enumerate(self.detector.preprocessor.steps):
            prefix = f"pre.{i}."
            sub = {k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)}
            if sub:
                step.load_state_dict(sub)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        features[PipelineFeatureType.OBSERVATION][LAYER_FEATURE] = PolicyFeature(
            type=FeatureType.ENV, shape=(NUM_CLASSES,)
        )
        return features


def add_layer_step(policy_path: str | Path, detector_path: str | Path, state_names: list[str] | None = None):
    """Put a :class:`LayerProbabilitiesStep` into the saved preprocessor of a trained policy (in place),
    before its ``device_processor``, and return the pipeline.

    The policy must read ``observation.environment_state`` (trained on a dataset from
    ``densetact add-layers``); afterwards ``lerobot-rollout --policy.path=<policy_path>`` computes the
    feature live from the tactile images."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.processor import PolicyProcessorPipeline

    policy_path = Path(policy_path)
    config = PreTrainedConfig.from_pretrained(policy_path)
    feature = (config.input_features or {}).get(LAYER_FEATURE)
    if feature is None or tuple(feature.shape) != (NUM_CLASSES,):
        raise DenseTactError(
            f"The policy at {policy_path} does not read {LAYER_FEATURE} ({NUM_CLASSES},): {ADD_LAYERS_HINT}."
        )
    filename = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json"
    pipeline = PolicyProcessorPipeline.from_pretrained(policy_path, config_filename=filename)
    steps = [s for s in pipeline.steps if not isinstance(s, LayerProbabilitiesStep)]
    names = [getattr(type(s), "_registry_name", None) for s in steps]
    at = names.index("device_processor") if "device_processor" in names else len(steps)
    steps.insert(at, LayerProbabilitiesStep.from_pretrained(detector_path, state_names))
    pipeline.steps = steps
    pipeline.save_pretrained(policy_path, config_filename=filename)
    return pipeline
