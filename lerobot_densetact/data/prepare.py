"""The steps of ``densetact prepare`` (``cli/prepare.py`` runs them in order): tactile optical flow instead
of videos, a split, and normalisation statistics from the training episodes only.

A prepared dataset is a LeRobotDataset without videos holding, per frame, ``observation.flow.tactile_left``
and ``observation.flow.tactile_right`` (float32 (2, 96, 128): magnitude, angle; see
:mod:`lerobot_densetact.tactile.flow`), ``observation.state``, ``action`` and any other non-image feature of
the recording, with the recording's tasks (labels), episode indices and fps, plus:

- ``meta/flow.json``: how the flow was made (method, parameters, resolution, pooling, units, source, and
  ``rescaled_to_interval_s``: the nominal interval each pair's flow was rescaled to, where the recording
  carries the cameras' frame intervals, else null; see :func:`nominal_interval_s`);
- ``meta/split.json``: the per-class train/val/test split and the rule that made it
  (:mod:`lerobot_densetact.data.split`);
- ``meta/stats.json``: rewritten from the *train* episodes only (:mod:`lerobot_densetact.data.stats`).

Flow is computed in worker processes (one episode at a time, OpenCV single-threaded in each); the main
process writes the output dataset. Nothing here needs a GPU.

The faithful flow costs hours on a large recording, so a prepare that is stopped (Ctrl-C, an error) keeps
the episodes it has written, finalised, with ``meta/prepare_progress.jsonl``: which source and method they
came from, and each one's flow stats. Until a run with ``resume`` completes it, the dataset has no split or
flow metadata and :func:`check_finished` refuses it, so nothing trains on part of a recording by mistake.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FLOW_SHAPE,
    FRAME_INTERVAL_FEATURES,
    TACTILE_SENSORS,
    VIDEO_BACKEND,
)
from lerobot_densetact.data.checks import IMAGE_FEATURES, finite_recorded_trial
from lerobot_densetact.data.frames import FrameSource
from lerobot_densetact.data.reader import EpisodeReader
from lerobot_densetact.data.split import make_split, write_split
from lerobot_densetact.data.stats import channel_stats, train_only_stats
from lerobot_densetact.data.storage import recompress_data_files
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.tactile.flow import FlowComputer, rescale_to_interval

FLOW_META_PATH = "meta/flow.json"
PROGRESS_PATH = "meta/prepare_progress.jsonl"
FLOW_NAMES = ["channel", "height", "width"]  # channel 0 magnitude, 1 angle
OUTPUT_SUFFIX = "_flow"
_LEROBOT_DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
logger = logging.getLogger(__name__)
STATS_NOTE = (
    "meta/stats.json is computed from the train episodes of meta/split.json only; flow stats are per "
    "channel (shape (2, 1, 1))"
)


@dataclass
class EpisodeJob:
    episode_index: int
    length: int
    fps: int
    method: str
    sources: dict[str, FrameSource] = field(default_factory=dict)  # sensor -> frames
    # sensor -> (length,) seconds since each frame's previous one; None: flow is not rescaled
    intervals: dict[str, np.ndarray] | None = None


@dataclass
class PrepareResult:
    root: Path
    repo_id: str
    num_episodes: int
    num_frames: int
    method: str
    split: dict
    seconds: float
    # episode -> leading frames whose non-finite joint positions hold the episode's first finite value
    held: dict[int, int] = field(default_factory=dict)


def default_output(repo_id: str, root: str | Path | None) -> tuple[str, Path]:
    """The default output: ``<repo_id>_flow`` at ``<root>_flow`` (or ``$HF_LEROBOT_HOME/<repo_id>_flow``)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    out_repo = f"{repo_id}{OUTPUT_SUFFIX}"
    if root is None:
        return out_repo, Path(HF_LEROBOT_HOME) / out_repo
    return out_repo, Path(f"{Path(root).expanduser().resolve()}{OUTPUT_SUFFIX}")


def flow_dataset_features(meta) -> dict[str, dict]:
    """The prepared dataset's features: the recording's non-image features, and the two flow arrays."""
    features = {
        k: {**ft, "shape": tuple(ft["shape"])}
        for k, ft in meta.features.items()
        if ft["dtype"] not in ("video", "image")
        and k not in _LEROBOT_DEFAULT_FEATURES
        and k not in FLOW_FEATURES.values()
    }
    for key in FLOW_FEATURES.values():
        features[key] = {"dtype": "float32", "shape": tuple(FLOW_SHAPE), "names": list(FLOW_NAMES)}
    return features


