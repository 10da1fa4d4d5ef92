"""`densetact import-paper`: the paper's published trials (Zenodo record 13328677) as a prepared dataset.

    densetact import-paper --npz_dir=downloads/densetact_cloth --material=cloth \\
        --dataset.repo_id=me/paper_cloth --dataset.root=data/paper_cloth
    densetact import-paper --npz_dir=downloads/densetact_paper --material=paper --classes='[2,3]'

Reads one material's NPZ files of the release (``calibrated_flow_data_{k}_layers.npz``,
``uncalibrated_flow_data_{k}_layers.npz``, ``wrench_data_{k}_layers.npz``, ``joint_data_{k}_layers.npz`` for
each class k) and writes a dataset with the layout of ``densetact prepare``'s output, so that
``lerobot-train --policy.type=layer_classifier`` and ``densetact evaluate`` take it unchanged, on the paper's
own split (each class in file order, cut at ``int(0.70 n)`` and ``int(0.85 n)``; ``--split_rule=seeded``
for the project's seeded one). The work is :func:`lerobot_densetact.data.paper_npz.import_paper_npz`; this
command checks every file's presence and array shapes from the NPZ headers (a zip not unpacked, a folder one
level too high, a class missing, classes of different lengths are each named with the fix), and every joint
and wrench value, before anything is loaded whole or written; says how much memory and disk the import
needs, and prints the commands to run next. See docs/paper_data.md.
"""

from __future__ import annotations

import logging
import math
import shlex
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.cli.options import HubDatasetRef, check_split_flags, tracking_off_flag
from lerobot_densetact.constants import FLOW_SHAPE, NUM_CLASSES, TACTILE_LEFT, TACTILE_RIGHT
from lerobot_densetact.data.split import DEFAULT_FRACTIONS, DEFAULT_SPLIT_SEED
from lerobot_densetact.errors import DenseTactError

logger = logging.getLogger(__name__)

RELEASE_URL = "https://zenodo.org/records/13328677"
MATERIALS = ("cloth", "paper")  # the release's two sets of trials
GIB = 1024**3
MIB = 1024**2


@dataclass
class PaperDatasetRef(HubDatasetRef):
    """The dataset written from the release, and its Hub flags."""

    # Its identifier. Default: `local/paper_<material>` (give your Hub name to push it).
    repo_id: str = ""


@dataclass
class ImportPaperConfig:
    # Folder holding one material's NPZ files of the release (calibrated_flow_data_{k}_layers.npz,
    # uncalibrated_flow_data_{k}_layers.npz, wrench_data_{k}_layers.npz, joint_data_{k}_layers.npz), as
    # downloaded from https://zenodo.org/records/13328677 and unpacked.
    npz_dir: str = ""
    # Which material those files are: cloth or paper. It goes into every task string (`2 layers of cloth`).
    material: str = ""
    # The dataset to write, and whether to upload it (with the DenseTact dataset card, which names the
    # paper's release as its origin).
    dataset: PaperDatasetRef = field(default_factory=PaperDatasetRef)
    # Layer counts to import, e.g. --classes='[0,1]' for part of the release (less time and disk). The classes
    # are loaded one at a time, each NPZ whole, so the memory needed is that of the largest class imported
    # (the command says how much before it loads anything).
    classes: list[int] = field(default_factory=lambda: list(range(NUM_CLASSES)))
    # Replace an existing dataset at --dataset.root (a folder that is no LeRobot dataset is never deleted).
    overwrite: bool = False
    # The per-class split: `paper` (default: each class in file order, the first int(0.70 n) trials train,
    # up to int(0.85 n) val, the rest test, as the paper's code splits) or `seeded` (densetact prepare's
    # permutation seeded with --split_seed); with --split_fractions.
    split_rule: str = "paper"
    # Seed of the `seeded` split's permutation.
    split_seed: int = DEFAULT_SPLIT_SEED
    # The train, val and test fractions of each class.
    split_fractions: list[float] = field(default_factory=lambda: list(DEFAULT_FRACTIONS))
    # Parquet compression of the data files: zstd (default) or snappy.
    compression: str = "zstd"
    # Show a progress bar per class.
    progress: bool = True


@dataclass
class ImportPaperResult:
    root: Path
    repo_id: str
    material: str
    trials: dict[int, int]  # class -> trials imported
    frames: int
    split: dict
    seconds: float
    pushed: bool = False
    held: dict[int, int] = field(default_factory=dict)  # episode -> leading frames whose joints were held


