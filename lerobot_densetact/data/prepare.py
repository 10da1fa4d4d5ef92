"""Turn a recorded dataset into a training-ready one: tactile optical flow instead of videos, a split, and
normalisation statistics from the training episodes only.

``densetact prepare`` (``lerobot_densetact.cli.prepare``) is a thin command-line wrapper around
:func:`prepare_dataset`. The output is a LeRobotDataset without videos holding, per frame,
``observation.flow.tactile_left`` and ``observation.flow.tactile_right`` (float32 (2, 96, 128): magnitude,
angle; see :mod:`lerobot_densetact.tactile.flow`), ``observation.state``, ``action`` and any other
non-image feature of the recording, with the recording's tasks (labels), episode indices and fps, plus:

- ``meta/flow.json``: how the flow was made (method, parameters, resolution, pooling, units, source);
- ``meta/split.json``: the per-class stratified train/val/test split (:mod:`lerobot_densetact.data.split`);
- ``meta/stats.json``: rewritten from the *train* episodes only; flow statistics are per channel, shape
  (2, 1, 1) (LeRobot's own per-episode flow statistics reduce over time, channel and height only, which
  mixes magnitude with angle).

Flow is computed in worker processes (one episode at a time, OpenCV single-threaded in each), the main
process writes the output dataset. Nothing here needs a GPU.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import datasets
import numpy as np

from lerobot_densetact.constants import FLOW_FEATURES, FLOW_SHAPE, TACTILE_SENSORS, VIDEO_BACKEND
from lerobot_densetact.data.labels import format_task, parse_task
from lerobot_densetact.data.split import DEFAULT_FRACTIONS, DEFAULT_SPLIT_SEED, make_split, write_split
from lerobot_densetact.tactile.flow import DEFAULT_FLOW_METHOD, FLOW_METHODS, FlowComputer, get_flow_method

logger = logging.getLogger(__name__)

FLOW_META_PATH = "meta/flow.json"
IMAGE_FEATURES: dict[str, str] = {sensor: f"observation.images.{sensor}" for sensor in TACTILE_SENSORS}
FLOW_NAMES = ["channel", "height", "width"]  # channel 0 magnitude, 1 angle
_LEROBOT_DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
OUTPUT_SUFFIX = "_flow"


class PrepareError(ValueError):
    """A problem with the input or the output of ``densetact prepare``; the message says how to fix it."""


@dataclass
class FrameSource:
    """Where one sensor's frames of one episode are: a video segment or images in a parquet file."""

    kind: str  # "video" or "image"
    path: str
    from_timestamp: float = 0.0  # video only
    key: str = ""  # image only: the parquet column


@dataclass
class EpisodeJob:
    episode_index: int
    length: int
    fps: int
    method: str
    sources: dict[str, FrameSource] = field(default_factory=dict)  # sensor -> frames


@dataclass
class PrepareResult:
    root: Path
    repo_id: str
    num_episodes: int
    num_frames: int
    method: str
    split: dict
    seconds: float


# --------------------------------------------------------------------------------------------- reading


def iter_video_frames(path: str | Path, from_timestamp: float, length: int, fps: int) -> Iterator[np.ndarray]:
    """The ``length`` RGB (H, W, 3) uint8 frames of a video segment starting at ``from_timestamp``.

    Sequential PyAV decoding (seek to the keyframe before the segment, then decode forward); frame ``i``
    is the decoded frame whose timestamp is closest to ``from_timestamp + i / fps``.
    """
    import av

    expected = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(0, round(from_timestamp / stream.time_base) - 1), backward=True, stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            index = round((float(frame.pts * stream.time_base) - from_timestamp) * fps)
            if index < expected:
                continue
            if index > expected:
                raise PrepareError(
                    f"{path}: frame {expected} of the episode starting at {from_timestamp:.3f} s is missing "
                    f"(next decoded frame is {index}). The video does not match the dataset's metadata."
                )
            yield frame.to_ndarray(format="rgb24")
            expected += 1
            if expected == length:
                return
    if expected < length:
        raise PrepareError(
            f"{path}: only {expected} of {length} frames of the episode starting at {from_timestamp:.3f} s "
            f"could be decoded. The video is truncated or does not match the dataset's metadata."
        )


