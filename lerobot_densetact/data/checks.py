"""What a dataset must be before a step reads or writes it: each check raises a DenseTactError that names
the problem and the fix, before anything is written or deleted."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from lerobot_densetact.constants import TACTILE_SENSORS
from lerobot_densetact.data.labels import format_task, parse_task
from lerobot_densetact.errors import DenseTactError

IMAGE_FEATURES: dict[str, str] = {sensor: f"observation.images.{sensor}" for sensor in TACTILE_SENSORS}


def dataset_fingerprint(root: str | Path) -> str:
    """A short hash of a dataset's metadata (``meta/info.json`` and the per-episode rows, whose statistics
    differ between any two recordings), so that a model knows the dataset it was trained on, whatever its
    repo id or folder is called."""
    digest = hashlib.sha256()
    meta = Path(root) / "meta"
    for path in [meta / "info.json", *sorted((meta / "episodes").glob("*/*.parquet"))]:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def resolve_root(repo_id: str, root: str | Path | None) -> Path:
    """The local folder of a recorded dataset (``$HF_LEROBOT_HOME/<repo_id>`` by default)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    path = Path(root).expanduser() if root is not None else Path(HF_LEROBOT_HOME) / repo_id
    if not path.exists():
        raise DenseTactError(
            f"Dataset root {path} does not exist. Pass --dataset.root=<folder of the recorded dataset> "
            f"(the folder that holds meta/info.json, as written by lerobot-record or densetact simulate)."
        )
    if not (path / "meta" / "info.json").is_file():
        raise DenseTactError(
            f"{path} is not a LeRobot dataset (no meta/info.json). Pass --dataset.root=<folder of the "
            f"recorded dataset>, the folder that holds meta/info.json."
        )
    require_finalised(path)
    return path


def _has_parquet_footer(path: Path) -> bool:
    import pyarrow.parquet as pq

    try:
        pq.read_metadata(path)  # the footer alone: cheap whatever the file's size
    except Exception:  # pyarrow's ArrowInvalid, or an OSError on a file cut short
        return False
    return True


def require_finalised(root: str | Path) -> None:
    """An error when the dataset at ``root`` was never finalised, read from its files alone.

    LeRobot (0.6) writes a dataset's episode index (``meta/episodes/``) and the footer of its open data file
    only when the recording ends. A ``lerobot-record`` killed (SIGKILL, a crash, the power) before then
    leaves ``meta/info.json`` counting the saved episodes, their videos, and a data file without a footer;
    LeRobot then takes the missing index for a dataset to download and fails with a network error
    (``httpx.ConnectError``, ``OfflineModeIsEnabled``) that says nothing of the cause. A folder without
    ``meta/info.json`` is not checked: that is not a local dataset at all."""
    import json

    root = Path(root).expanduser()
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return
    try:
        saved = int(json.loads(info_path.read_text()).get("total_episodes") or 0)
    except (ValueError, AttributeError):
        raise DenseTactError(f"{info_path} is not readable JSON; the dataset at {root} is damaged.") from None
    index = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    unreadable = [
        p for p in [*sorted((root / "data").glob("*/*.parquet")), *index] if not _has_parquet_footer(p)
    ]
    if (saved and not index) or unreadable:
        what = (
            f"{', '.join(str(p.relative_to(root)) for p in unreadable[:3])} has no parquet footer"
            if unreadable
            else "meta/episodes/ is missing"
        )
        kept = "; its videos/ still hold the saved episodes' frames" if (root / "videos").is_dir() else ""
        raise DenseTactError(
            f"The dataset at {root} was not finalised (the recording was killed): {what}, and meta/info.json "
            f"counts {saved} saved episode(s). LeRobot writes a dataset's episode index and its data file's "
            f"footer only when the recording ends (Ctrl-C or the last episode), so these episodes cannot be "
            f"read, neither by this plugin nor by lerobot-record --resume=true. Record them again with a new "
            f"--dataset.root (this folder is left as it is{kept})."
        )


def check_tactile_features(features: dict, root: Path) -> None:
    missing = [key for key in IMAGE_FEATURES.values() if key not in features]
    if missing and any(key.startswith("observation.flow.") for key in features):
        raise DenseTactError(
            f"The dataset at {root} is already prepared (it holds {sorted(k for k in features if k.startswith('observation.flow.'))} "
            f"and no tactile videos): train on it directly, or prepare the recorded dataset it came from."
        )
    if missing:
        raise DenseTactError(
            f"The dataset at {root} has no tactile camera feature(s) {missing}. Its features are: "
            f"{sorted(features)}. Record with the DenseTact gripper (cameras named "
            f"{list(TACTILE_SENSORS)}) so that the dataset holds {list(IMAGE_FEATURES.values())}."
        )
    for key in IMAGE_FEATURES.values():
        if features[key]["dtype"] not in ("video", "image"):
            raise DenseTactError(
                f"Feature {key} of {root} has dtype {features[key]['dtype']!r}, not video/image."
            )