def interval_columns(meta) -> dict[str, int] | None:
    """Where each sensor's frame interval is in ``observation.state`` (sensor -> index), or None if the
    recording does not carry them all (the paper's data, recordings made before the gripper reported them)."""
    names = list((meta.features.get("observation.state") or {}).get("names") or [])
    if not all(name in names for name in FRAME_INTERVAL_FEATURES.values()):
        return None
    return {sensor: names.index(name) for sensor, name in FRAME_INTERVAL_FEATURES.items()}


def nominal_interval_s(meta) -> float | None:
    """The interval (s) that prepare rescales each frame pair's flow to, ``meta/flow.json``'s
    ``rescaled_to_interval_s``: the dataset's nominal 1/fps where it carries the cameras' frame intervals,
    else None (its flow is per frame pair, as recorded)."""
    return None if interval_columns(meta) is None else 1.0 / float(meta.fps)


def episode_jobs(meta, root: Path, method: str) -> list[EpisodeJob]:
    """One flow job per episode of the recording, naming where each sensor's frames are and, where the
    recording has them, each frame's interval since the one before."""
    columns = interval_columns(meta)
    states = None if columns is None else EpisodeReader(root, ["observation.state"], dtype=np.float64)
    jobs = []
    for row in meta.episodes:
        ep = int(row["episode_index"])
        job = EpisodeJob(ep, int(row["length"]), int(meta.fps), method)
        if states is not None:
            state = states.episode(ep)["observation.state"]
            job.intervals = {sensor: state[:, i] for sensor, i in columns.items()}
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


def compute_episode_flows(job: EpisodeJob) -> tuple[int, dict[str, np.ndarray], dict, dict]:
    """Worker: the (T, 2, 96, 128) float32 flow of each sensor of one episode, the source frame size and the
    flow's per-channel stats (computed here, in parallel: the main process writes the episodes one by one)."""
    flows, sizes, stats = {}, {}, {}
    for sensor, source in job.sources.items():
        computer = FlowComputer(job.method)
        out = np.zeros((job.length, *FLOW_SHAPE), dtype=np.float32)
        n = 0
        for n, frame in enumerate(source.frames(job.episode_index, job.length, job.fps), start=1):
            if n > job.length:
                raise DenseTactError(
                    f"Episode {job.episode_index}: more {sensor} frames than its {job.length}."
                )
            if n == 1:
                sizes[sensor] = [int(frame.shape[1]), int(frame.shape[0])]
            out[n - 1] = computer(frame)
        if n != job.length:
            raise DenseTactError(
                f"Episode {job.episode_index}: {n} {sensor} frames, its length is {job.length}."
            )
        if job.intervals is not None:  # each pair as if it were 1/fps apart (frame 0's zeros stay zeros)
            out = rescale_to_interval(out, job.intervals[sensor][: job.length], 1.0 / job.fps)
        flows[FLOW_FEATURES[sensor]] = out
        stats[FLOW_FEATURES[sensor]] = channel_stats(out)
    return job.episode_index, flows, sizes, stats


def bounded_map(pool: Executor, fn: Callable, items: Iterable, ahead: int) -> Iterator:
    """``pool.map(fn, items)``, in order, with at most ``ahead`` calls submitted and not yet consumed.

    ``Executor.map`` submits every call at once, so results that the workers finish faster than the caller
    consumes them pile up: in :func:`write_flow_dataset` each is an episode's flow (about 50 MB at 255
    frames), and with more workers than the writer keeps pace with the pile would grow with the dataset
    (docs/results.md#memory-of-densetact-prepare). The next call is submitted before a result is handed
    over, so the workers stay busy while the caller works."""
    if ahead < 1:
        raise ValueError(f"ahead must be at least 1, not {ahead}.")
    items = iter(items)
    pending = deque(pool.submit(fn, item) for item in islice(items, ahead))
    while pending:
        result = pending.popleft().result()
        pending.extend(pool.submit(fn, item) for item in islice(items, 1))
        yield result


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)