def iter_image_frames(path: str | Path, key: str, episode_index: int) -> Iterator[np.ndarray]:
    """RGB frames of an image feature (PNG bytes in the data parquet) for one episode."""
    import cv2
    import pyarrow.dataset as pa_ds

    table = pa_ds.dataset(str(path), format="parquet").to_table(
        columns=[key, "frame_index"], filter=pa_ds.field("episode_index") == episode_index
    )
    order = np.argsort(table.column("frame_index").to_numpy())
    images = table.column(key).to_pylist()
    for i in order:
        data = images[i]["bytes"]
        if data is None:
            raise PrepareError(f"{path}: image {key} of episode {episode_index} has no embedded bytes.")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _frames(source: FrameSource, job: EpisodeJob) -> Iterator[np.ndarray]:
    if source.kind == "video":
        return iter_video_frames(source.path, source.from_timestamp, job.length, job.fps)
    return iter_image_frames(source.path, source.key, job.episode_index)


def channel_stats(flow: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot-style statistics of a (T, 2, H, W) flow array per channel: every value has shape (2, 1, 1)."""
    from lerobot.datasets.compute_stats import get_feature_stats

    stats = get_feature_stats(flow, axis=(0, 2, 3), keepdims=True)
    return {
        k: v if k == "count" else np.asarray(v, dtype=np.float64).reshape(2, 1, 1) for k, v in stats.items()
    }


def compute_episode_flows(job: EpisodeJob) -> tuple[int, dict[str, np.ndarray], dict, dict]:
    """Worker: the (T, 2, 96, 128) float32 flow of each sensor of one episode, the source frame size and the
    flow's per-channel stats (computed here, in parallel: the main process writes the episodes one by one)."""
    flows, sizes, stats = {}, {}, {}
    for sensor, source in job.sources.items():
        computer = FlowComputer(job.method)
        out = np.zeros((job.length, *FLOW_SHAPE), dtype=np.float32)
        n = 0
        for n, frame in enumerate(_frames(source, job), start=1):
            if n > job.length:
                raise PrepareError(
                    f"Episode {job.episode_index}: more {sensor} frames than its {job.length}."
                )
            if n == 1:
                sizes[sensor] = [int(frame.shape[1]), int(frame.shape[0])]
            out[n - 1] = computer(frame)
        if n != job.length:
            raise PrepareError(
                f"Episode {job.episode_index}: {n} {sensor} frames, its length is {job.length}."
            )
        flows[FLOW_FEATURES[sensor]] = out
        stats[FLOW_FEATURES[sensor]] = channel_stats(out)
    return job.episode_index, flows, sizes, stats


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)


# ------------------------------------------------------------------------------------------ validation


def default_output(repo_id: str, root: str | Path | None) -> tuple[str, Path]:
    """The default output: ``<repo_id>_flow`` at ``<root>_flow`` (or ``$HF_LEROBOT_HOME/<repo_id>_flow``)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    out_repo = f"{repo_id}{OUTPUT_SUFFIX}"
    if root is None:
        return out_repo, Path(HF_LEROBOT_HOME) / out_repo
    return out_repo, Path(f"{Path(root).expanduser().resolve()}{OUTPUT_SUFFIX}")


def resolve_root(repo_id: str, root: str | Path | None) -> Path:
    """The local folder of a recorded dataset; a PrepareError when it is not there."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    path = Path(root).expanduser() if root is not None else Path(HF_LEROBOT_HOME) / repo_id
    if not path.exists():
        raise PrepareError(
            f"Dataset root {path} does not exist. Pass --dataset.root=<folder of the recorded dataset> "
            f"(the folder that holds meta/info.json, as written by lerobot-record or densetact simulate)."
        )
    if not (path / "meta" / "info.json").is_file():
        raise PrepareError(
            f"{path} is not a LeRobot dataset (no meta/info.json). Pass --dataset.root=<folder of the "
            f"recorded dataset>, the folder that holds meta/info.json."
        )
    return path


def check_tactile_features(features: dict, root: Path) -> None:
    missing = [key for key in IMAGE_FEATURES.values() if key not in features]
    if missing:
        raise PrepareError(
            f"The dataset at {root} has no tactile camera feature(s) {missing}. Its features are: "
            f"{sorted(features)}. Record with the DenseTact gripper (cameras named "
            f"{list(TACTILE_SENSORS)}) so that the dataset holds {list(IMAGE_FEATURES.values())}."
        )
    for key in IMAGE_FEATURES.values():
        if features[key]["dtype"] not in ("video", "image"):
            raise PrepareError(
                f"Feature {key} of {root} has dtype {features[key]['dtype']!r}, not video/image."
            )


