"""The layer classifier: tactile flow, wrench and joints over a window -> 0, 1, 2 or 3 layers.

By default built as the paper describes, with its reference code's bugs fixed: the transformer attends over
time (``batch_first=True`` with (batch, time, feature) tensors) and the loss is cross-entropy on logits.
``architecture="original"`` builds the reference code's models (``models/*.py`` of
armlabstanford/dynamic_cloth_detection) layer for layer, so that the published numbers can be reproduced
and the correction measured against them; the configuration's ``ARCHITECTURES`` comment lists what differs.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FLOW_PREFIX,
    NUM_CLASSES,
    POSITION_FEATURES,
    STATE_FEATURES,
    TACTILE_LEFT,
    TACTILE_RIGHT,
    WRENCH_FEATURES,
)
from lerobot_densetact.data.checks import dataset_fingerprint
from lerobot_densetact.data.labels import parse_task
from lerobot_densetact.data.prepare import check_finished
from lerobot_densetact.errors import PREPARE_HINT, DenseTactError

from .configuration_layer_classifier import (
    FLOW_ANGLE_LEFT,
    FLOW_LEFT,
    FLOW_RIGHT,
    JOINTS,
    LAYER_CLASSIFIER,
    ORIGINAL,
    WRENCH,
    LayerClassifierConfig,
)
from .training_data import adopt_split

# Beside each checkpoint: the mean training loss of every epoch so far, which the reference code's early-stop
# rule reads (lerobot_densetact.eval.checkpoint.original_stop_epoch).
TRAIN_LOSS_FILE = "train_loss.json"

logger = logging.getLogger(__name__)


def labels_from_tasks(tasks: list[str] | tuple[str, ...] | str) -> Tensor:
    """Class indices (= layer counts) from task strings; an error names the format or the class limit."""
    if isinstance(tasks, str):
        tasks = [tasks]
    labels = []
    for task in tasks:
        label = parse_task(task)
        if label.layers >= NUM_CLASSES:
            raise DenseTactError(
                f"The task {task!r} has {label.layers} layers, but the layer classifier has {NUM_CLASSES} "
                f"classes: 0 to {NUM_CLASSES - 1} layers. Leave such episodes out (--dataset.episodes)."
            )
        labels.append(label.layers)
    return torch.tensor(labels, dtype=torch.long)


def encode_flow_angle(magnitude: Tensor, angle: Tensor) -> Tensor:
    """The flow direction as the magnitude-weighted unit vector ``(m cos a, m sin a)``, i.e. the flow itself.

    Raw angles jump by 2*pi at the wrap and are noise where nothing moves; the vector is continuous in the
    angle and fades out with the magnitude, so a CNN can pool it (block means of vectors are meaningful).
    """
    return torch.stack([magnitude * torch.cos(angle), magnitude * torch.sin(angle)], dim=-3)


def mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class FlowCNN(nn.Module):
    """Per-frame CNN: 3x3 stride-2 convs (1-16-32-64-128: 96x128 -> 6x8), then 6144-512-``out_dim``.

    Each conv is followed by ReLU (``cnn_bn``: BatchNorm, then ReLU). Between the two Linear layers the
    corrected model has a ReLU (``cnn_bn``: ReLU, Dropout); the original has none (``cnn_bn``: Dropout only),
    so its two Linear layers compose to one linear map."""

    def __init__(self, config: LayerClassifierConfig, in_channels: int, out_dim: int, hw: tuple[int, int]):
        super().__init__()
        bn = config.flow_backbone == "cnn_bn"
        convs: list[nn.Module] = []
        c = in_channels
        for out_c in config.flow_channels:
            convs.append(nn.Conv2d(c, out_c, kernel_size=3, stride=2, padding=1))
            if bn:
                convs.append(nn.BatchNorm2d(out_c))
            convs.append(nn.ReLU())
            c = out_c
        self.convs = nn.Sequential(*convs)
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, in_channels, *hw)).numel()
        fc: list[nn.Module] = [nn.Flatten(), nn.Linear(flat, config.flow_hidden_dim)]
        if config.architecture != ORIGINAL:
            fc.append(nn.ReLU())
        if bn:
            fc.append(nn.Dropout(config.cnn_dropout))
        fc.append(nn.Linear(config.flow_hidden_dim, out_dim))
        self.fc = nn.Sequential(*fc)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.convs(x))


class FlowResNet18(nn.Module):
    """torchvision's ResNet-18 with a ``out_dim`` Linear for its classifier.

    Corrected: its first conv takes the flow channels. Original: the stock 3-channel first conv, fed the
    one flow map repeated 3 times, as the reference code expands its magnitude. ``weights`` (torchvision's
    name, e.g. ``IMAGENET1K_V1``; None: random init, no download) are loaded before the classifier is
    replaced."""

    def __init__(self, in_channels: int, out_dim: int, weights: str | None = None, original: bool = False):
        super().__init__()
        import torchvision

        if weights is None:
            net = torchvision.models.resnet18(weights=None, num_classes=out_dim)
        else:  # ImageNet's classifier is 1000-way
            net = torchvision.models.resnet18(weights=weights)
            net.fc = nn.Linear(net.fc.in_features, out_dim)
        self.repeat = 3 if original else 1
        if not original:
            net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.net = net

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x.expand(-1, self.repeat, -1, -1) if self.repeat > 1 else x)


def make_backbone(config: LayerClassifierConfig, in_channels: int, out_dim: int, hw) -> nn.Module:
    if config.flow_backbone == "resnet18":
        return FlowResNet18(in_channels, out_dim, config.resnet18_weights, config.architecture == ORIGINAL)
    return FlowCNN(config, in_channels, out_dim, hw)


def _per_valid_frame(module: nn.Module, x: Tensor, valid: Tensor, out_dim: int) -> Tensor:
    """Apply ``module`` to the valid frames of ``x`` (B, T, ...) only; padding frames get zeros.

    Padding frames never reach the network, so they cannot shift BatchNorm statistics or cost time.
    """
    b, t = x.shape[:2]
    out = x.new_zeros(b, t, out_dim)
    if valid.any():
        out[valid] = module(x[valid])
    return out


class LayerClassifierModel(nn.Module):
    """Per-frame tokens (flow features of each sensor, flow angle, wrench, joints, concatenated), the
    encoder, the mean over time and the head. ``forward`` returns the head's output: the logits; the original
    architecture's softmax and its loss on the softmax live in :class:`LayerClassifierPolicy`."""

    def __init__(self, config: LayerClassifierConfig):
        super().__init__()
        self.config = config
        original = config.architecture == ORIGINAL
        features = config.input_features or {}
        self.state_names = list(config.state_feature_names or STATE_FEATURES)
        hw = (96, 128)
        for key in (FLOW_FEATURES[TACTILE_LEFT], FLOW_FEATURES[TACTILE_RIGHT]):
            if key in features:
                hw = tuple(features[key].shape[-2:])
                break
        token_dim = 0
        self.flow_sensors = [
            s for s, name in ((TACTILE_LEFT, FLOW_LEFT), (TACTILE_RIGHT, FLOW_RIGHT)) if name in config.inputs
        ]
        # The original feeds the raw angle map through the magnitude's CNN; the corrected model gives the
        # flow vector its own CNN (encode_flow_angle).
        angle_shared = original and FLOW_ANGLE_LEFT in config.inputs
        if self.flow_sensors or angle_shared:  # one CNN shared by both sensors, as in the paper
            self.flow_net = make_backbone(config, 1, config.flow_dim, hw)
            token_dim += config.flow_dim * len(self.flow_sensors)
        if angle_shared:
            token_dim += config.flow_dim
        elif FLOW_ANGLE_LEFT in config.inputs:
            self.angle_net = make_backbone(config, 2, config.flow_angle_dim, hw)
            token_dim += config.flow_angle_dim
        if WRENCH in config.inputs:
            self.wrench_idx = self._indices(WRENCH_FEATURES)
            self.wrench_net = mlp([len(WRENCH_FEATURES), *config.wrench_dims])
            token_dim += config.wrench_dims[-1]
        if JOINTS in config.inputs:
            self.joint_idx = self._indices(POSITION_FEATURES)
            self.joint_net = mlp([len(POSITION_FEATURES), *config.joint_dims])
            token_dim += config.joint_dims[-1]
        self.token_dim = token_dim
        d_model = token_dim
        self.proj: nn.Module = nn.Identity()
        if config.head == "transformer":
            if token_dim % config.n_heads and original:
                raise DenseTactError(
                    f"The original architecture has no projection: its d_model is the token width, "
                    f"{token_dim} for inputs {config.inputs}, which {config.n_heads} heads do not divide. Give "
                    f"--policy.n_heads a divisor, as the reference code did: 6 for S1 flow alone (60), 7 for "
                    f"S1 flow + wrench (84) and for S1 flow + wrench + joints with --policy.wrench_dims="
                    f"[64,32,6] --policy.joint_dims=[64,32,4] (70)."
                )
            if token_dim % config.n_heads:
                # Input subsets whose width is not a multiple of the head count get a linear projection.
                d_model = math.ceil(token_dim / config.n_heads) * config.n_heads
                self.proj = nn.Linear(token_dim, d_model)
            # The original's encoding starts at zeros, the corrected one small and random.
            self.pos_embed = nn.Parameter(torch.zeros(1, config.n_frames, d_model))
            if not original:
                nn.init.normal_(self.pos_embed, std=0.02)
            layer = nn.TransformerEncoderLayer(
                d_model,
                config.n_heads,
                dim_feedforward=config.dim_feedforward,
                dropout=config.dropout,
                # Fed (batch, time, feature) either way: batch_first=True attends over time; False, the
                # reference code's, takes the batch for the sequence (ATTENTION_AXES in the configuration).
                batch_first=config.attention_over == "time",
            )
            self.encoder = nn.TransformerEncoder(layer, config.n_layers, enable_nested_tensor=False)
        self.embed_dim = d_model
        head: list[nn.Module] = [nn.Linear(d_model, config.head_hidden_dim)]
        if config.head_relu:
            head.append(nn.ReLU())
        head.append(nn.Linear(config.head_hidden_dim, NUM_CLASSES))
        self.head = nn.Sequential(*head)
        if not original:  # the original keeps PyTorch's default initialisation
            self._init_feature_nets()

    def _init_feature_nets(self) -> None:
        """He init for the ReLU feature extractors (PyTorch's default shrinks activations layer by layer, so
        that the flow features start far below the positional encoding and training stalls)."""
        for name in ("flow_net", "angle_net", "wrench_net", "joint_net"):
            net = getattr(self, name, None)
            if net is None or isinstance(net, FlowResNet18):  # torchvision initialises ResNets itself
                continue
            for module in net.modules():
                if isinstance(module, (nn.Conv2d, nn.Linear)):
                    nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                    nn.init.zeros_(module.bias)

    def _indices(self, names) -> list[int]:
        missing = [n for n in names if n not in self.state_names]
        if missing and set(missing) <= set(WRENCH_FEATURES):
            others = [i for i in self.config.inputs if i != WRENCH]
            raise DenseTactError(
                "This dataset has no wrench in observation.state (it was recorded with the grasp force read "
                "from the motors, --robot.force_source=motor_current): train without it, "
                f"--policy.inputs='[{','.join(others)}]'."
            )
        if missing:
            raise DenseTactError(
                f"observation.state has no entries named {missing} (it has {self.state_names}); the layer "
                "classifier looks joints and wrench up by name."
            )
        return [self.state_names.index(n) for n in names]

    def tokens(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Per-frame feature vectors (B, T, token_dim) and the valid-frame mask (B, T)."""
        cfg = self.config
        keys = cfg.input_keys
        first = batch[keys[0]]
        ndim = {OBS_STATE: 3}.get(keys[0], 5)
        if first.ndim == ndim - 1:  # a single frame without a time axis
            batch = {k: (v.unsqueeze(1) if k in keys else v) for k, v in batch.items()}
            first = batch[keys[0]]
        b, t = first.shape[:2]
        if t > cfg.n_frames:
            raise DenseTactError(
                f"The window has {t} frames; this model was built for at most {cfg.n_frames}."
            )
        pad = torch.zeros(b, t, dtype=torch.bool, device=first.device)
        for key in keys:
            is_pad = batch.get(f"{key}_is_pad")
            if is_pad is not None:
                pad = pad | is_pad.to(device=first.device, dtype=torch.bool).reshape(b, t)
        valid = ~pad
        parts = []
        for sensor in self.flow_sensors:
            mag = batch[FLOW_FEATURES[sensor]][:, :, 0:1] / cfg.flow_scale_px
            parts.append(_per_valid_frame(self.flow_net, mag, valid, cfg.flow_dim))
        if FLOW_ANGLE_LEFT in cfg.inputs and cfg.architecture == ORIGINAL:  # the raw angle map, in rad
            angle = batch[FLOW_FEATURES[TACTILE_LEFT]][:, :, 1:2]
            parts.append(_per_valid_frame(self.flow_net, angle, valid, cfg.flow_dim))
        elif FLOW_ANGLE_LEFT in cfg.inputs:
            flow = batch[FLOW_FEATURES[TACTILE_LEFT]]
            vec = encode_flow_angle(flow[:, :, 0], flow[:, :, 1]) / cfg.flow_scale_px
            parts.append(_per_valid_frame(self.angle_net, vec, valid, cfg.flow_angle_dim))
        if cfg.uses_state:
            state = batch[OBS_STATE]
            if WRENCH in cfg.inputs:
                parts.append(self.wrench_net(state[..., self.wrench_idx]))
            if JOINTS in cfg.inputs:
                parts.append(self.joint_net(state[..., self.joint_idx]))
        return torch.cat(parts, dim=-1), valid

    def embed(self, batch: dict[str, Tensor]) -> Tensor:
        """The window's latent (B, embed_dim): the masked mean over time of the encoder output."""
        return self.embed_tokens(*self.tokens(batch))

    def embed_tokens(self, x: Tensor, valid: Tensor) -> Tensor:
        """The latent of a window of per-frame tokens (B, T, token_dim) from :meth:`tokens`; the streaming
        detector keeps each frame's token and calls this alone on every new frame."""
        x = self.proj(x)
        if self.config.head == "transformer":
            x = x + self.pos_embed[:, : x.shape[1]]
            if self.config.attention_over == "time":
                # A mask that masks nothing changes no value, but sends the encoder down a slower path
                # (benchmarks/results/detector_side_by_side.md).
                x = self.encoder(x, src_key_padding_mask=None if bool(valid.all()) else ~valid)
            else:
                # The sequence is the batch: at frame t, window b attends to the windows valid at t. A frame
                # that no window has is left unmasked (a fully masked row is NaN); its output is computed
                # from padding alone and dropped by the mean below, and nothing else reads it.
                mask = (~valid).T
                mask[mask.all(dim=1)] = False
                x = self.encoder(x, src_key_padding_mask=mask if mask.any() else None)
        w = valid.unsqueeze(-1).to(x.dtype)
        return (x * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)

    def embed_window_in_stages(self, x: Tensor, stages: int) -> Iterator[Tensor | None]:
        """The latent of one window whose frames are all valid (1, T, token_dim), as :meth:`embed_tokens`
        computes it, in ``stages`` steps of about equal cost: a generator that yields None after each step
        but the last and the latent (1, embed_dim) after it.

        The streaming detector spreads the paper's 200-frame window over several frames this way, so that no
        frame waits for the whole encoder. Each step runs whole encoder layers, in order, on the same
        tensors as one pass would, so the latent equals :meth:`embed_tokens`'s."""
        if stages < 1:
            raise ValueError(f"stages must be 1 or more, got {stages}.")
        layers = list(self.encoder.layers) if self.config.head == "transformer" else []
        bounds = [round(i * len(layers) / stages) for i in range(stages + 1)]
        x = self.proj(x)
        if self.config.head == "transformer":
            x = x + self.pos_embed[:, : x.shape[1]]
        for i in range(stages):
            for layer in layers[bounds[i] : bounds[i + 1]]:
                x = layer(x)
            if i < stages - 1:
                yield None
        if layers and self.encoder.norm is not None:
            x = self.encoder.norm(x)
        yield x.sum(dim=1) / x.shape[1]

    def forward(self, batch: dict[str, Tensor], latent: bool = False) -> Tensor:
        """The logits (B, 4), or with ``latent`` the window's latent (B, embed_dim).

        Both go through ``__call__`` so that a sharded run's hooks gather this module's parameters, whichever
        modules ``--accelerator.fsdp.wrap_modules`` made units."""
        z = self.embed(batch)
        return z if latent else self.head(z)


class LayerClassifierPolicy(PreTrainedPolicy):
    """Counts layers (0..3) between the fingertips. ``predict_layers`` gives class probabilities.

    Built by ``lerobot-train`` through ``make_policy`` with ``dataset_meta``: the policy then adopts the
    dataset (input features, state names, the train/test split of ``meta/split.json``, train-only state
    stats, window/episode-length checks, provenance for the model card).
    """

    config_class = LayerClassifierConfig
    name = LAYER_CLASSIFIER
    # LeRobot 0.7 registers these with FSDP2 after `accelerator.prepare()` under --parallelism.dp_shard > 1,
    # so that they gather the sharded parameters as `forward` does; unregistered, they would crash on mixed
    # Tensor/DTensor. (The defaults, select_action and predict_action_chunk, do not apply to a classifier.)
    _fsdp_forward_methods = ("predict_layers", "embed")

    def __init__(self, config: LayerClassifierConfig, dataset_meta=None, **kwargs):
        super().__init__(config)
        self.config = config
        if dataset_meta is not None:
            self.adopt_dataset(dataset_meta)
        elif config.input_features and not any(
            ft.type is FeatureType.VISUAL for ft in config.input_features.values()
        ):
            self._select_input_features(config.input_features)
        config.validate_features()
        self.model = LayerClassifierModel(config)
        self._empty_batches = 0
        # The mean training loss of each epoch (one pass's worth of training windows: as many as there
        # are training episodes), saved beside every checkpoint (TRAIN_LOSS_FILE) for the early-stop rule.
        self.epoch_losses: list[float] = []
        self._epoch_sum, self._epoch_batches, self._epoch_samples = 0.0, 0, 0

    # ---- the split: config.train_episodes and holdout_episodes (training_data.adopt_split) ----------------
    @property
    def _train_set(self) -> set[int] | None:
        """The episodes the training loss admits (None: every one). Read from the config at each use, so
        that a split adopted after the policy was built holds from then on."""
        episodes = self.config.train_episodes
        return None if episodes is None else set(episodes)

    @property
    def _holdout_set(self) -> set[int]:
        """The episodes no loss admits: the test episodes."""
        return set(self.config.holdout_episodes or [])

    # ---- dataset adoption -------------------------------------------------------------------------
    def check_dataset(self, meta) -> None:
        """A DenseTactError when the dataset ``meta`` cannot feed this model: a feature it reads is missing
        (flow: the dataset was not prepared), has another shape than the trained model's, or the state lacks
        an entry the model reads; or a stopped ``densetact prepare`` left it half done. lerobot-train (through
        :meth:`adopt_dataset`) and ``densetact evaluate`` both ask this one question."""
        from lerobot.utils.feature_utils import dataset_to_policy_features

        check_finished(meta.root)
        cfg = self.config
        features = dataset_to_policy_features(meta.features)
        missing = [key for key in cfg.input_keys if key not in features]
        if any(key.startswith(FLOW_PREFIX) for key in missing):
            raise DenseTactError(
                f"The dataset {meta.repo_id!r} has no optical-flow feature(s) "
                f"{[k for k in missing if k.startswith(FLOW_PREFIX)]}: {PREPARE_HINT}."
            )
        if missing:
            raise DenseTactError(
                f"The dataset {meta.repo_id!r} has no {missing} feature, needed by inputs {cfg.inputs}."
            )
        trained = {k: v for k, v in (cfg.input_features or {}).items() if k in cfg.input_keys}
        if self.state_columns(meta) is not None:  # read by name: its width may differ
            trained.pop(OBS_STATE, None)
        check_inputs_match(trained, features, where=f"dataset {meta.repo_id!r}")

    def state_columns(self, meta) -> list[int] | None:
        """Where the trained model's ``observation.state`` entries sit in the dataset ``meta``'s, when the
        dataset names them differently (more entries, as the gripper's 16 against the paper release's 14,
        or another order); None when they are the same. The columns are picked before normalisation, so
        the checkpoint's statistics meet the entries they were computed on."""
        cfg = self.config
        names = list((meta.features.get(OBS_STATE) or {}).get("names") or [])
        trained = list(cfg.state_feature_names or [])
        if not (cfg.uses_state and trained) or trained == names:
            return None
        missing = [n for n in trained if n not in names]
        if missing:
            raise DenseTactError(
                f"observation.state of {meta.repo_id!r} has no {missing}: it is named {names}, and the model "
                f"was trained on {trained}. Evaluate on a recording that has those entries, or train a model "
                "on this one."
            )
        return [names.index(n) for n in trained]

    def _select_input_features(self, features: dict[str, PolicyFeature]) -> None:
        """Keep the inputs this model reads (``validate_features`` names any that are missing); flow is
        VISUAL so the normalizer leaves it alone."""
        self.config.input_features = {
            key: PolicyFeature(
                type=FeatureType.VISUAL if key.startswith(FLOW_PREFIX) else FeatureType.STATE,
                shape=tuple(features[key].shape),
            )
            for key in self.config.input_keys
            if key in features
        }

    def adopt_dataset(self, meta) -> None:
        from lerobot.utils.feature_utils import dataset_to_policy_features

        cfg = self.config
        self.check_dataset(meta)
        if (
            self.state_columns(meta) is not None
        ):  # evaluate picks the columns; training would resize the model
            raise DenseTactError(
                f"observation.state of {meta.repo_id!r} is named {meta.features[OBS_STATE]['names']}, and this "
                f"model was trained on {cfg.state_feature_names}: training on it would change the model's "
                "inputs. Train a new model on this dataset, or evaluate this one with `densetact evaluate`, "
                "which reads the entries by name."
            )
        self._select_input_features(dataset_to_policy_features(meta.features))
        names = list((meta.features.get(OBS_STATE) or {}).get("names") or [])
        if names:
            cfg.state_feature_names = names
        adopt_split(cfg, meta)
        root = Path(meta.root)
        cfg.dataset_repo_id = meta.repo_id
        cfg.dataset_fingerprint = dataset_fingerprint(root)
        flow_json = root / "meta" / "flow.json"
        cfg.flow_info = flow_json.read_text() if flow_json.is_file() else None

    # ---- LeRobot policy API -----------------------------------------------------------------------
    def get_optim_params(self):
        n_train = len(self._train_set) if self._train_set is not None else 0
        return [{"params": [p for p in self.parameters() if p.requires_grad], "episodes_per_epoch": n_train}]

    def reset(self):
        pass

    def _rows_for_loss(self, batch: dict) -> Tensor | None:
        """Which rows may enter the loss: train episodes when training, never holdout (test) episodes."""
        ep = batch.get("episode_index")
        if ep is None:
            return None
        ep = ep.reshape(-1).tolist()
        if self.training and self._train_set is not None:
            keep = [int(e) in self._train_set for e in ep]
        else:
            keep = [int(e) not in self._holdout_set for e in ep]
        return torch.tensor(keep, dtype=torch.bool)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        tasks = batch["task"]
        keep = self._rows_for_loss(batch)
        if keep is not None and not bool(keep.all()):
            batch = select_rows(batch, keep)
            tasks = [t for t, k in zip(tasks, keep.tolist(), strict=True) if k]
        if len(tasks) == 0:  # nothing from the allowed episodes: a zero loss that touches no data
            self._empty_batches += 1
            if self._empty_batches == 10 and self.training:
                logger.warning(
                    "10 training batches in a row held no episode of the training split: do "
                    "--dataset.episodes match the 'train' list of meta/split.json?"
                )
            zero = sum(p.sum() for p in self.parameters()) * 0.0
            # The same keys as a full batch: under torchrun, LeRobot 0.6.1 all-reduces the policy's metrics
            # as one tensor in the order each rank first saw them, and a rank with other keys hangs the
            # run (0.7 matches them by name). The logged accuracy counts such a batch as 0.
            return zero, {"accuracy": 0.0, "n_samples": 0}
        self._empty_batches = 0
        labels = labels_from_tasks(tasks).to(next(self.parameters()).device)
        logits = self.model(batch)
        if self.config.architecture == ORIGINAL:
            # The reference code's model returns softmax(logits), and its nn.CrossEntropyLoss takes those
            # probabilities for logits: the loss is bounded below by log(e + 3) - 1 = 0.74, not 0.
            loss = F.cross_entropy(F.softmax(logits, dim=-1), labels)
        else:
            loss = F.cross_entropy(logits, labels)
        accuracy = (logits.argmax(-1) == labels).float().mean().item()
        if self.training:
            self._count_epoch(loss.item(), len(tasks))
        return loss, {"accuracy": accuracy, "n_samples": len(tasks)}

    def _count_epoch(self, loss: float, n: int) -> None:
        """Add a training batch to the current epoch; close it once it has seen as many windows as there
        are training episodes (the reference code's epoch: each training trial once), storing the mean of
        its batch losses, as the reference code's ``running_loss / len(train_loader)``."""
        self._epoch_sum += loss
        self._epoch_batches += 1
        self._epoch_samples += n
        per_epoch = len(self._train_set) if self._train_set else 0
        if per_epoch and self._epoch_samples >= per_epoch:
            self.epoch_losses.append(self._epoch_sum / self._epoch_batches)
            self._epoch_sum, self._epoch_batches, self._epoch_samples = 0.0, 0, 0

    @torch.no_grad()
    def predict_layers(self, batch: dict[str, Tensor]) -> Tensor:
        """Class probabilities (B, 4) for 0, 1, 2, 3 layers, from a preprocessed batch of windows: the
        softmax of the logits (for the original architecture, its model's output)."""
        return F.softmax(self.model(batch), dim=-1)

    @torch.no_grad()
    def embed(self, batch: dict[str, Tensor]) -> Tensor:
        """The latent (B, embed_dim) the head classifies (160 for the default model), e.g. for t-SNE."""
        return self.model(batch, latent=True)

    def predict_action_chunk(self, batch, **kwargs):
        raise NotImplementedError("The layer classifier predicts layers, not actions: use predict_layers().")

    def select_action(self, batch, **kwargs):
        raise NotImplementedError("The layer classifier predicts layers, not actions: use predict_layers().")

    # ---- model card ---------------------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, *args, **kwargs) -> None:
        # Forwarded as given: LeRobot 0.6 passes an optional gathered state_dict, 0.7 gathers it itself.
        super()._save_pretrained(save_directory, *args, **kwargs)
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
            # LeRobot 0.7 saves on every rank and writes on rank 0 only. A second rank writing the card
            # read train_config.json while rank 0 was writing it, and crashed the run on the half file.
            return
        from .model_card import write_model_card

        write_model_card(self.config, Path(save_directory))
        history = {"episodes_per_epoch": len(self._train_set or ()), "epoch_mean_loss": self.epoch_losses}
        (Path(save_directory) / TRAIN_LOSS_FILE).write_text(json.dumps(history))

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        from .model_card import make_model_card

        return make_model_card(
            self.config, train_cfg=cfg, dataset_repo_id=dataset_repo_id, license=license, tags=tags
        )


def select_rows(batch: dict, keep: Tensor) -> dict:
    out = {}
    n = keep.shape[0]
    idx = keep.nonzero().flatten()
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.ndim > 0 and value.shape[0] == n:
            out[key] = value[idx.to(value.device)]
        elif isinstance(value, (list, tuple)) and len(value) == n:
            out[key] = [v for v, k in zip(value, keep.tolist(), strict=True) if k]
        else:
            out[key] = value
    return out


def check_inputs_match(expected: dict, actual: dict, where: str) -> None:
    """An error when a trained model's inputs (names, shapes) differ from what ``where`` provides."""
    if not expected:
        return
    problems = []
    for key, ft in expected.items():
        if key not in actual:
            problems.append(f"{key} missing")
        elif tuple(actual[key].shape) != tuple(ft.shape):
            problems.append(
                f"{key} has shape {tuple(actual[key].shape)}, the model expects {tuple(ft.shape)}"
            )
    if problems:
        hint = f" ({PREPARE_HINT})" if any(FLOW_PREFIX in p for p in problems) else ""
        raise DenseTactError(f"The model's inputs do not match the {where}: " + "; ".join(problems) + hint)
