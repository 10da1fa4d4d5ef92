"""Tiny *prepared* LeRobot datasets for the classifier's tests and benchmarks.

THIS IS A TEST FIXTURE FOR LEARNING, NOT A SIMULATION. It writes datasets with the layout that
``densetact prepare`` produces (features ``observation.flow.tactile_left`` / ``observation.flow.tactile_right``
float32 (2, 96, 128) = magnitude, angle; ``observation.state`` float32 (14,) named
:data:`lerobot_densetact.constants.STATE_FEATURES`; ``action`` float32 (4,); the label in the task string;
``meta/split.json`` and ``meta/flow.json``), filled with synthetic signals whose class differences follow a
plausible physical trend, with per-trial variation so that the classes overlap:

- closing: the proximal joints move from the open pose towards the closing target and stop where the normal
  force reaches the threshold; the stop angle grows slightly with the stack thickness (plus placement noise
  larger than one layer's thickness, so the joints alone do not give the label away);
- rubbing: the distal joints follow a sine; the gel's shear flow amplitude falls with the layer count (more
  material-on-material interfaces slip more, so less of the motion reaches the gel), with a random
  per-trial friction factor;
- opening: force back to zero, the flow is a short transient.

The lead will switch the end-to-end tests to the real simulator pipeline; keep this module small.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FLOW_SHAPE,
    FPS,
    JOINTS,
    POSITION_FEATURES,
    STATE_FEATURES,
    TACTILE_LEFT,
    TACTILE_RIGHT,
)
from lerobot_densetact.data.labels import format_task
from lerobot_densetact.data.split import make_split, write_split
from lerobot_densetact.evaluate import column_to_numpy

OPEN_POSE = np.array([-0.9, 1.8, 0.9, -1.8], dtype=np.float32)
CLOSE_POSE = np.array([-0.35, 1.8, 0.35, -1.8], dtype=np.float32)


@dataclass
class FixtureSpec:
    episodes_per_class: int = 4
    classes: tuple[int, ...] = (0, 1, 2, 3)
    material: str = "cloth"
    frames: int = 24  # frames per episode
    close_frames: int = 6  # frames of closing before the rub starts
    open_frames: int = 2  # frames of opening at the end
    seed: int = 0
    separation: float = 1.0  # 1 = default class gap; larger makes the task easier
    with_flow: bool = True
    split: dict[str, list[int]] | None = None  # None: per-class stratified 50/25/25 (data.split.make_split)


def feature_spec(with_flow: bool = True) -> dict:
    features = {
        "observation.state": {
            "dtype": "float32",
            "shape": (len(STATE_FEATURES),),
            "names": list(STATE_FEATURES),
        },
        "action": {"dtype": "float32", "shape": (len(POSITION_FEATURES),), "names": list(POSITION_FEATURES)},
    }
    if with_flow:
        for key in FLOW_FEATURES.values():
            features[key] = {"dtype": "float32", "shape": FLOW_SHAPE, "names": ["channel", "height", "width"]}
    return features


def _contact_patch(rng: np.random.Generator) -> np.ndarray:
    h, w = FLOW_SHAPE[1:]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cy = h / 2 + rng.normal(0, 6)
    cx = w / 2 + rng.normal(0, 8)
    sigma = rng.uniform(18, 26)
    return np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sigma**2)).astype(np.float32)


def synth_episode(layers: int, spec: FixtureSpec, rng: np.random.Generator) -> list[dict]:
    """Frames (without ``task``) of one synthetic grasp-and-rub trial with ``layers`` layers."""
    n, nc, no = spec.frames, spec.close_frames, spec.open_frames
    thickness = 0.16e-3 * layers  # m
    # Placement noise larger than a layer's effect on the joint angle, so joints alone are weak.
    stop_angle = 0.12 + 4.0 * thickness * spec.separation + rng.normal(0, 0.002)
    friction = rng.uniform(0.8, 1.2)
    amp_px = (6.0 / (1.0 + 0.9 * layers * spec.separation)) * friction  # rub flow amplitude, px
    patch = {s: _contact_patch(rng) for s in (TACTILE_LEFT, TACTILE_RIGHT)}
    threshold = rng.uniform(1.3, 1.5)
    frames = []
    for t in range(n):
        pos = OPEN_POSE.copy()
        fx = 0.0
        speed = 0.0
        direction = 0.0
        if t < nc:  # closing
            frac = (t + 1) / nc
            pos[0] = OPEN_POSE[0] + frac * (CLOSE_POSE[0] - OPEN_POSE[0] - stop_angle)
            pos[2] = OPEN_POSE[2] + frac * (CLOSE_POSE[2] - OPEN_POSE[2] + stop_angle)
            fx = threshold * frac**3
            speed = 0.5 * frac
        elif t < n - no:  # rubbing
            pos[0] = CLOSE_POSE[0] - stop_angle
            pos[2] = CLOSE_POSE[2] + stop_angle
            phase = 2 * math.pi * (t - nc) / (4 * FPS) * 4  # faster sine so short fixtures see periods
            pos[1] = OPEN_POSE[1] + 0.12 * math.sin(phase)
            pos[3] = OPEN_POSE[3] - 0.12 * math.sin(phase)
            fx = threshold + rng.normal(0, 0.05)
            speed = abs(math.cos(phase)) * amp_px
            direction = 0.0 if math.cos(phase) >= 0 else math.pi
        else:  # opening
            fx = 0.1
            speed = 0.8
            direction = math.pi / 2
        current = np.array([80.0 * (fx / 1.4) + rng.normal(0, 3) for _ in JOINTS], dtype=np.float32)
        wrench = np.array(
            [fx, rng.normal(0, 0.05) + 0.02 * speed, rng.normal(0, 0.05), 0, 0, rng.normal(0, 0.002)],
            dtype=np.float32,
        )
        pos = pos + rng.normal(0, 0.0015, size=4).astype(np.float32)  # encoder quantisation-ish noise
        state = np.concatenate([pos, current, wrench]).astype(np.float32)
        frame = {"observation.state": state, "action": pos.astype(np.float32)}
        if spec.with_flow:
            for sensor, key in FLOW_FEATURES.items():
                mag = speed * patch[sensor] + np.abs(rng.normal(0, 0.15, size=FLOW_SHAPE[1:])).astype(
                    np.float32
                )
                sign = 1.0 if sensor == TACTILE_LEFT else -1.0  # the fingers move in opposite directions
                ang = np.full(FLOW_SHAPE[1:], (direction + (0 if sign > 0 else math.pi)) % (2 * math.pi))
                ang = (ang + rng.normal(0, 0.3, size=ang.shape)) % (2 * math.pi)
                frame[key] = np.stack([mag, ang]).astype(np.float32)
        frames.append(frame)
    return frames


def make_prepared_dataset(root: str | Path, spec: FixtureSpec | None = None, repo_id: str = "local/fixture"):
    """Write a tiny prepared dataset under ``root`` (which must not exist) and return its root path."""
    from lerobot.datasets import LeRobotDataset

    spec = spec or FixtureSpec()
    root = Path(root)
    rng = np.random.default_rng(spec.seed)
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=FPS, features=feature_spec(spec.with_flow), root=root, use_videos=False
    )
    labels = []
    order = [c for _ in range(spec.episodes_per_class) for c in spec.classes]  # interleaved classes
    for layers in order:
        task = format_task(spec.material, layers)
        for frame in synth_episode(layers, spec, rng):
            frame["task"] = task
            ds.add_frame(frame)
        ds.save_episode()
        labels.append(layers)
    ds.finalize()
    if spec.split is not None:
        split = {"val": [], "seed": spec.seed, "fractions": [0.5, 0.25, 0.25], **spec.split, "labels": labels}
    else:
        split = make_split(labels, fractions=(0.5, 0.25, 0.25))
    write_split(root, split)
    if spec.with_flow:
        flow = {
            "method": "synthetic-fixture",
            "note": "tests/prepared_factory.py: synthetic flow for tests, not Farneback output",
            "resolution": [768, 1024],
            "pooling": 8,
            "units": "px at 768x1024",
        }
        (root / "meta" / "flow.json").write_text(json.dumps(flow, indent=2))
    return root


if __name__ == "__main__":  # python tests/prepared_factory.py OUT_DIR [episodes_per_class] [frames]
    import sys

    out = sys.argv[1]
    epc = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    frames = int(sys.argv[3]) if len(sys.argv) > 3 else 24
    make_prepared_dataset(out, FixtureSpec(episodes_per_class=epc, frames=frames))
    print(out)


# ---- helpers shared by test modules (session-wide caches under pytest's base temp dir) ----------------


def cached_dataset(tmp_path_factory, name: str, spec: FixtureSpec | None = None) -> Path:
    """A fixture dataset built once per test session (several test modules share it)."""
    root = tmp_path_factory.getbasetemp() / "datasets" / name
    if not (root / "meta" / "split.json").is_file():
        import shutil

        shutil.rmtree(root, ignore_errors=True)
        root.parent.mkdir(parents=True, exist_ok=True)
        make_prepared_dataset(root, spec, repo_id=f"local/{name}")
    return root


_TABLES: dict = {}


def load_windows(
    root: Path, n_frames: int, episodes: list[int] | None = None, start: int = 0, stride: int = 1
):
    """Windows of ``n_frames`` every ``stride`` frames from frame ``start`` of each episode, read straight
    from the parquet files.

    Returns (batch dict in LeRobot's collated layout, before preprocessing, episode indices). Faster than
    LeRobotDataset for array features, which it converts through Python lists.
    """
    import pyarrow.dataset as pads
    import torch

    key = str(Path(root).resolve())
    if key not in _TABLES:
        _TABLES.clear()
        _TABLES[key] = pads.dataset(Path(root) / "data", format="parquet").to_table()
    table = _TABLES[key]
    cols = table.column_names
    ep_col = table.column("episode_index").to_numpy()
    import pandas as pd

    task_table = pd.read_parquet(Path(root) / "meta" / "tasks.parquet")
    index_to_task = {int(i): str(t) for t, i in zip(task_table.index, task_table["task_index"], strict=True)}
    task_col = table.column("task_index").to_numpy()
    all_eps = sorted(set(ep_col.tolist())) if episodes is None else list(episodes)
    keys = [c for c in cols if c.startswith("observation.")]
    batch = {k: [] for k in keys}
    pads_ = []
    out_tasks = []
    for ep in all_eps:
        rows = np.flatnonzero(ep_col == ep)
        idx = start + stride * np.arange(n_frames)
        pad = idx >= len(rows)
        idx = np.minimum(idx, len(rows) - 1)
        for k in keys:
            batch[k].append(column_to_numpy(table.column(k).take(rows[idx])))
        pads_.append(pad)
        out_tasks.append(index_to_task[int(task_col[rows[0]])])
    out = {k: torch.from_numpy(np.stack(v)) for k, v in batch.items()}
    pad_t = torch.from_numpy(np.stack(pads_))
    for k in keys:
        out[f"{k}_is_pad"] = pad_t.clone()
    out["task"] = out_tasks
    out["episode_index"] = torch.tensor(all_eps)
    return out


def take_rows(batch: dict, idx) -> dict:
    """Rows ``idx`` (in that order) of a batch from :func:`load_windows`: its tensors and lists."""
    import torch

    return {
        k: v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx]
        for k, v in batch.items()
        if isinstance(v, (torch.Tensor, list))
    }


def lerobot_train_command(root: Path, output_dir: Path, *extra: str) -> list[str]:
    """The stock ``lerobot-train`` console script on a fixture dataset, for subprocess runs."""
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [
        str(exe),
        "--policy.type=layer_classifier",
        f"--dataset.repo_id=local/{Path(root).name}",
        f"--dataset.root={root}",
        "--policy.device=cpu",
        f"--output_dir={output_dir}",
    ]
    # Until lerobot_densetact/__init__.py imports the policies, name the package for plugin discovery.
    probe = (
        "import lerobot_robot_densetact; from lerobot.configs import PreTrainedConfig; "
        "print('layer_classifier' in PreTrainedConfig.get_known_choices())"
    )
    registered = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout.strip()
    if registered != "True":
        cmd.insert(1, "--policy.discover_packages_path=lerobot_densetact.policies")
    return cmd + list(extra)


def trained_checkpoint(tmp_path_factory, root: Path, steps: int = 6) -> Path:
    """Run ``lerobot-train`` once per session on ``root``; return the last checkpoint's pretrained_model."""
    import subprocess

    out = tmp_path_factory.getbasetemp() / "train" / Path(root).name
    model_dir = out / "checkpoints" / "last" / "pretrained_model"
    if not model_dir.is_dir():
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = lerobot_train_command(
            root,
            out,
            "--policy.n_frames=8",
            f"--steps={steps}",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
        )
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"lerobot-train failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
        (out / "train_log.txt").write_text(proc.stdout + proc.stderr)
    return model_dir