def episode_tasks(meta) -> dict[int, str]:
    """Episode index -> its task string; a PrepareError when an episode has none or several."""
    out = {}
    for row in meta.episodes:
        tasks = list(row["tasks"])
        if len(tasks) != 1:
            raise PrepareError(
                f"Episode {row['episode_index']} has tasks {tasks}; each episode needs exactly one task, "
                f"its label, like {format_task('cloth', 2)!r}."
            )
        out[int(row["episode_index"])] = tasks[0]
    return out


def episode_layers(tasks: dict[int, str]) -> dict[int, int]:
    """Episode index -> layer count, parsed from the tasks; a PrepareError names every bad episode."""
    layers, bad, reason = {}, [], ""
    for ep, task in sorted(tasks.items()):
        try:
            layers[ep] = parse_task(task).layers
        except ValueError as err:
            bad.append(f"episode {ep}: {task!r}")
            reason = reason or str(err)
    if bad:
        example = format_task("cloth", 2)
        raise PrepareError(
            f"Cannot read the layer label of {len(bad)} episode(s): {'; '.join(bad[:10])}"
            f"{' ...' if len(bad) > 10 else ''}. {reason} Labels are written by "
            f"lerobot_densetact.data.labels.format_task; re-record those episodes with "
            f"--dataset.single_task='{example}' (the right material and count), or fix meta/tasks.parquet."
        )
    return layers


def _prepare_output(source_root: Path, output_root: Path, overwrite: bool) -> None:
    src, out = source_root.resolve(), output_root.expanduser().resolve()
    if out == src or src in out.parents:
        raise PrepareError(
            f"The output {out} is the recorded dataset or inside it. Choose another --output.root."
        )
    if not out.exists():
        return
    if not overwrite:
        raise PrepareError(
            f"The output {out} already exists. Pass --overwrite=true to replace it, or choose another "
            f"--output.root."
        )
    if any(out.iterdir()) and not (out / "meta" / "info.json").is_file():
        raise PrepareError(
            f"The output {out} exists and is not a LeRobot dataset; not deleting it even with "
            f"--overwrite=true. Choose another --output.root."
        )
    shutil.rmtree(out)


# ---------------------------------------------------------------------------------------------- storage

PARQUET_COMPRESSIONS = ("zstd", "snappy")  # zstd: rewrite LeRobot's snappy files (about 18% smaller)


