"""Normalisation statistics from the training episodes only.

LeRobot's ``meta/stats.json`` covers every episode, test ones included, so a model normalised with it has
seen the test data. Both ``densetact prepare`` (which rewrites ``meta/stats.json``) and the policy (which
replaces ``observation.state``'s stats when lerobot-train builds it, for datasets prepared with another
split) aggregate LeRobot's own per-episode statistics over the train episodes with :func:`train_only_stats`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from pathlib import Path

import numpy as np

from lerobot_densetact.constants import FLOW_FEATURES
from lerobot_densetact.errors import DenseTactError


def channel_stats(flow: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot-style statistics of a (T, 2, H, W) flow array per channel: every value has shape (2, 1, 1).

    LeRobot's own per-episode statistics of such a feature reduce over time, channel and height only,
    which mixes magnitude with angle."""
    from lerobot.datasets.compute_stats import get_feature_stats

    stats = get_feature_stats(flow, axis=(0, 2, 3), keepdims=True)
    return {
        k: v if k == "count" else np.asarray(v, dtype=np.float64).reshape(2, 1, 1) for k, v in stats.items()
    }


def episode_stats_rows(root: str | Path) -> list[dict]:
    """The rows of ``meta/episodes`` with LeRobot's per-episode ``stats/<feature>/<stat>`` columns."""
    import pyarrow.parquet as pq

    rows = []
    for path in sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet")):
        rows.extend(pq.read_table(path).to_pylist())
    return rows


def train_only_stats(
    root: str | Path,
    train: Collection[int],
    flow_stats: Mapping[int, dict] | None = None,
    keys: Collection[str] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Aggregate per-episode statistics over the ``train`` episodes only.

    Non-flow features use LeRobot's per-episode statistics (``meta/episodes``); flow features use
    ``flow_stats`` (episode -> feature -> :func:`channel_stats`), computed with the flow. ``keys``: only
    these features (default: all).
    """
    from lerobot.datasets.compute_stats import aggregate_stats

    train = {int(ep) for ep in train}
    per_episode = []
    for row in episode_stats_rows(root):
        ep = int(row["episode_index"])
        if ep not in train:
            continue
        stats: dict[str, dict] = {}
        for col, value in row.items():
            if not col.startswith("stats/") or value is None:
                continue
            _, key, stat = col.split("/", 2)
            if key in FLOW_FEATURES.values() or (keys is not None and key not in keys):
                continue
            stats.setdefault(key, {})[stat] = np.asarray(value, dtype=np.float64)
        stats.update((flow_stats or {}).get(ep, {}))
        per_episode.append(stats)
    if not per_episode:
        raise DenseTactError("The split has no training episode: record more episodes per class.")
    return aggregate_stats(per_episode)
