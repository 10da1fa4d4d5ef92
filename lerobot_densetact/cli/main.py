"""`densetact`: the project's command. Each subcommand takes LeRobot-style ``--a.b=value`` flags."""

import importlib
import sys

from lerobot_densetact.cli.allocator import keep_freed_blocks
from lerobot_densetact.errors import DenseTactError

COMMANDS = {
    "demo": "simulate, prepare, train and evaluate on the built-in simulator (the main job)",
    "simulate": "record a labelled LeRobotDataset of simulated trials, every class",
    "prepare": "compute tactile optical flow and the train/val/test split: a training-ready dataset",
    "import-paper": "the paper's published trials (Zenodo NPZ release) as a training-ready dataset",
    "evaluate": "test accuracy, confusion matrix and t-SNE of a trained layer classifier",
    "add-layers": "a copy of a recorded dataset with the layer probabilities, for a downstream policy",
    "calibrate-change": "the change detector's thresholds from your own recorded trials without a change",
    "calibrate-wrench": "fit the tactile image-to-wrench estimator on frames paired with reference wrenches",
    "policy-server-config": "the deployment file that serves the layer gate with lerobot-policy-server",
    "find-cameras": "list the cameras, mark the DenseTacts, save a frame of each, print the gripper's flags",
}

# lerobot-train needs the dataset's repo id as well as its folder; these are `densetact prepare`'s output
# for a recording `me/cloth` at `data/cloth`. tests/test_lerobot_commands.py runs this very command.
TRAIN_HINT = "lerobot-train --policy.type=layer_classifier --dataset.repo_id=me/cloth_flow --dataset.root=data/cloth_flow"


def usage() -> str:
    lines = ["usage: densetact <command> [--flag=value ...]   (densetact <command> --help for its flags)", ""]
    width = max(map(len, COMMANDS))  # the longest name sets the column, so every description lines up
    lines += [f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()]
    lines += [
        "",
        "Training is stock LeRobot, on the dataset that `densetact prepare` wrote:",
        f"  {TRAIN_HINT}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"densetact: unknown command {command!r}.\n\n{usage()}", file=sys.stderr)
        raise SystemExit(2)
    try:
        keep_freed_blocks()  # before the command allocates, and inherited by the processes it starts
    except DenseTactError as err:
        print(f"densetact {command}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return importlib.import_module(f"lerobot_densetact.cli.{command.replace('-', '_')}").main(rest)


if __name__ == "__main__":
    sys.exit(main())