def recompress_data_files(root: str | Path, compression: str = "zstd", level: int = 3) -> None:
    """Rewrite the data parquet files of a dataset with another compression, one row group per episode
    (as LeRobot writes them), keeping the schema and its metadata. ``snappy`` leaves the files alone."""
    import pyarrow.parquet as pq

    if compression not in PARQUET_COMPRESSIONS:
        raise PrepareError(f"Unknown parquet compression {compression!r}; use one of {PARQUET_COMPRESSIONS}.")
    if compression == "snappy":
        return
    for path in sorted((Path(root) / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        episodes = table.column("episode_index").to_numpy()
        starts = np.concatenate(([0], np.flatnonzero(np.diff(episodes)) + 1, [len(episodes)]))
        tmp = path.with_suffix(".parquet.tmp")
        with pq.ParquetWriter(
            str(tmp), table.schema, compression=compression, compression_level=level
        ) as writer:
            for a, b in zip(starts[:-1], starts[1:], strict=True):
                writer.write_table(table.slice(a, b - a))
        os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------- stats


def episode_stats_rows(root: str | Path) -> list[dict]:
    """The rows of ``meta/episodes`` with LeRobot's per-episode ``stats/<feature>/<stat>`` columns."""
    import pyarrow.parquet as pq

    rows = []
    for path in sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet")):
        rows.extend(pq.read_table(path).to_pylist())
    return rows


def train_only_stats(root: str | Path, train: Sequence[int], flow_stats: dict[int, dict]) -> dict:
    """Aggregate per-episode statistics over the train episodes only.

    Non-flow features use LeRobot's per-episode statistics (``stats/<feature>/<stat>`` columns of
    ``meta/episodes``); flow features use the per-channel statistics computed with the flow.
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
            if key in FLOW_FEATURES.values():
                continue
            stats.setdefault(key, {})[stat] = np.asarray(value, dtype=np.float64)
        stats.update(flow_stats.get(ep, {}))
        per_episode.append(stats)
    if not per_episode:
        raise PrepareError("The split has no training episode: record more episodes per class.")
    return aggregate_stats(per_episode)


# --------------------------------------------------------------------------------------------- prepare


def _jobs(meta, root: Path, method: str) -> list[EpisodeJob]:
    jobs = []
    for row in meta.episodes:
        ep = int(row["episode_index"])
        job = EpisodeJob(ep, int(row["length"]), int(meta.fps), method)
        for sensor, key in IMAGE_FEATURES.items():
            if meta.features[key]["dtype"] == "video":
                job.sources[sensor] = FrameSource(
                    "video",
                    str(root / meta.get_video_file_path(ep, key)),
                    float(row[f"videos/{key}/from_timestamp"]),
                )
            else:
                job.sources[sensor] = FrameSource("image", str(root / meta.get_data_file_path(ep)), key=key)
        jobs.append(job)
    return jobs


def _read_columns(root: Path, keys: list[str]) -> dict[str, np.ndarray]:
    """The recorded non-image columns (and episode_index, frame_index) of all data files, in row order."""
    import pyarrow.parquet as pq

    paths = sorted((root / "data").glob("*/*.parquet"))
    tables = [pq.read_table(p, columns=[*keys, "episode_index", "frame_index"]) for p in paths]
    out: dict[str, list] = {k: [] for k in [*keys, "episode_index", "frame_index"]}
    for table in tables:
        for k in out:
            out[k].append(np.asarray(table.column(k).to_pylist()))
    return {k: np.concatenate(v) for k, v in out.items()}


def prepare_dataset(
    repo_id: str,
    root: str | Path | None = None,
    *,
    output_repo_id: str | None = None,
    output_root: str | Path | None = None,
    method: str = DEFAULT_FLOW_METHOD,
    overwrite: bool = False,
    num_workers: int | None = None,
    split_seed: int = DEFAULT_SPLIT_SEED,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
    compression: str = "zstd",
    progress: bool = True,
) -> PrepareResult:
    """Read the recorded dataset ``repo_id`` at ``root``, write the prepared (flow) dataset, return where.

    ``method``: one of :data:`~lerobot_densetact.tactile.flow.FLOW_METHODS`. ``num_workers``: processes
    computing flow (default: all CPU cores; 0 or 1 computes in this process). The output defaults to
    ``<repo_id>_flow`` at ``<root>_flow`` and is never overwritten unless ``overwrite``. ``compression``:
    ``zstd`` (default) rewrites the data files LeRobot wrote with snappy; ``snappy`` keeps them.
    """
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.io_utils import write_stats
    from tqdm.auto import tqdm

    start = time.perf_counter()
    try:
        flow_method = get_flow_method(method)
    except ValueError as err:
        raise PrepareError(str(err)) from None
    if compression not in PARQUET_COMPRESSIONS:
        raise PrepareError(f"Unknown parquet compression {compression!r}; use one of {PARQUET_COMPRESSIONS}.")
    source_root = resolve_root(repo_id, root)
    default_repo, default_root = default_output(repo_id, source_root if root is not None else None)
    output_repo_id = output_repo_id or default_repo
    output_root = Path(output_root).expanduser() if output_root is not None else default_root

    meta = LeRobotDatasetMetadata(repo_id, root=source_root)
    check_tactile_features(meta.features, source_root)
    tasks = episode_tasks(meta)
    layers = episode_layers(tasks)
    if not tasks:
        raise PrepareError(f"The dataset at {source_root} has no episodes. Record some first.")
    _prepare_output(source_root, output_root, overwrite)

    copy_keys = [
        k
        for k, ft in meta.features.items()
        if ft["dtype"] not in ("video", "image")
        and k not in _LEROBOT_DEFAULT_FEATURES
        and k not in FLOW_FEATURES.values()
    ]
    columns = _read_columns(source_root, copy_keys)
    rows_by_episode: dict[int, np.ndarray] = {}
    for ep in tasks:
        rows = np.flatnonzero(columns["episode_index"] == ep)
        rows_by_episode[ep] = rows[np.argsort(columns["frame_index"][rows], kind="stable")]

    features = {k: dict(meta.features[k]) for k in copy_keys}
    for key in FLOW_FEATURES.values():
        features[key] = {"dtype": "float32", "shape": tuple(FLOW_SHAPE), "names": list(FLOW_NAMES)}
    for ft in features.values():
        ft["shape"] = tuple(ft["shape"])
    out = LeRobotDataset.create(
        repo_id=output_repo_id,
        fps=meta.fps,
        features=features,
        root=output_root,
        robot_type=meta.robot_type,
        use_videos=False,
        video_backend=VIDEO_BACKEND,
    )

    jobs = _jobs(meta, source_root, flow_method.name)
    workers = (os.cpu_count() or 1) if num_workers is None else int(num_workers)
    workers = max(1, min(workers, len(jobs)))
    flow_stats: dict[int, dict] = {}
    source_sizes: dict[str, set] = {sensor: set() for sensor in TACTILE_SENSORS}

    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker)
        results = pool.map(compute_episode_flows, jobs)
    else:
        _init_worker()
        results = map(compute_episode_flows, jobs)

    # LeRobot's per-episode bookkeeping shows a `datasets` progress bar of its own for every episode saved.
    datasets.disable_progress_bars()
    bar = tqdm(total=len(jobs), desc=f"flow ({flow_method.name})", unit="episode", disable=not progress)
    try:
        for ep, flows, sizes, episode_stats in results:
            rows = rows_by_episode[ep]
            if len(rows) != len(next(iter(flows.values()))):
                raise PrepareError(
                    f"Episode {ep}: {len(rows)} data rows but another number of tactile frames."
                )
            for t, row in enumerate(rows):
                frame = {k: columns[k][row].astype(np.dtype(features[k]["dtype"])) for k in copy_keys}
                for key, flow in flows.items():
                    frame[key] = flow[t]
                frame["task"] = tasks[ep]
                out.add_frame(frame)
            out.save_episode()
            flow_stats[ep] = episode_stats
            for sensor, size in sizes.items():
                source_sizes[sensor].add(tuple(size))
            bar.update(1)
    except BaseException:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        out.finalize()
        shutil.rmtree(output_root, ignore_errors=True)  # a half-written output is worse than none
        raise
    if pool is not None:
        pool.shutdown(wait=True)
    bar.close()
    out.finalize()
    recompress_data_files(output_root, compression)

    split = make_split(layers, seed=split_seed, fractions=fractions)
    write_split(output_root, split)

    stats = train_only_stats(output_root, split["train"], flow_stats)
    write_stats(stats, output_root)
    # The rewritten stats cover the train episodes only: note it where a reader of the metadata looks.
    flow_meta = {
        **flow_method.to_metadata(),
        "features": dict(FLOW_FEATURES),
        "source": {
            "repo_id": repo_id,
            "root": str(source_root.resolve()),
            "frames": {s: meta.features[IMAGE_FEATURES[s]]["dtype"] for s in TACTILE_SENSORS},
            "frame_size": {s: [list(x) for x in sorted(v)] for s, v in source_sizes.items()},
            "video_info": {
                s: meta.features[IMAGE_FEATURES[s]].get("info")
                for s in TACTILE_SENSORS
                if meta.features[IMAGE_FEATURES[s]]["dtype"] == "video"
            },
        },
        "parquet_compression": compression,
        "stats": "meta/stats.json is computed from the train episodes of meta/split.json only; flow stats "
        "are per channel (shape (2, 1, 1))",
        "seconds": round(time.perf_counter() - start, 2),
    }
    (output_root / FLOW_META_PATH).write_text(json.dumps(flow_meta, indent=2) + "\n")
    return PrepareResult(
        root=output_root,
        repo_id=output_repo_id,
        num_episodes=len(jobs),
        num_frames=int(sum(j.length for j in jobs)),
        method=flow_method.name,
        split=split,
        seconds=time.perf_counter() - start,
    )


# ------------------------------------------------------------------------------------- fast reading
#
# LeRobot 0.6.1 reads rows through ``hf_transform_to_torch``, a ``set_transform`` hook: the datasets library
# first turns every value into Python lists, then ``torch.tensor`` rebuilds the arrays. For a (2, 96, 128)
# float array that is ~25 ms per frame, so a 200-frame window of both flow features takes 10-20 s. The
# formatter below gives the same values (lists of tensors, the same dtypes and shapes) through numpy,
# about 100x faster. It does not decode images, so it is used only for datasets without image features (dtype "image")
# (prepared datasets have none; videos are decoded elsewhere and are not affected).

FAST_FORMAT = "lerobot_densetact_torch"


def _fast_formatter_class():
    import torch
    from datasets.formatting.formatting import Formatter

    def to_torch(value):
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                return torch.from_numpy(np.stack(value))
            return torch.from_numpy(np.array(value))  # a writable copy
        if isinstance(value, (str, np.str_)) or value is None:
            return value
        return torch.tensor(value)

    class ListOfTensorsFormatter(Formatter):
        """Rows as dicts of tensors, columns and batches as lists of tensors (like hf_transform_to_torch)."""

        def __init__(self, features=None, token_per_repo_id=None, registration=None):
            super().__init__(features=features, token_per_repo_id=token_per_repo_id)

        def format_row(self, pa_table):
            row = self.numpy_arrow_extractor().extract_row(pa_table)
            return {k: to_torch(v) for k, v in row.items()}

        def format_column(self, pa_table):
            return [to_torch(v) for v in self.numpy_arrow_extractor().extract_column(pa_table)]

        def format_batch(self, pa_table):
            batch = self.numpy_arrow_extractor().extract_batch(pa_table)
            return {k: [to_torch(v) for v in col] for k, col in batch.items()}

    return ListOfTensorsFormatter


def _register_fast_format() -> None:
    from datasets.formatting import _FORMAT_TYPES, _register_formatter

    if FAST_FORMAT not in _FORMAT_TYPES:
        _register_formatter(_fast_formatter_class(), FAST_FORMAT)


class _FastFormatRegistration:
    """Travels in the dataset's format options. A DataLoader worker started with ``spawn`` (lerobot-train's
    default) unpickles the dataset without importing this plugin; unpickling this object registers the
    format there before the worker's first read."""

    def __reduce__(self):
        return (_registered, ())


def _registered() -> _FastFormatRegistration:
    _register_fast_format()
    return _FastFormatRegistration()


def _set_fast_format(hf_dataset) -> None:
    _register_fast_format()
    hf_dataset.set_format(FAST_FORMAT, registration=_FastFormatRegistration())


def use_fast_reader(dataset) -> None:
    """Make an open LeRobotDataset read its float arrays through numpy instead of Python lists.

    Returns the same items as LeRobot's reader. Raises ValueError for datasets with image features.
    """
    if dataset.meta.image_keys:
        raise ValueError(
            f"use_fast_reader() does not decode images and the dataset has image features "
            f"{dataset.meta.image_keys}; use it on prepared (flow) datasets."
        )
    _set_fast_format(dataset.hf_dataset)


def install_fast_reader() -> None:
    """Make every prepared (flow) dataset opened from now on use the fast reader.

    LeRobot's reader turns each float array into Python lists and back: 18.5 s for a 200-frame window of
    flow against 0.12 s this way, with identical items. The plugin calls this when it is imported, so that
    stock ``lerobot-train`` benefits; it touches only datasets with ``observation.flow.*`` features and no
    image features. Idempotent. It wraps ``DatasetReader._load_hf_dataset``.
    """
    from lerobot.datasets.dataset_reader import DatasetReader

    if getattr(DatasetReader._load_hf_dataset, "_densetact_fast", False):
        return
    original = DatasetReader._load_hf_dataset

    def _load_hf_dataset(self):
        hf_dataset = original(self)
        if not self._meta.image_keys and any(key in self._meta.features for key in FLOW_FEATURES.values()):
            _set_fast_format(hf_dataset)
        return hf_dataset

    _load_hf_dataset._densetact_fast = True
    DatasetReader._load_hf_dataset = _load_hf_dataset


def load_flow_metadata(root: str | Path) -> dict:
    """``meta/flow.json`` of a prepared dataset: how its flow was made."""
    path = Path(root) / FLOW_META_PATH
    if not path.is_file():
        raise FileNotFoundError(
            f"No flow metadata at {path}: this is not a dataset prepared by `densetact prepare`. Run "
            f"`densetact prepare --dataset.repo_id=<recorded repo_id> --dataset.root=<recorded root>`."
        )
    return json.loads(path.read_text())


__all__ = [
    "FLOW_META_PATH",
    "FLOW_METHODS",
    "IMAGE_FEATURES",
    "PrepareError",
    "PrepareResult",
    "compute_episode_flows",
    "default_output",
    "iter_video_frames",
    "load_flow_metadata",
    "prepare_dataset",
    "train_only_stats",
    "install_fast_reader",
    "use_fast_reader",
]