def npz_array_info(path: Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of array ``key`` of the NPZ at ``path``, read from its header: nothing is loaded."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = [name.removesuffix(".npy") for name in archive.namelist()]
            if key not in members:
                shape = None
            else:
                with archive.open(f"{key}.npy") as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read_header(f)
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        raise DenseTactError(
            f"{path} is not a readable NPZ file ({err}); download it again from {RELEASE_URL}."
        ) from None
    if shape is None:
        raise DenseTactError(
            f"{path} has no array {key!r} (it has {members}). Is it a file of the release at {RELEASE_URL}?"
        )
    return tuple(shape), np.dtype(dtype)


def _missing_files_message(npz_dir: Path, missing: list[Path], classes: list[int]) -> str:
    """What to say when files are missing: where they are if a folder below holds them (a zip unpacked into a
    folder of its own), that a zip is still packed, or which classes could be imported without them."""
    from lerobot_densetact.data.paper_npz import NPZ_FILES

    shown = ", ".join(p.name for p in missing[:4]) + (
        f" and {len(missing) - 4} more" if len(missing) > 4 else ""
    )
    hint = ""
    nested = sorted(
        {
            p.parent
            for pattern in (f"*/{missing[0].name}", f"*/*/{missing[0].name}")
            for p in npz_dir.glob(pattern)
        }
    )
    present = {
        k for k in classes if all((npz_dir / name.format(k=k)).is_file() for name, _ in NPZ_FILES.values())
    }
    if nested:
        folders = " or ".join(f"--npz_dir={folder}" for folder in nested)
        which = " (one material's files each: give --material to match)" if len(nested) > 1 else ""
        hint = f" They are in a folder below it: pass {folders}{which}."
    elif any(npz_dir.glob("*.zip")):
        zips = ", ".join(p.name for p in sorted(npz_dir.glob("*.zip")))
        hint = f" {npz_dir} holds {zips}: unpack it and pass the folder the NPZ files are in."
    elif present:
        absent = sorted(set(classes) - present)
        hint = (
            f" The files of {', '.join(f'{k} layers' for k in absent)} are missing, those of the other classes "
            f"are there: download the missing ones, or import the others with --classes='{sorted(present)}'."
        )
    return (
        f"Missing {missing[0]} ({len(missing)} of the files needed: {shown}). Download the paper's release from "
        f"{RELEASE_URL} and pass --npz_dir=<the folder holding one material's *_{{k}}_layers.npz files>.{hint}"
    )


def check_release(
    npz_dir: Path, classes: list[int]
) -> dict[int, dict[str, tuple[tuple[int, ...], np.dtype]]]:
    """Every file the import of ``classes`` reads, present and of consistent shapes; their (shape, dtype)."""
    from lerobot_densetact.data.paper_npz import NPZ_FILES

    if npz_dir.is_file() and zipfile.is_zipfile(npz_dir):
        raise DenseTactError(
            f"--npz_dir={npz_dir} is a zip archive of the release: unpack it (`unzip {npz_dir} -d "
            f"{npz_dir.with_suffix('')}`) and pass --npz_dir=<the folder that holds its *_{{k}}_layers.npz files>."
        )
    if not npz_dir.is_dir():
        raise DenseTactError(
            f"NPZ folder {npz_dir} does not exist. Download the paper's release from {RELEASE_URL}, unpack it, "
            f"and pass --npz_dir=<the folder holding one material's *_{{k}}_layers.npz files>."
        )
    missing = [npz_dir / name.format(k=k) for k in classes for name, _ in NPZ_FILES.values()]
    missing = [p for p in missing if not p.is_file()]
    if missing:
        raise DenseTactError(_missing_files_message(npz_dir, missing, classes))
    info: dict[int, dict[str, tuple[tuple[int, ...], np.dtype]]] = {}
    for k in classes:
        arrays = {
            what: npz_array_info(npz_dir / name.format(k=k), key) for what, (name, key) in NPZ_FILES.items()
        }
        joint_file = npz_dir / NPZ_FILES["joint"][0].format(k=k)
        joint_shape = arrays["joint"][0]
        if len(joint_shape) != 3 or joint_shape[2] != 4 or not joint_shape[0] or not joint_shape[1]:
            raise DenseTactError(
                f"{joint_file} holds an array of shape {joint_shape}, expected (trials, frames, 4) with at least "
                f"one trial and one frame. Download it again from {RELEASE_URL}."
            )
        n, t_len = joint_shape[:2]
        expected = {
            TACTILE_LEFT: (n, 2, t_len, *FLOW_SHAPE[1:]),
            TACTILE_RIGHT: (n, 2, t_len, *FLOW_SHAPE[1:]),
            "wrench": (n, t_len, 6),
            "joint": (n, t_len, 4),
        }
        for what, (shape, _) in arrays.items():
            if shape != expected[what]:
                raise DenseTactError(
                    f"{npz_dir / NPZ_FILES[what][0].format(k=k)} holds an array of shape {shape}, expected "
                    f"{expected[what]} ({n} trials of {t_len} frames, as in {joint_file.name}). Download it "
                    f"again from {RELEASE_URL}."
                )
        info[k] = arrays
    lengths = {k: arrays["joint"][0][1] for k, arrays in info.items()}
    if len(set(lengths.values())) > 1:
        first = classes[0]
        other = next(k for k in classes if lengths[k] != lengths[first])
        raise DenseTactError(
            f"{npz_dir / NPZ_FILES['joint'][0].format(k=other)} has trials of {lengths[other]} frames, "
            f"{npz_dir / NPZ_FILES['joint'][0].format(k=first)} of {lengths[first]} "
            f"({', '.join(f'{k} layers: {t}' for k, t in lengths.items())}). The release's classes have one "
            f"length (the paper's code stacks them into one array), and a class's length would tell its label "
            f"apart: these files come from different downloads. Download them again from {RELEASE_URL}, or "
            f"import the classes of one length with --classes."
        )
    return info


def _nbytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return math.prod(shape) * dtype.itemsize


def human_size(nbytes: float) -> str:
    """``3.6 GiB``, ``12 MiB``: the figure a user compares with free memory or disk."""
    return f"{nbytes / GIB:.1f} GiB" if nbytes >= GIB else f"{max(1, round(nbytes / MIB))} MiB"


def memory_needed(info: dict) -> int:
    """Peak bytes the import holds: the largest class's arrays (each NPZ member is loaded whole) plus a few
    float32 copies of one trial's flow (the episode being written)."""
    peak = 0
    for arrays in info.values():
        shape = arrays[TACTILE_LEFT][0]
        trial = 2 * _nbytes(shape[1:], np.dtype(np.float32))
        peak = max(peak, sum(_nbytes(*a) for a in arrays.values()) + 4 * trial)
    return peak


def disk_needed(info: dict) -> int:
    """Bytes of the written flow before compression: float32, both sensors, every trial."""
    return sum(2 * _nbytes(arrays[TACTILE_LEFT][0], np.dtype(np.float32)) for arrays in info.values())


def import_paper(cfg: ImportPaperConfig) -> ImportPaperResult:
    """Check the release's files and the flags, import the trials, push if asked; return what was written."""
    import datasets
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    from lerobot_densetact.data.checks import make_room
    from lerobot_densetact.data.paper_npz import check_joints_and_wrench, import_paper_npz
    from lerobot_densetact.data.storage import check_compression

    if not cfg.npz_dir:
        raise DenseTactError(
            f"--npz_dir is required: the folder of the paper's NPZ files, downloaded from {RELEASE_URL}."
        )
    if cfg.material not in MATERIALS:
        raise DenseTactError(
            f"--material must be one of {', '.join(MATERIALS)} (the release's two sets of trials), "
            f"got {cfg.material!r}."
        )
    classes = [int(k) for k in cfg.classes]
    if not classes or len(set(classes)) != len(classes) or not all(0 <= k < NUM_CLASSES for k in classes):
        raise DenseTactError(
            f"--classes must list distinct layer counts from 0 to {NUM_CLASSES - 1}, e.g. --classes='[0,1]'; "
            f"got {cfg.classes}."
        )
    check_compression(cfg.compression)
    repo_id = cfg.dataset.repo_id or f"local/paper_{cfg.material}"
    root = (
        Path(cfg.dataset.root).expanduser()
        if cfg.dataset.root is not None
        else Path(HF_LEROBOT_HOME) / repo_id
    )
    if cfg.dataset.push_to_hub:
        from lerobot_densetact.data.card import check_pushable

        check_pushable(repo_id, "--dataset.push_to_hub", "--dataset.repo_id")
    npz_dir = Path(cfg.npz_dir).expanduser()
    info = check_release(npz_dir, classes)
    trials = {k: arrays["joint"][0][0] for k, arrays in info.items()}
    check_split_flags(cfg.split_rule, cfg.split_fractions)
    checked = check_joints_and_wrench(npz_dir, classes)
    make_room(root, cfg.overwrite, source_root=npz_dir, root_flag="--dataset.root")

    disk = disk_needed(info)
    logger.info(
        "Importing %d %s trials (%s per class %s) into %s. The classes are loaded one at a time, each file "
        "whole: this needs about %s of memory; the flow takes %s on disk before compression.",
        sum(trials.values()),
        cfg.material,
        "/".join(str(trials[k]) for k in classes),
        "/".join(str(k) for k in classes),
        root,
        human_size(memory_needed(info)),
        human_size(disk),
    )
    free = shutil.disk_usage(next(p for p in (root, *root.parents) if p.exists())).free
    if free < disk:
        logger.warning(
            "%s free at %s; the flow takes up to %s (less after compression).",
            human_size(free),
            root,
            human_size(disk),
        )
    # LeRobot's per-episode bookkeeping shows a `datasets` progress bar of its own for every episode saved.
    datasets.disable_progress_bars()
    result = import_paper_npz(
        npz_dir,
        cfg.material,
        repo_id,
        root,
        classes=classes,
        overwrite=False,  # room made above, with this command's flags in the messages
        split_seed=cfg.split_seed,
        fractions=cfg.split_fractions,
        compression=cfg.compression,
        progress=cfg.progress,
        split_rule=cfg.split_rule,
        checked=checked,
    )
    if cfg.dataset.push_to_hub:
        from lerobot_densetact.data.card import push_dataset

        push_dataset(LeRobotDataset(repo_id, root=root), cfg.dataset.tags, cfg.dataset.private)
    return ImportPaperResult(
        root=Path(result.root),
        repo_id=repo_id,
        material=cfg.material,
        trials=trials,
        frames=result.num_frames,
        split=result.split,
        seconds=result.seconds,
        pushed=cfg.dataset.push_to_hub,
        held=result.held,
    )


def next_commands(repo_id: str, root: Path) -> list[str]:
    """The ``lerobot-train`` and ``densetact evaluate`` lines for the imported dataset."""
    train_dir = Path("outputs/train") / repo_id.split("/")[-1]
    dataset = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
    train = ["lerobot-train", "--policy.type=layer_classifier", *dataset, f"--output_dir={train_dir}"]
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    evaluate = ["densetact", "evaluate", f"--policy.path={model}", *dataset]
    return [shlex.join([*train, tracking_off_flag()]), shlex.join(evaluate)]


def summary(result: ImportPaperResult) -> str:
    split = result.split
    by_class = split["by_class"]
    lines = [
        f"Wrote {result.repo_id} at {result.root}: {sum(result.trials.values())} {result.material} trials, "
        f"{result.frames} frames ({result.seconds:.1f} s).",
        "  class     trials  train/val/test",
    ]
    for k, n in result.trials.items():
        parts = by_class[str(k)]
        counts = "/".join(str(len(parts[name])) for name in ("train", "val", "test"))
        label = f"{k} layer{'s' if k != 1 else ''}"
        lines.append(f"  {label:<8}  {n:>6}  {counts}")
    rule = "the paper's, in file order" if split["rule"] == "paper" else f"seeded, seed {split['seed']}"
    lines.append(
        f"  all       {sum(result.trials.values()):>6}  "
        f"{len(split['train'])}/{len(split['val'])}/{len(split['test'])} "
        f"(split {rule}: meta/split.json)"
    )
    if result.held:
        lines.append(
            f"The leading joint positions of {len(result.held)} trial(s) were NaN (the recorder's, before its "
            f"first joint message) and hold each trial's first finite value: episodes {sorted(result.held)} "
            "(listed above, and in meta/flow.json under joints_held)."
        )
    if result.pushed:
        lines.append(f"Pushed to the Hub as {result.repo_id}.")
    lines += ["", "Next: train the classifier, then evaluate it on the test trials (docs/paper_data.md):"]
    lines += [f"  {line}" for line in next_commands(result.repo_id, result.root)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return run_command("import-paper", ImportPaperConfig, import_paper, argv, summary)