def require_episodes(meta) -> None:
    """An error when the dataset holds no saved episode."""
    if not meta.total_episodes or meta.episodes is None:
        raise DenseTactError(
            f"The dataset at {meta.root} has no saved episode (a recording stopped before its first episode "
            f"was saved leaves one like this). Record at least one episode per class, with a new --dataset.root."
        )


def episode_tasks(meta) -> dict[int, str]:
    """Episode index -> its task string; an error when there is no episode, or one has none or several."""
    require_episodes(meta)
    out = {}
    for row in meta.episodes:
        tasks = list(row["tasks"])
        if len(tasks) != 1:
            raise DenseTactError(
                f"Episode {row['episode_index']} has tasks {tasks}; each episode needs exactly one task, "
                f"its label, like {format_task('cloth', 2)!r}."
            )
        out[int(row["episode_index"])] = tasks[0]
    return out


def episode_layers(tasks: dict[int, str]) -> dict[int, int]:
    """Episode index -> layer count, parsed from the tasks; the error names every bad episode."""
    layers, bad, reason = {}, [], ""
    for ep, task in sorted(tasks.items()):
        try:
            layers[ep] = parse_task(task).layers
        except ValueError as err:
            bad.append(f"episode {ep}: {task!r}")
            reason = reason or str(err)
    if bad:
        example = format_task("cloth", 2)
        raise DenseTactError(
            f"Cannot read the layer label of {len(bad)} episode(s): {'; '.join(bad[:10])}"
            f"{' ...' if len(bad) > 10 else ''}. {reason} Labels are written by "
            f"lerobot_densetact.data.labels.format_task; re-record those episodes with "
            f"--dataset.single_task='{example}' (the right material and count), or fix meta/tasks.parquet."
        )
    return layers


def label_warnings(tasks: dict[int, str], layers: dict[int, int], fractions) -> list[str]:
    """What about the labels is legal but probably not meant: materials mixed in one dataset, and classes
    too small for the split to hold any of their trials out for validation or test."""
    from lerobot_densetact.data.split import split_counts

    warnings = []
    materials = sorted({parse_task(task).material for task in tasks.values()})
    if len(materials) > 1:
        warnings.append(
            f"The dataset mixes materials {materials}: the classifier counts layers whatever the material, so "
            f"its accuracy will be that of the mix. Record one dataset per material to compare them."
        )
    per_class: dict[int, int] = {}
    for k in layers.values():
        per_class[k] = per_class.get(k, 0) + 1
    thin = {k: n for k, n in sorted(per_class.items()) if 0 in split_counts(n, fractions)[1:]}
    if thin:
        listed = ", ".join(f"{k} layers: {n}" for k, n in thin.items())
        warnings.append(
            f"Too few trials in some classes for the split to hold any out for validation and test ({listed} "
            f"trials): evaluation will have nothing of them to test. Record at least 3 per class, better 10."
        )
    return warnings


def make_room(
    output_root: Path,
    overwrite: bool,
    *,
    source_root: Path | None = None,
    overwrite_flag: str = "--overwrite=true",
    root_flag: str = "--output.root",
) -> None:
    """Make room for a new dataset at ``output_root``: refuse the source itself (or a folder inside it), an
    existing dataset without ``overwrite``, and any folder that is not a LeRobot dataset, which is never
    deleted, even with ``overwrite``. The flags name the user's options in the messages."""
    out = Path(output_root).expanduser().resolve()
    if source_root is not None:
        src = Path(source_root).resolve()
        if out == src or src in out.parents:
            raise DenseTactError(
                f"The output {out} is the recorded dataset or inside it. Choose another {root_flag}."
            )
    if not out.exists():
        return
    if not overwrite:
        raise DenseTactError(
            f"{out} already exists. Pass {overwrite_flag} to replace it, or choose another {root_flag}."
        )
    if not out.is_dir() or (any(out.iterdir()) and not (out / "meta" / "info.json").is_file()):
        raise DenseTactError(
            f"{out} exists and is not a LeRobot dataset; not deleting it even with {overwrite_flag}. Choose "
            f"another {root_flag}."
        )
    shutil.rmtree(out)