@dataclass
class Progress:
    """What ``meta/prepare_progress.jsonl`` holds: the run's source and method, and per written episode its
    flow stats and source frame sizes, which the finished dataset's stats and metadata need.

    JSON lines: the first names the run, then one line is appended per episode written, so recording an
    episode costs the same at the ten-thousandth as at the first; a stopped run adds the seconds it took, so
    that the finished dataset's ``meta/flow.json`` counts every run's."""

    source_root: str
    source_episodes: int
    method: str
    flow_stats: dict[int, dict] = field(default_factory=dict)  # episode -> feature -> channel_stats
    frame_sizes: dict[int, dict] = field(default_factory=dict)  # episode -> sensor -> [width, height]
    earlier_seconds: float = 0.0  # the stopped runs' time

    def start(self, root: Path) -> None:
        """Write the file anew, holding the run's line only."""
        run = {
            "source_root": self.source_root,
            "source_episodes": self.source_episodes,
            "method": self.method,
        }
        (root / PROGRESS_PATH).write_text(json.dumps(run) + "\n")

    def add(self, root: Path, episode: int, flow_stats: dict, frame_sizes: dict) -> None:
        """Note one more written episode, here and at the end of the file."""
        self.flow_stats[episode], self.frame_sizes[episode] = flow_stats, frame_sizes
        with open(root / PROGRESS_PATH, "a") as f:
            f.write(json.dumps(self._episode_line(episode)) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def add_seconds(self, root: Path, seconds: float) -> None:
        """Note the time a run took before it was stopped."""
        self.earlier_seconds += seconds
        with open(root / PROGRESS_PATH, "a") as f:
            f.write(json.dumps({"run_seconds": round(seconds, 2)}) + "\n")

    def _episode_line(self, episode: int) -> dict:
        stats = {
            k: {n: np.asarray(v).tolist() for n, v in st.items()}
            for k, st in self.flow_stats[episode].items()
        }
        return {"episode": episode, "flow_stats": stats, "frame_sizes": self.frame_sizes[episode]}

    @classmethod
    def read(cls, root: Path) -> Progress | None:
        path = root / PROGRESS_PATH
        if not path.is_file():
            return None
        lines = path.read_text().splitlines()
        try:
            run = json.loads(lines[0])
            progress = cls(run["source_root"], int(run["source_episodes"]), run["method"])
        except (IndexError, KeyError, ValueError):
            raise DenseTactError(
                f"{path} does not name the run that wrote it: {root} cannot be resumed. Start over with "
                "--overwrite=true."
            ) from None
        for number, line in enumerate(lines[1:], start=2):
            try:
                e = json.loads(line)
            except ValueError:
                if number == len(lines):  # cut short by a kill mid-write; the episode count check catches it
                    break
                raise DenseTactError(
                    f"{path}, line {number}, is not JSON: {root} cannot be resumed. Start over with "
                    "--overwrite=true."
                ) from None
            if "run_seconds" in e:
                progress.earlier_seconds += float(e["run_seconds"])
                continue
            ep = int(e["episode"])
            progress.flow_stats[ep] = {k: {n: np.asarray(v) for n, v in st.items()} for k, st in e["flow_stats"].items()}  # fmt: skip
            progress.frame_sizes[ep] = e["frame_sizes"]
        return progress


def unfinished_message(root: Path, progress: Progress) -> str:
    return (
        f"{root} is an unfinished `densetact prepare` ({len(progress.flow_stats)} of "
        f"{progress.source_episodes} episodes, method {progress.method}, from {progress.source_root}). "
        "Run the same densetact prepare command with --resume=true to finish it, or --overwrite=true to "
        "start over."
    )


def check_finished(root: str | Path) -> None:
    """Refuse a prepared dataset that a stopped ``densetact prepare`` left half done."""
    progress = Progress.read(Path(root))
    if progress is not None:
        raise DenseTactError(unfinished_message(Path(root), progress))


def write_flow_dataset(
    meta,
    source_root: Path,
    repo_id: str,
    root: Path,
    method: str,
    tasks: Mapping[int, str],
    num_workers: int,
    progress: Callable[[int], object],
    resume: Progress | None = None,
    started: float | None = None,
    held: Mapping[int, int] | None = None,
) -> tuple[dict[int, dict], dict[str, set]]:
    """Write the prepared dataset ``repo_id`` at ``root``, episode by episode, as the workers finish them;
    with ``resume`` (the :class:`Progress` of an unfinished run at ``root``, which :func:`check_resumable`
    has passed), append the episodes it lacks (see the module docstring).

    Returns the per-episode flow stats and the source frame sizes seen per sensor. A failure before the
    first episode is written removes the output; after it, the output keeps what it has, finalised and
    marked unfinished, with the seconds since ``started`` (a ``time.perf_counter()``; default: this call's
    start). ``held``: the episodes whose leading non-finite joint positions are held at their first finite
    value, as :func:`~lerobot_densetact.data.checks.recorded_joint_repairs` found (and said) before."""
    from lerobot.datasets import LeRobotDataset

    started = time.perf_counter() if started is None else started
    features = flow_dataset_features(meta)
    copy_keys = [k for k in features if k not in FLOW_FEATURES.values()]
    reader = EpisodeReader(source_root, copy_keys, dtype=None)
    done = resume
    if done is not None:
        out = LeRobotDataset.resume(repo_id, root=root, video_backend=VIDEO_BACKEND)
        if out.meta.total_episodes != len(done.flow_stats):
            raise DenseTactError(
                f"{root} holds {out.meta.total_episodes} episodes but its {PROGRESS_PATH} lists "
                f"{len(done.flow_stats)}: it cannot be resumed. Start over with --overwrite=true."
            )
    else:
        done = Progress(str(source_root.resolve()), int(meta.total_episodes), method)
        out = LeRobotDataset.create(
            repo_id=repo_id,
            fps=meta.fps,
            features=features,
            root=root,
            robot_type=meta.robot_type,
            use_videos=False,
            video_backend=VIDEO_BACKEND,
        )
        done.start(root)
    progress(len(done.flow_stats))
    jobs = [
        job for job in episode_jobs(meta, source_root, method) if job.episode_index not in done.flow_stats
    ]
    workers = max(1, min(num_workers, len(jobs)))
    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker)
        results = bounded_map(pool, compute_episode_flows, jobs, ahead=2 * workers)
    else:
        _init_worker()
        results = map(compute_episode_flows, jobs)
    try:
        for ep, flows, sizes, episode_stats in results:
            columns = reader.episode(ep)
            if held and ep in held:  # found (and said) by checks.recorded_joint_repairs before writing
                for key in set(columns) & {"observation.state", "action"}:
                    columns[key], _ = finite_recorded_trial(columns[key], features[key].get("names") or [])
            length = len(next(iter(flows.values())))
            if any(len(v) != length for v in columns.values()):
                raise DenseTactError(
                    f"Episode {ep}: {length} tactile frames but another number of data rows."
                )
            for t in range(length):
                frame = {k: columns[k][t].astype(np.dtype(features[k]["dtype"])) for k in copy_keys}
                frame.update((key, flow[t]) for key, flow in flows.items())
                frame["task"] = tasks[ep]
                out.add_frame(frame)
            out.save_episode()
            done.add(root, ep, episode_stats, sizes)
            progress(1)
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        out.finalize()
        if not done.flow_stats:
            shutil.rmtree(root, ignore_errors=True)
        else:
            done.add_seconds(root, time.perf_counter() - started)
            logger.warning(
                f"Kept the {len(done.flow_stats)} of {done.source_episodes} episodes written so far at {root}. "
                "Run the same command with --resume=true to finish it."
            )
        raise
    if pool is not None:
        pool.shutdown(wait=True)
    out.finalize()
    source_sizes: dict[str, set] = {sensor: set() for sensor in TACTILE_SENSORS}
    for sizes in done.frame_sizes.values():
        for sensor, size in sizes.items():
            source_sizes[sensor].add(tuple(size))
    return done.flow_stats, source_sizes


