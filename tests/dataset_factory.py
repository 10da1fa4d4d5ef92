"""Tiny *recorded* LeRobot datasets (as ``lerobot-record`` writes them) for tests.

Synthetic DenseTact-like frames: a bright disc on black carrying a random dark-blob texture that
translates by a known amount each frame (left sensor along +x with a sine, right sensor the opposite
way). Features follow the project's data contract: ``observation.images.tactile_left`` /
``observation.images.tactile_right`` (video, (H, W, 3)), ``observation.state`` (14 floats,
:data:`~lerobot_densetact.constants.STATE_FEATURES`), ``action`` (4 floats,
:data:`~lerobot_densetact.constants.POSITION_FEATURES`), the label in the task string.

The lead will switch the tests to datasets made by the real simulator; keep this module small.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from lerobot_densetact.constants import FPS, POSITION_FEATURES, STATE_FEATURES, TACTILE_SENSORS
from lerobot_densetact.data.labels import format_task

IMAGE_KEYS = {sensor: f"observation.images.{sensor}" for sensor in TACTILE_SENSORS}


def recorded_features(width: int = 128, height: int = 96, video: bool = True) -> dict:
    features = {
        key: {
            "dtype": "video" if video else "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        for key in IMAGE_KEYS.values()
    }
    features["observation.state"] = {
        "dtype": "float32",
        "shape": (len(STATE_FEATURES),),
        "names": list(STATE_FEATURES),
    }
    features["action"] = {
        "dtype": "float32",
        "shape": (len(POSITION_FEATURES),),
        "names": list(POSITION_FEATURES),
    }
    return features


def texture(width: int, height: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A gray uint8 DenseTact-like texture: bright gel with dark blobs ("worms") of a few pixels."""
    noise = rng.normal(size=(height, width)).astype(np.float32)
    blob = cv2.GaussianBlur(noise, (0, 0), max(0.8, 1.2 * scale))
    blob /= blob.std() + 1e-6
    return np.clip(200 - 70 * np.clip(blob - 0.5, 0, None) * 2, 0, 255).astype(np.uint8)


def shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``image`` translated by (dx, dy) px (content moves right/down for positive values)."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, m, image.shape[1::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def disc(width: int, height: int, radius_frac: float = 0.42) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width]
    r = radius_frac * height
    return ((xx - (width - 1) / 2) ** 2 + (yy - (height - 1) / 2) ** 2) <= r * r


def sensor_frames(
    frames: int,
    width: int = 128,
    height: int = 96,
    amplitude_px: float = 2.0,
    seed: int = 0,
    direction: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, W, 3) uint8 RGB frames of a textured disc and the (T, 2) true shift of each frame from the
    previous one, in pixels of this image (frame 0: zero). The texture moves along x by a sine."""
    rng = np.random.default_rng(seed)
    base = texture(width + 16, height + 16, rng, scale=width / 128)
    mask = disc(width, height)
    tint = np.array([0.9, 1.0, 1.1], dtype=np.float32)
    out = np.zeros((frames, height, width, 3), dtype=np.uint8)
    offsets = np.zeros((frames, 2))
    for t in range(frames):
        x = direction * amplitude_px * math.sin(2 * math.pi * t / 10)
        offsets[t] = (x, 0.3 * x)
        gray = shifted(base, *offsets[t])[8 : 8 + height, 8 : 8 + width].astype(np.float32)
        rgb = np.clip(gray[..., None] * tint, 0, 255)
        rgb[~mask] = 0
        out[t] = rgb.astype(np.uint8)
    steps = np.diff(offsets, axis=0, prepend=offsets[:1])
    return out, steps


def make_recorded_dataset(
    root: str | Path,
    labels: list[tuple[str, int]] | None = None,
    frames: int = 20,
    width: int = 128,
    height: int = 96,
    repo_id: str = "local/recorded",
    video: bool = True,
    seed: int = 0,
    task_override: dict[int, str] | None = None,
) -> Path:
    """Write a small recorded dataset at ``root`` (must not exist) and return ``root``.

    ``labels``: (material, layers) per episode, default two cloth episodes per class 0-3 interleaved.
    ``task_override``: episode index -> raw task string, to write tasks that do not parse.
    """
    from lerobot.datasets import LeRobotDataset

    labels = labels if labels is not None else [("cloth", k) for _ in range(2) for k in range(4)]
    root = Path(root)
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        root=root,
        features=recorded_features(width, height, video),
        use_videos=video,
    )
    for ep, (material, layers) in enumerate(labels):
        task = (task_override or {}).get(ep) or format_task(material, layers)
        left, _ = sensor_frames(frames, width, height, amplitude_px=1.0 + 0.5 * layers, seed=seed + 2 * ep)
        right, _ = sensor_frames(
            frames, width, height, amplitude_px=1.0, seed=seed + 2 * ep + 1, direction=-1
        )
        for t in range(frames):
            state = np.full(len(STATE_FEATURES), ep + t / 100, dtype=np.float32)
            ds.add_frame(
                {
                    IMAGE_KEYS["tactile_left"]: left[t],
                    IMAGE_KEYS["tactile_right"]: right[t],
                    "observation.state": state,
                    "action": state[:4].copy(),
                    "task": task,
                }
            )
        ds.save_episode(parallel_encoding=False)
    ds.finalize()
    return root
