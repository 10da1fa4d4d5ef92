"""One prediction per episode from a trained classifier, with LeRobot's window layout.

By default (``windows="last"``) the prediction comes from the window that ends at the episode's last
frame: what the streaming detector (``detector.LayerDetector``) holds when the trial ends, so what a
pipeline that asks after the rub gets. The default window (19.2 s) then covers the whole 16 s rub, and
on the decision-time curve (docs/classifier.md) the accuracy was still rising at the rub's end. ``windows="first"`` is the window from
frame 0 (the grasp and the start of the rub, as in the paper, where a trial is one window; and what
``benchmarks/bench_accuracy.py`` scores); ``windows="all"`` averages the class probabilities of windows
starting every ``n_frames // 2`` frames.
"""

from __future__ import annotations

import numpy as np
import torch


def window(arrays: dict[str, np.ndarray], start: int, n_frames: int, stride: int) -> dict[str, torch.Tensor]:
    """One window (1, n_frames, ...) from ``start`` with LeRobot's layout: past the end, the last frame
    repeated and ``<key>_is_pad`` true."""
    length = len(next(iter(arrays.values())))
    idx = start + stride * np.arange(n_frames)
    pad = idx >= length
    idx = np.minimum(idx, length - 1)
    out: dict[str, torch.Tensor] = {}
    for key, arr in arrays.items():
        out[key] = torch.from_numpy(arr[idx]).unsqueeze(0)
        out[f"{key}_is_pad"] = torch.from_numpy(pad).unsqueeze(0)
    return out


def window_starts(length: int, config, windows: str = "last") -> list[int]:
    """Where the windows of an episode of ``length`` frames start. An episode shorter than a window has one,
    from frame 0, padded."""
    if windows == "last":
        return [max(0, length - config.window_span)]
    if windows == "first":
        return [0]
    hop = max(1, config.n_frames // 2)
    last = max(0, length - config.window_span)
    return list(range(0, last + 1, hop))


def predict_episode(
    policy,
    preprocessor,
    arrays: dict[str, np.ndarray],
    task: str,
    windows: str = "last",
    batch_size: int = 4,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The class probabilities (4,) and the latent (embed_dim,) of one episode, averaged over its windows.

    ``arrays``: the episode's model inputs (frames first), e.g. from :class:`~lerobot_densetact.data.reader.EpisodeReader`.
    ``task`` only travels through the preprocessor as LeRobot's batches carry it; the model never reads it."""
    cfg = policy.config
    if cfg.attention_over == "batch":  # windows of a batch would attend to each other: one at a time
        batch_size = 1
    starts = window_starts(len(next(iter(arrays.values()))), cfg, windows)
    p_sum, z_sum = 0.0, 0.0
    for i in range(0, len(starts), batch_size):
        chunk = [window(arrays, s, cfg.n_frames, cfg.frame_stride) for s in starts[i : i + batch_size]]
        batch = {k: torch.cat([c[k] for c in chunk]) for k in chunk[0]}
        batch["task"] = [task] * len(chunk)
        batch = preprocessor(batch)
        p_sum = p_sum + policy.predict_layers(batch).sum(0).cpu()
        z_sum = z_sum + policy.embed(batch).sum(0).cpu()
    return p_sum / len(starts), z_sum / len(starts)