def check_resumable(root: Path, done: Progress, meta, source_root: Path, method: str) -> None:
    """The unfinished run at ``root`` was made from this recording with this method."""
    source = str(source_root.resolve())
    if (done.source_root, done.source_episodes, done.method) != (source, int(meta.total_episodes), method):
        raise DenseTactError(
            f"--resume=true: {root} was being prepared from {done.source_root} ({done.source_episodes} "
            f"episodes) with method {done.method}, not from {source} ({meta.total_episodes} episodes) with "
            f"{method}. Give the same --dataset.root and --flow_method, or start over with --overwrite=true."
        )


def finish_prepared(
    root: Path,
    layers: Mapping[int, int] | Sequence[int],
    flow_stats: Mapping[int, dict],
    flow_meta: dict,
    *,
    split_seed: int,
    fractions: Sequence[float],
    compression: str,
    split_rule: str = "seeded",
) -> dict:
    """What every prepared dataset gets once its episodes are written: its data files recompressed, the
    split (by ``split_rule``), train-only stats and ``meta/flow.json`` (``flow_meta``, noted with the
    compression and the stats' origin). Returns the split."""
    from lerobot.datasets.io_utils import write_stats

    recompress_data_files(root, compression)
    split = make_split(layers, seed=split_seed, fractions=fractions, rule=split_rule)
    write_split(root, split)
    write_stats(train_only_stats(root, split["train"], flow_stats), root)
    meta = {**flow_meta, "parquet_compression": compression, "stats": STATS_NOTE}
    (root / FLOW_META_PATH).write_text(json.dumps(meta, indent=2) + "\n")
    (root / PROGRESS_PATH).unlink(missing_ok=True)
    return split


def load_flow_metadata(root: str | Path) -> dict:
    """``meta/flow.json`` of a prepared dataset: how its flow was made."""
    path = Path(root) / FLOW_META_PATH
    if not path.is_file():
        raise DenseTactError(
            f"No flow metadata at {path}: this is not a dataset prepared by `densetact prepare`. Run "
            f"`densetact prepare --dataset.repo_id=<recorded repo_id> --dataset.root=<recorded root>`."
        )
    return json.loads(path.read_text())
