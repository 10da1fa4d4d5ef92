"""Configuration of the layer classifier (``--policy.type=layer_classifier``).

Defaults are the paper's model (Dhawan et al., arXiv 2409.09849) as its text describes it, corrected: a
shared per-frame CNN on both sensors' flow magnitude, wrench and joint MLPs, a 3-layer transformer encoder
over a 200-frame window that attends over time, masked mean over time, a 160-40-4 head, cross-entropy on
logits. ``--policy.architecture=original`` is the paper's reference code layer for layer instead (the model
that produced its published accuracies; docs/classifier.md lists every difference). Every row of the
paper's ablation table is a choice of ``inputs``, ``flow_backbone``, ``head`` and ``n_frames``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import OBS_STATE

from lerobot_densetact.constants import (
    CLASSIFIER_INPUTS,
    FLOW_FEATURES,
    NUM_CLASSES,
    POSITION_FEATURES,
    TACTILE_LEFT,
    TACTILE_RIGHT,
    WRENCH_FEATURES,
)
from lerobot_densetact.errors import PREPARE_HINT, DenseTactError

from .optim import PeriodicResetAdamConfig

logger = logging.getLogger(__name__)

LAYER_CLASSIFIER = "layer_classifier"

# Input names (``--policy.inputs``). "flow_angle_left" is the left sensor's flow direction, encoded as the
# magnitude-weighted unit vector (see modeling_layer_classifier.encode_flow_angle).
FLOW_LEFT, FLOW_RIGHT, FLOW_ANGLE_LEFT, WRENCH, JOINTS = CLASSIFIER_INPUTS
BACKBONES: tuple[str, ...] = ("cnn", "cnn_bn", "resnet18")
HEADS: tuple[str, ...] = ("transformer", "none")
RECIPES: tuple[str, ...] = ("fast", "paper")
# ``--policy.architecture``: "corrected" (the default) or "original", the reference code's models/*.py layer
# for layer. What "original" changes, each traced to that code (models/Transformer_Encoder_FlowForceJoint.py):
# no ReLU between the CNN's two Linear layers (CNN*: Linear, Dropout, Linear) nor, by default, in the head;
# the flow angle as a raw map through the shared magnitude CNN; no projection to a multiple of the heads;
# the positional encoding starting at zeros; PyTorch's default initialisation; softmax outputs with
# cross-entropy applied to them; raw inputs (flow in px, state not normalised); attention over the batch.
CORRECTED, ORIGINAL = "corrected", "original"
ARCHITECTURES: tuple[str, ...] = (CORRECTED, ORIGINAL)
# ``--policy.attention_over``: "time" (batch_first=True on (batch, time, feature) tensors) or "batch", the
# reference code's encoder layer (batch_first=False fed the same tensors): at each frame, the windows of a
# batch attend to each other, and a window alone (batch 1, as its validation and test loaders ran) sees
# no other frame. That is what produced the published 98.21 % on cloth.
ATTENTION_AXES: tuple[str, ...] = ("time", "batch")


@PreTrainedConfig.register_subclass(LAYER_CLASSIFIER)
@dataclass
class LayerClassifierConfig(PreTrainedConfig):
    """How many layers (0..3) of cloth or paper the gripper holds, from a window of tactile data.

    Window: ``observation_delta_indices`` = ``0, s, 2s, ... (n_frames-1)*s`` (s = ``frame_stride``): the
    window *starts* at the sampled frame and looks forward, so a window sampled at frame 0 covers the grasp
    and the rub, like the paper's. Frames past the episode end are padding (``*_is_pad``), masked out of
    the CNN, the attention and the mean. ``pad_windows=False`` forbids padding: every window must fit in its
    episode (an error names the short episodes), and training samples only full windows.
    ``drop_n_last_frames`` (read by lerobot-train's sampler) is set from the data when left at None: the
    largest value that keeps every training episode's frame 0 (so windows are full where episodes allow).

    Train/test separation: the policy reads ``<dataset root>/meta/split.json`` (written by
    ``densetact prepare``) when lerobot-train builds it, and only ``train`` episodes enter the training
    loss; ``test`` episodes never enter any loss (also not lerobot-train's eval loss), and the state
    normalisation stats are recomputed from the training episodes only. Pass
    ``--dataset.episodes=[train ids]`` as well so that no time is spent loading other episodes.
    """

    n_obs_steps: int = 1

    # Window.
    n_frames: int = 200
    frame_stride: int = 1
    pad_windows: bool = True
    drop_n_last_frames: int | None = None

    # "corrected" (default) or "original" (the reference code's layers; see ARCHITECTURES above).
    architecture: str = CORRECTED
    # "time" or "batch" (see ATTENTION_AXES); None: the architecture's, "time" corrected, "batch" original.
    attention_over: str | None = None
    # A ReLU between the head's two Linear layers. None: the architecture's, yes corrected, no original (the
    # reference code's CNN* transformer models on S1 flow and on S1 + S2 flow alone have one: set true).
    head_relu: bool | None = None

    # Inputs and architecture (the ablation switches).
    inputs: list[str] = field(default_factory=lambda: [FLOW_LEFT, FLOW_RIGHT, WRENCH, JOINTS])
    flow_backbone: str = "cnn"  # cnn | cnn_bn (the paper's CNN*) | resnet18 (torchvision, random init)
    head: str = "transformer"  # transformer | none (naive per-window classifier: masked mean of frames)
    flow_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    flow_hidden_dim: int = 512
    flow_dim: int = 60
    flow_angle_dim: int = 40  # corrected only: the original's angle goes through the flow CNN (flow_dim)
    cnn_dropout: float = 0.5  # cnn_bn only
    # torchvision weights of the resnet18 backbone (None: random init, no download). The reference code
    # used ImageNet's, `IMAGENET1K_V1` (torchvision's `pretrained=True`), which torchvision downloads once.
    resnet18_weights: str | None = None
    wrench_dims: list[int] = field(default_factory=lambda: [64, 32, 24])
    joint_dims: list[int] = field(default_factory=lambda: [64, 32, 16])
    n_heads: int = 8
    n_layers: int = 3
    dim_feedforward: int = 2048
    dropout: float = 0.1
    head_hidden_dim: int = 40
    num_classes: int = NUM_CLASSES

    # Flow magnitude is in pixels of the 768x1024 image (about 0-30 px); it is divided by this scale.
    # None: the architecture's, 10 corrected, 1 original (its model read the flow in px).
    flow_scale_px: float | None = None
    # Mean/std normalise observation.state (sets normalization_mapping's STATE). None: the architecture's,
    # yes corrected, no original (its model read the wrench in N and the joints in rad).
    normalize_state: bool | None = None
    # Names of observation.state's entries (filled from the dataset; joints and wrench are found by name).
    state_feature_names: list[str] | None = None

    # Data split (see the class docstring).
    train_split: str = "train"
    holdout_split: str = "test"
    train_episodes: list[int] | None = None
    holdout_episodes: list[int] | None = None
    train_only_stats: bool = True

    # Provenance, for the model card (filled from the dataset when training).
    dataset_repo_id: str | None = None
    dataset_fingerprint: str | None = None  # data.checks.dataset_fingerprint of the training dataset
    flow_info: str | None = None  # the dataset's meta/flow.json, as JSON text

    # Training recipe: "fast" (AdamW) or "paper" (Adam 5e-5, state reset every 10 epochs, clip 1.0; also pass
    # --batch_size=2). The fast recipe's rate was chosen on validation trials by benchmarks/bench_accuracy.py
    # (docs/classifier.md#recipes): at 1e-3 this post-norm transformer collapsed to one answer on 112
    # training trials, at 3e-4 it learned.
    recipe: str = "fast"
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-2
    optimizer_grad_clip_norm: float = 1.0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # flow: scaled by flow_scale_px in the model
            "STATE": NormalizationMode.MEAN_STD,  # observation.state: set from normalize_state
            "ACTION": NormalizationMode.IDENTITY,  # unused
        }
    )

    push_to_hub: bool = False

    def __post_init__(self):
        super().__post_init__()
        original = self.architecture == ORIGINAL
        if self.attention_over is None:
            self.attention_over = "batch" if original else "time"
        if self.head_relu is None:
            self.head_relu = not original
        if self.flow_scale_px is None:
            self.flow_scale_px = 1.0 if original else 10.0
        if self.normalize_state is None:  # corrected: as normalization_mapping says (MEAN_STD by default)
            identity = self.normalization_mapping.get("STATE") is NormalizationMode.IDENTITY
            self.normalize_state = not (original or identity)
        self.normalization_mapping = {
            **self.normalization_mapping,
            "STATE": NormalizationMode.MEAN_STD if self.normalize_state else NormalizationMode.IDENTITY,
        }
        try:
            self._validate()
        except DenseTactError as e:
            # LeRobot's parser tries each policy type in turn and reports only that this one "couldn't be
            # instantiated": say why first, on stderr, where the user will look.
            logger.error(f"--policy.type={LAYER_CLASSIFIER}: {e}")
            raise

    def _validate(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise DenseTactError(
                f"architecture must be one of {list(ARCHITECTURES)}, got {self.architecture!r}."
            )
        if self.attention_over not in ATTENTION_AXES:
            raise DenseTactError(
                f"attention_over must be one of {list(ATTENTION_AXES)}, got {self.attention_over!r}."
            )
        if self.flow_scale_px <= 0:
            raise DenseTactError(f"flow_scale_px must be > 0, got {self.flow_scale_px}.")
        unknown = [name for name in self.inputs if name not in CLASSIFIER_INPUTS]
        if unknown or not self.inputs:
            raise DenseTactError(
                f"Unknown or empty inputs {unknown or self.inputs}: choose from {list(CLASSIFIER_INPUTS)}."
            )
        if len(set(self.inputs)) != len(self.inputs):
            raise DenseTactError(f"Duplicate inputs in {self.inputs}.")
        if self.flow_backbone not in BACKBONES:
            raise DenseTactError(
                f"flow_backbone must be one of {list(BACKBONES)}, got {self.flow_backbone!r}."
            )
        if self.head not in HEADS:
            raise DenseTactError(f"head must be one of {list(HEADS)}, got {self.head!r}.")
        if self.recipe not in RECIPES:
            raise DenseTactError(f"recipe must be one of {list(RECIPES)}, got {self.recipe!r}.")
        if self.n_frames < 1 or self.frame_stride < 1:
            raise DenseTactError("n_frames and frame_stride must be >= 1.")
        if self.num_classes != NUM_CLASSES:
            raise DenseTactError(f"num_classes is fixed at {NUM_CLASSES} (0 to {NUM_CLASSES - 1} layers).")
        if self.n_obs_steps != 1:
            raise DenseTactError("n_obs_steps must be 1: the window is set by n_frames and frame_stride.")

    @property
    def window_span(self) -> int:
        """Frames from the first to the last frame of a window, inclusive."""
        return (self.n_frames - 1) * self.frame_stride + 1

    @property
    def uses_flow(self) -> bool:
        return any(name in self.inputs for name in (FLOW_LEFT, FLOW_RIGHT, FLOW_ANGLE_LEFT))

    @property
    def uses_state(self) -> bool:
        return WRENCH in self.inputs or JOINTS in self.inputs

    @property
    def state_inputs(self) -> list[str]:
        """The ``observation.state`` entries that ``inputs`` read: the wrench and/or the joint angles."""
        return [
            *(WRENCH_FEATURES if WRENCH in self.inputs else ()),
            *(POSITION_FEATURES if JOINTS in self.inputs else ()),
        ]

    @property
    def input_keys(self) -> list[str]:
        """The dataset features that ``inputs`` read: the flow of each sensor used, and the state."""
        keys = []
        if FLOW_LEFT in self.inputs or FLOW_ANGLE_LEFT in self.inputs:
            keys.append(FLOW_FEATURES[TACTILE_LEFT])
        if FLOW_RIGHT in self.inputs:
            keys.append(FLOW_FEATURES[TACTILE_RIGHT])
        if self.uses_state:
            keys.append(OBS_STATE)
        return keys

    def get_optimizer_preset(self):
        if self.recipe == "paper":
            return PeriodicResetAdamConfig()
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:
        missing = [key for key in self.input_keys if key not in (self.input_features or {})]
        if missing:
            raise DenseTactError(
                f"The layer classifier's inputs {self.inputs} need the features {missing}, which the "
                f"dataset does not have. Flow features come from `densetact prepare`: {PREPARE_HINT}."
            )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(0, self.window_span, self.frame_stride))

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None
