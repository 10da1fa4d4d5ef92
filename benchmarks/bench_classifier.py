"""Cost of the default layer classifier (N = 200) and of loading its windows, on this CPU.

    .venv/bin/python benchmarks/bench_classifier.py [--out FILE.json] [--reps 2]

Measures: forward + backward ms per sample (batch 2, training mode), inference ms per window, and the time
to load one 200-frame window of both (2, 96, 128) flow features plus the state, (a) through
``LeRobotDataset.__getitem__`` (what lerobot-train's DataLoader calls, with the fast reader for array
features that the plugin's discovery module installs) and (b) with the pyarrow reader that ``densetact evaluate``
uses. If (a) exceeds the model's step time, the DataLoader is the bottleneck. The data: one simulated trial
a class (longer than 200 frames), made once under ``--data`` by ``densetact simulate`` and ``prepare``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from sim_datasets import simulated_flow_dataset

import lerobot_robot_densetact  # noqa: F401  (as lerobot-train's plugin discovery imports it)
from lerobot_densetact.constants import VIDEO_BACKEND
from lerobot_densetact.data.reader import EpisodeReader
from lerobot_densetact.eval.predict import window
from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig


def timed(fn, reps: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="also write the results to this JSON file")
    parser.add_argument("--data", default="/tmp/bench_classifier_data")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--n-frames", type=int, default=200)
    args = parser.parse_args()
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    repo_id, root = simulated_flow_dataset(args.data)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    cfg = LayerClassifierConfig(device="cpu", n_frames=args.n_frames)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    n_params = sum(p.numel() for p in policy.parameters())

    ds = LeRobotDataset(
        repo_id,
        root=root,
        delta_timestamps=resolve_delta_timestamps(cfg, meta),
        video_backend=VIDEO_BACKEND,
    )
    load_lerobot = timed(lambda: ds[0], args.reps)
    keys = list(cfg.input_features)
    reader = EpisodeReader(root, keys)
    load_arrow = timed(lambda: window(reader.episode(0), 0, cfg.n_frames, 1), args.reps)

    items = [ds[0], ds[0]]
    batch = torch.utils.data.default_collate(items)
    batch = pre(batch)
    policy.train()

    def step():
        loss, _ = policy.forward(batch)
        loss.backward()
        policy.zero_grad()

    fwd_bwd = timed(step, args.reps)
    policy.eval()
    infer = timed(lambda: policy.predict_layers(batch), args.reps)
    result = {
        "n_frames": args.n_frames,
        "params": n_params,
        "torch_threads": torch.get_num_threads(),
        "forward_backward_ms_per_sample": round(fwd_bwd / 2 * 1000, 1),
        "inference_ms_per_window": round(infer / 2 * 1000, 1),
        "window_load_ms_lerobot_dataset": round(load_lerobot * 1000, 1),
        "window_load_ms_pyarrow_reader": round(load_arrow * 1000, 1),
        "loader_to_model_ratio": round(load_lerobot / (fwd_bwd / 2), 2),
    }
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
