"""A ``densetact simulate`` recording on disk: the parts folder of its finished trials, the manifest that
names the trial of each episode, and the merge of the one into the other.

Each trial is recorded as a one-episode dataset of its own in the parts folder beside the root,
``.<root>.parts/``, under a ``.tmp`` name that becomes the trial's name once LeRobot has finalised it; the
parts folder also holds the settings of the run that writes it (``RUN_FILE``). The merge appends the
finished trials to the root and writes the manifest (``meta/MANIFEST``), so that a stopped run can be
resumed with exactly the trials it lacks, and ``densetact prepare`` can carry the run's settings along.
The command itself (``cli/simulate.py``) records the trials and decides when to merge.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from lerobot_densetact.data.checks import make_room
from lerobot_densetact.errors import DenseTactError

# In the root's meta/: the settings of the run and the trial of each episode, in episode order, so that
# `--resume=true` knows which trials a root holds (a task string names the class, not the trial).
MANIFEST = "densetact_simulate.json"
# In the parts folder: the settings of the run that writes it, checked by `--resume=true`.
RUN_FILE = "run.json"
# LeRobot's aggregation appends each trial to the open data file by reading and rewriting it whole, so a
# merge costs (trials) x (file size), quadratic in the trials with LeRobot's 100 MB files. Files of a few
# trials keep the merge linear in the trials (docs/classifier.md, the 160-trial dataset's timing).
MERGE_DATA_FILE_MB = 20
_TRIAL_DIR = re.compile(r"trial_L(\d+)_E(\d+)$")
TrialKey = tuple[int, int]  # (layers, episode): with the run's seed and material, all that makes a trial


def parts_dir(root: Path) -> Path:
    """The hidden folder beside ``root`` where a run keeps its trials until they are merged."""
    return root.with_name(f".{root.name}.parts")


def trial_name(trial: TrialKey) -> str:
    """The name of a trial's one-episode dataset in the parts folder (and of its repo id's suffix)."""
    return f"trial_L{trial[0]}_E{trial[1]:04d}"


def finished_trials(parts: Path) -> dict[TrialKey, Path]:
    """The trials whose one-episode dataset is finalised (a folder with the trial's name, not ``.tmp``)."""
    out = {}
    if parts.is_dir():
        for path in parts.iterdir():
            match = _TRIAL_DIR.match(path.name)
            if match and (path / "meta" / "info.json").is_file():
                out[(int(match[1]), int(match[2]))] = path
    return out


def read_manifest(root: Path) -> dict | None:
    """The run settings and the trial of each episode of a root ``densetact simulate`` wrote, or None."""
    path = Path(root) / "meta" / MANIFEST
    return json.loads(path.read_text()) if path.is_file() else None


def manifest_trials(manifest: dict | None) -> list[TrialKey]:
    """The trials of a root's episodes, in episode order, from its manifest (none without one)."""
    return [(t["layers"], t["episode"]) for t in manifest["trials"]] if manifest else []


def start_parts(parts: Path, run: dict) -> None:
    """Open the parts folder for a run with the settings ``run`` (written down for a later ``--resume``)."""
    parts.mkdir(parents=True, exist_ok=True)
    (parts / RUN_FILE).write_text(json.dumps(run, indent=2))


def make_room_for_a_new_run(root: Path, overwrite: bool) -> None:
    """Refuse to start over a partial run without being told what to do with it: its finished trials are
    kept with --resume=true or deleted with --overwrite=true, never deleted silently."""
    stranded = sorted(root.parent.glob(f".{root.name}.part*"))  # `.parts`, and older versions' `.partN`
    manifest = read_manifest(root) if root.is_dir() else None
    if not overwrite:
        if stranded:
            raise DenseTactError(
                f"{stranded[0]} holds {len(finished_trials(parts_dir(root)))} finished trial(s) of an "
                f"interrupted `densetact simulate` into {root}. Pass --resume=true to keep them and record "
                f"the rest, or --overwrite=true to delete them and start again."
            )
        if manifest is not None:
            raise DenseTactError(
                f"{root} already holds {len(manifest['trials'])} simulated trial(s). Pass --resume=true to "
                f"record the trials it lacks, --overwrite=true to replace it, or choose another "
                f"--dataset.root."
            )
    make_room(root, overwrite, root_flag="--dataset.root")
    for path in stranded:
        shutil.rmtree(path)


def _flat(settings: dict, prefix: str = "--") -> dict:
    out = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _check_same_run(recorded: dict, now: dict, where: Path) -> None:
    then, now = _flat(recorded), _flat(now)
    differ = [
        f"{k} was {then.get(k)!r}, now {now.get(k)!r}"
        for k in sorted(then | now)
        if then.get(k) != now.get(k)
    ]
    if differ:
        raise DenseTactError(
            f"--resume=true continues a run with the settings it was recorded with ({where}), and these "
            f"differ: {'; '.join(differ)}. Give the same settings, or record into another --dataset.root."
        )


def resumable_trials(root: Path, parts: Path, run: dict) -> set[TrialKey]:
    """The trials a partial run finished, in its root and its parts folder; an error where they are not
    this run's."""
    done: set[TrialKey] = set()
    if root.exists():
        manifest = read_manifest(root)
        if manifest is None:
            raise DenseTactError(
                f"{root} has no meta/{MANIFEST}, so it was not written by this version of `densetact "
                f"simulate` and which trials it holds is unknown: --resume=true cannot continue it. Choose "
                f"another --dataset.root, or pass --overwrite=true instead to replace it."
            )
        _check_same_run(manifest["run"], run, root / "meta" / MANIFEST)
        done |= set(manifest_trials(manifest))
    if (parts / RUN_FILE).is_file():
        _check_same_run(json.loads((parts / RUN_FILE).read_text()), run, parts / RUN_FILE)
        done |= set(finished_trials(parts))
    return done


def finish_interrupted_merge(root: Path) -> None:
    """Undo what an interrupt in the middle of :func:`merge_trials` left: the trials it was merging are still in
    the parts folder, so the old root is put back and the half-built copy deleted."""
    replaced, merging = root.with_name(f".{root.name}.replaced"), root.with_name(f".{root.name}.merging")
    if replaced.exists():
        if root.exists():
            shutil.rmtree(replaced)
        else:
            replaced.rename(root)
    shutil.rmtree(merging, ignore_errors=True)


def merge_trials(repo_id: str, root: Path, order: list[TrialKey], run: dict) -> list[TrialKey]:
    """Add the finished trials of the parts folder to the root, after the episodes it holds, in the order of
    ``order``; return the trials the root holds.

    An interrupt at any point loses nothing and merges nothing twice: the merged dataset is built beside the
    root and put in its place by renames, its manifest names every trial it holds, and the parts are deleted
    only after (a part whose trial the root already lists is not merged again)."""
    from lerobot.datasets.aggregate import aggregate_datasets

    parts = parts_dir(root)
    manifest = read_manifest(root) if root.exists() else None
    if root.exists() and manifest is None:
        raise RuntimeError(f"{root} has no meta/{MANIFEST}; not merging the trials of {parts} into it.")
    held = manifest_trials(manifest)
    finished = finished_trials(parts)
    rank = {trial: i for i, trial in enumerate(order)}
    new = sorted((t for t in finished if t not in held), key=lambda t: (rank.get(t, len(rank)), t))
    if new:
        sources = [(repo_id, root)] if manifest else []
        sources += [(f"{repo_id}_{trial_name(t)}", finished[t]) for t in new]
        merging = root.with_name(f".{root.name}.merging")
        shutil.rmtree(merging, ignore_errors=True)
        aggregate_datasets(
            [r for r, _ in sources],
            repo_id,
            roots=[p for _, p in sources],
            aggr_root=merging,
            data_files_size_in_mb=MERGE_DATA_FILE_MB,
        )
        held = held + new
        (merging / "meta" / MANIFEST).write_text(
            json.dumps({"run": run, "trials": [{"layers": k, "episode": e} for k, e in held]}, indent=1)
        )
        if root.exists():
            replaced = root.with_name(f".{root.name}.replaced")
            root.rename(replaced)
            merging.rename(root)
            shutil.rmtree(replaced)
        else:
            merging.rename(root)
    shutil.rmtree(parts, ignore_errors=True)  # what is left: merged trials, and the `.tmp` of unfinished ones
    return held
