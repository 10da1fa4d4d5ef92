"""The calibrated sensor's image-to-wrench network (DenseTact 2.0 calibration, as in the paper).

DenseNet-161 features of a 640x640 masked crop of the fingertip image, then Linear 1000-500-6. The six
outputs are normalised to [-1, 1] and mapped linearly onto each axis' calibrated range, so that a network
trained on one sensor's range reads in newtons and newton-metres. The lab's weights are not public: users
bring a checkpoint of their own calibration, saved with :meth:`WrenchEstimator.save`.

On a laptop CPU DenseNet-161 at 640x640 takes about a second a frame; run it on a GPU (``device``) or
train a lighter network at a smaller ``input_size`` for real time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from .mask import FieldOfView, apply_mask, circular_mask, crop_square, default_fov

# (low, high) of Fx, Fy, Fz (N) and Tx, Ty, Tz (N m): the paper's calibrated ranges; x is the normal.
PAPER_WRENCH_RANGES: tuple[tuple[float, float], ...] = (
    (-5.5, 5.5),
    (-5.5, 5.5),
    (-11.0, 3.0),
    (-0.25, 0.25),
    (-0.25, 0.25),
    (-0.05, 0.05),
)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass
class WrenchEstimatorConfig:
    # The sensor's field of view on a 1024x768 frame; None: the centred circle of radius 314 px.
    fov: tuple[float, float, float] | None = None
    crop_size: int = 640  # side of the square crop around the field of view, at 1024x768
    input_size: int = 640  # side of the network's input (the crop is resized to it)
    ranges: list[tuple[float, float]] = field(default_factory=lambda: list(PAPER_WRENCH_RANGES))


class WrenchNet(nn.Module):
    def __init__(self):
        super().__init__()
        from torchvision.models import densenet161

        self.backbone = densenet161(weights=None)  # ends in its 1000-way linear layer
        self.head = nn.Sequential(nn.ReLU(), nn.Linear(1000, 500), nn.ReLU(), nn.Linear(500, 6), nn.Tanh())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(images))


class WrenchEstimator:
    def __init__(
        self, config: WrenchEstimatorConfig | None = None, net: WrenchNet | None = None, device: str = "cpu"
    ):
        self.config = config or WrenchEstimatorConfig()
        if len(self.config.ranges) != 6 or any(low >= high for low, high in self.config.ranges):
            raise ValueError(
                f"`ranges` must be six (low, high) pairs with low < high, got {self.config.ranges}."
            )
        self.device = torch.device(device)
        self.net = (net or WrenchNet()).to(self.device).eval()
        low, high = np.asarray(self.config.ranges, dtype=np.float32).T
        self._mid, self._half = (high + low) / 2, (high - low) / 2
        self._masks: dict[tuple[int, int], tuple[FieldOfView, np.ndarray]] = {}

    def _fov(self, width: int, height: int) -> tuple[FieldOfView, np.ndarray]:
        if (width, height) not in self._masks:
            fov = (
                default_fov() if self.config.fov is None else FieldOfView(*self.config.fov, size=(1024, 768))
            )
            fov = fov.scaled((width, height))
            self._masks[(width, height)] = (fov, circular_mask(height, width, fov))
        return self._masks[(width, height)]

    def preprocess(self, image: np.ndarray) -> torch.Tensor:
        """RGB (H, W, 3) uint8 frame -> normalised (3, S, S) network input of the masked crop."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"Expected an RGB uint8 image (H, W, 3), got {image.dtype} {image.shape}.")
        height, width = image.shape[:2]
        fov, mask = self._fov(width, height)
        side = self.config.crop_size * min(width / 1024, height / 768)
        crop = crop_square(apply_mask(image, mask), fov, side=int(round(side)))
        crop = cv2.resize(crop, (self.config.input_size,) * 2, interpolation=cv2.INTER_AREA)
        normalised = (crop.astype(np.float32) / 255 - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(normalised.transpose(2, 0, 1))

    @torch.no_grad()
    def estimate(self, image: np.ndarray) -> np.ndarray:
        """The wrench (6,) [fx, fy, fz, tx, ty, tz] in N and N m seen in one RGB frame."""
        out = self.net(self.preprocess(image)[None].to(self.device))[0].cpu().numpy()
        return (self._mid + self._half * out).astype(np.float32)

    def save(self, path: str | Path) -> None:
        torch.save({"config": asdict(self.config), "state_dict": self.net.state_dict()}, path)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> WrenchEstimator:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"No wrench checkpoint at {path}: pass the file your calibration saved.")
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise ValueError(
                f"{path} is not a readable wrench checkpoint ({e}); re-save it with WrenchEstimator.save."
            ) from e
        if not isinstance(saved, dict) or "state_dict" not in saved:
            raise ValueError(f"{path} holds no 'state_dict': save the estimator with WrenchEstimator.save.")
        config = WrenchEstimatorConfig(**{**saved.get("config", {})})
        config.ranges = [tuple(r) for r in config.ranges]
        net = WrenchNet()
        try:
            net.load_state_dict(saved["state_dict"])
        except RuntimeError as e:
            raise ValueError(
                f"{path} is not a DenseNet-161 + 1000-500-6 wrench network: {str(e).splitlines()[0]}"
            ) from e
        return cls(config, net, device=device)
