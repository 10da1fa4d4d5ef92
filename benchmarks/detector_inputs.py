"""The input both detector benchmarks stream (``bench_detector.py`` and its ``--baseline`` side by side,
``detector_side_by_side.py``): one simulated trial as the gripper observes it, and an untrained policy built
as LeRobot builds it for a prepared dataset."""

from __future__ import annotations

import json
import time

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_STATE

import lerobot_robot_densetact  # noqa: F401  (registers the policy with LeRobot, as lerobot-train does)
from lerobot_densetact.constants import (
    CURRENT_FEATURES,
    FLOW_FEATURES,
    FLOW_SHAPE,
    POSITION_FEATURES,
    STATE_FEATURES,
    TACTILE_LEFT,
    TACTILE_RIGHT,
    TACTILE_SENSORS,
    WRENCH_FEATURES,
)
from lerobot_densetact.policies.layer_classifier.configuration_layer_classifier import LayerClassifierConfig
from lerobot_densetact.policies.layer_classifier.modeling_layer_classifier import LayerClassifierPolicy
from lerobot_densetact.sim.trial import PHASE_NAMES

WIDTH, HEIGHT = 1024, 768  # the paper's frame size
WINDOWS = {"paper (200 x 1)": (200, 1), "demo (25 x 8)": (25, 8)}


def observations(n: int, seed: int = 0) -> tuple[list[dict], dict]:
    """The first ``n`` observations of a simulated trial, as ``DenseTactGripper.get_observation()`` gives
    them, and what they cover."""
    from lerobot_densetact.sim import simulate_trial

    t0 = time.perf_counter()
    tr = simulate_trial("cloth", 2, seed, width=WIDTH, height=HEIGHT)
    sim_s = time.perf_counter() - t0
    n = min(n, len(tr))
    obs = []
    for t in range(n):
        o = {name: float(v) for name, v in zip(POSITION_FEATURES, tr.joint_pos[t], strict=True)}
        o.update({name: float(v) for name, v in zip(CURRENT_FEATURES, tr.current[t], strict=True)})
        o.update({name: float(v) for name, v in zip(WRENCH_FEATURES, tr.wrench_estimate[t], strict=True)})
        o[TACTILE_LEFT] = tr.image_left[t]
        o[TACTILE_RIGHT] = tr.image_right[t]
        obs.append(o)
    info = {
        "source": f"simulate_trial('cloth', 2, {seed}), {WIDTH}x{HEIGHT}, {len(tr)} frames at {tr.fps:g} Hz",
        "simulate_s": round(sim_s, 1),
        "frames_used": n,
        "phases": [PHASE_NAMES[int(p)] for p in tr.phase[:n]],
    }
    return obs, info


def build_policy(n_frames: int, frame_stride: int, state_mean: np.ndarray, state_std: np.ndarray):
    """An untrained policy and its preprocessor, as LeRobot builds them for a prepared dataset."""
    features = {k: PolicyFeature(type=FeatureType.VISUAL, shape=FLOW_SHAPE) for k in FLOW_FEATURES.values()}
    features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_FEATURES),))
    cfg = LayerClassifierConfig(
        device="cpu",
        n_frames=n_frames,
        frame_stride=frame_stride,
        input_features=features,
        state_feature_names=list(STATE_FEATURES),
    )
    torch.manual_seed(0)
    policy = LayerClassifierPolicy(cfg).eval()
    stats = {
        OBS_STATE: {
            "mean": torch.from_numpy(state_mean.astype(np.float32)),
            "std": torch.from_numpy(np.maximum(state_std, 1e-3).astype(np.float32)),
        }
    }
    pre, _ = make_pre_post_processors(cfg, dataset_stats=stats)
    return policy, pre


def flow_info(method: str) -> str:
    return json.dumps(
        {"method": method, "source": {"frame_size": {s: [[WIDTH, HEIGHT]] for s in TACTILE_SENSORS}}}
    )
