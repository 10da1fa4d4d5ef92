"""`densetact demo`: the whole pipeline on the built-in simulator, as a user would run it by hand.

1. `densetact simulate`: a cloth dataset of every class through the real robot stack (lockstep).
2. `densetact prepare`: tactile optical flow and the per-class 70/15/15 split.
3. `lerobot-train --policy.type=layer_classifier`: the stock LeRobot trainer, as a subprocess, on the
   train episodes only; without the wrench (`--policy.inputs=[flow_left,flow_right,joints]`), so that the
   model also runs under `lerobot-rollout`, which gives a policy no wrench (the README's ways 2 and 3).
4. `densetact evaluate`: accuracy on the held-out test episodes, confusion matrix, t-SNE, kNN baseline.

Each step runs as its own process, the command a user would type, printed above it, so each step can be
rerun or changed by hand. Everything lands in ``--output_dir`` (``outputs/demo``).
"""

import json
import logging
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_densetact.cli.command import Terminated, run_command
from lerobot_densetact.cli.options import tracking_off_flag
from lerobot_densetact.constants import VIDEO_BACKEND
from lerobot_densetact.errors import DenseTactError

MARKER = ".densetact_demo"


@dataclass
class DemoDatasetConfig:
    """The simulated recording's settings, as ``densetact simulate`` takes them (``--dataset.video``)."""

    # Encode the tactile frames as AV1 video; false (the demo's default): raw frames, lossless and, on 2
    # cores, a minute faster to write and read back. (The video path is what `lerobot-record` takes; tests
    # and benchmarks/bench_flow.py cover it.)
    video: bool = False


@dataclass
class DemoTrainConfig:
    """``lerobot-train``'s own flags that the demo passes on: ``--train.steps`` is ``lerobot-train
    --steps``. The step count is where the default recipe's validation accuracy had levelled off on the
    simulated cloth trials (benchmarks/results/accuracy_cloth40s.md).
    """

    # Training steps (lerobot-train --steps); the checkpoint is saved after the last.
    steps: int = 100
    # Windows a training batch holds (lerobot-train --batch_size).
    batch_size: int = 8
    # Data loader processes (lerobot-train --num_workers).
    num_workers: int = 1


@dataclass
class DemoPolicyConfig:
    """The classifier's settings, passed to ``lerobot-train`` as the same ``--policy.*`` flags."""

    # Frames a window holds: with --policy.frame_stride=8, 25 frames span the paper's 200 frames (20 s) at
    # an eighth of its per-frame cost.
    n_frames: int = 25
    # Frames between two frames of a window.
    frame_stride: int = 8
    # The classifier's inputs. No wrench: lerobot-rollout gives a policy the cameras and the joints' .pos
    # only, so a model that reads the wrench serves only your own loop (the README's way 1). What leaving it
    # out costs: benchmarks/results/accuracy_table1.md, row no_wrench, against the default model.
    inputs: list[str] = field(default_factory=lambda: ["flow_left", "flow_right", "joints"])


@dataclass
class DemoConfig:
    """Each step's settings under the names that step takes them: simulate's (``--material``,
    ``--dataset.video``, ``--num_workers``, ...), prepare's ``--flow_method``, lerobot-train's
    ``--policy.*``, and lerobot-train's own flags as ``--train.*``."""

    # The demo's folder: its datasets, the training run, the evaluation and demo.json.
    output_dir: Path = Path("outputs/demo")
    # Replace the previous demo in --output_dir (a folder the demo did not make is never deleted).
    overwrite: bool = False
    # The simulated material: cloth or paper.
    material: str = "cloth"
    # Simulated trials a class: with 10, the per-class 70/15/15 split holds 2 a class out for test (8
    # trials).
    episodes_per_class: int = 10
    # Seed of the simulated session (densetact simulate --seed).
    seed: int = 0
    # Tactile image width (px) of the simulated sensors (flow is expressed at 1024x768 whatever this is); at
    # 128x96 a trial records in about half the time it takes at 256x192. The accuracy figures of
    # docs/classifier.md were measured on trials of this size.
    width: int = 128
    # Tactile image height (px).
    height: int = 96
    # Processes simulating the trials and computing their flow (default: one per CPU core).
    num_workers: int | None = None
    # Optical-flow method (densetact prepare --flow_method). The default is the fastest whose accuracy lies
    # within the faithful method's interval on the same simulated trials
    # (benchmarks/results/accuracy_flow.md): the real-time choice.
    flow_method: str = "dis_ultrafast"
    # The simulated recording.
    dataset: DemoDatasetConfig = field(default_factory=DemoDatasetConfig)
    # The classifier.
    policy: DemoPolicyConfig = field(default_factory=DemoPolicyConfig)
    # lerobot-train's steps, batch size and data loader processes.
    train: DemoTrainConfig = field(default_factory=DemoTrainConfig)
    # Show progress bars.
    progress: bool = True

    def __post_init__(self) -> None:
        """Every argument is checked here, before minutes of simulation and before anything is deleted."""
        from lerobot_densetact.constants import CLASSIFIER_INPUTS
        from lerobot_densetact.data.split import split_counts
        from lerobot_densetact.sim import MATERIALS
        from lerobot_densetact.tactile.flow import FLOW_METHODS

        if self.material not in MATERIALS:
            raise DenseTactError(
                f"Unknown --material={self.material!r}; the simulator has {sorted(MATERIALS)}."
            )
        if self.flow_method not in FLOW_METHODS:
            raise DenseTactError(
                f"Unknown --flow_method={self.flow_method!r}; choose one of {list(FLOW_METHODS)}."
            )
        unknown = [name for name in self.policy.inputs if name not in CLASSIFIER_INPUTS]
        if unknown or not self.policy.inputs:
            raise DenseTactError(
                f"Unknown or empty --policy.inputs {unknown or self.policy.inputs}: choose from {list(CLASSIFIER_INPUTS)}."
            )
        _, n_val, n_test = split_counts(self.episodes_per_class)
        if not (n_val and n_test):
            raise DenseTactError(
                f"--episodes_per_class={self.episodes_per_class} leaves no validation or test trial per class "
                f"(the split holds out 15% + 15% of each class): use at least 3, better 10."
            )
        counts = {
            "--train.steps": self.train.steps,
            "--train.batch_size": self.train.batch_size,
            "--policy.n_frames": self.policy.n_frames,
            "--policy.frame_stride": self.policy.frame_stride,
            "--width": self.width,
            "--height": self.height,
            "--num_workers": self.num_workers,
        }
        for flag, value in counts.items():
            if value is not None and value < 1:
                raise DenseTactError(f"{flag} must be at least 1, got {value}.")


def simulate_command(cfg: DemoConfig, repo_id: str, root: Path) -> list[str]:
    """The demo's ``densetact simulate``: every class of ``cfg.material``, recorded into ``root``."""
    return [
        "densetact", "simulate", f"--material={cfg.material}", f"--episodes_per_class={cfg.episodes_per_class}",
        f"--seed={cfg.seed}", f"--width={cfg.width}", f"--height={cfg.height}",
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
        f"--dataset.video={str(cfg.dataset.video).lower()}", *_shared_flags(cfg),
    ]  # fmt: skip


def prepare_command(
    cfg: DemoConfig, repo_id: str, root: Path, output_repo_id: str, output_root: Path
) -> list[str]:
    """The demo's ``densetact prepare``: flow of ``cfg.flow_method`` and the split, written to ``output_root``."""
    return [
        "densetact", "prepare", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
        f"--output.repo_id={output_repo_id}", f"--output.root={output_root}", f"--flow_method={cfg.flow_method}",
        *_shared_flags(cfg),
    ]  # fmt: skip


def train_command(
    cfg: DemoConfig, repo_id: str, root: Path, train_episodes: list[int], output_dir: Path
) -> list[str]:
    """The demo's ``lerobot-train`` command: the classifier of ``cfg.policy`` on the train episodes."""
    return [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=layer_classifier",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--dataset.episodes={json.dumps(train_episodes)}",
        "--policy.device=cpu",
        f"--dataset.video_backend={VIDEO_BACKEND}",
        f"--policy.inputs=[{','.join(cfg.policy.inputs)}]",
        f"--policy.n_frames={cfg.policy.n_frames}",
        f"--policy.frame_stride={cfg.policy.frame_stride}",
        f"--steps={cfg.train.steps}",
        f"--batch_size={cfg.train.batch_size}",
        f"--num_workers={cfg.train.num_workers}",
        f"--save_freq={cfg.train.steps}",
        f"--log_freq={max(1, cfg.train.steps // 20)}",
        tracking_off_flag(),
        f"--output_dir={output_dir}",
    ]


def evaluate_command(cfg: DemoConfig, model: Path, repo_id: str, root: Path, output_dir: Path) -> list[str]:
    """The demo's ``densetact evaluate``: ``model`` on the test split of the prepared dataset."""
    return [
        "densetact", "evaluate", f"--policy.path={model}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
        f"--output_dir={output_dir}", *([] if cfg.progress else ["--progress=false"]),
    ]  # fmt: skip


def _shared_flags(cfg: DemoConfig) -> list[str]:
    """The flags simulate and prepare both take, given only where the demo's differ from their defaults."""
    flags = [f"--num_workers={cfg.num_workers}"] if cfg.num_workers is not None else []
    return flags + ([] if cfg.progress else ["--progress=false"])


def serves(model: Path) -> str:
    """Which of the README's ways ("Use it from your policy") the trained model serves, and why."""
    from lerobot_densetact.processor.rollout_inputs import check_rollout_inputs, read_detector_config

    config = read_detector_config(model)
    try:
        check_rollout_inputs(config)
    except DenseTactError:
        return (
            f"inputs {', '.join(config.inputs)}: your own loop only (the README's way 1); it reads the wrench, "
            "which lerobot-rollout does not give a policy (ways 2 and 3)"
        )
    return (
        f"inputs {', '.join(config.inputs)}, no wrench: all three of the README's ways, lerobot-rollout "
        "included (DET=this folder)"
    )


def run_step(step: str, command: list[str]) -> float:
    """Print ``command`` under its step's title and run it as its own process, as a user types it; the
    seconds it took.

    A ``densetact`` command runs as ``python -m lerobot_densetact.cli.main`` of this very interpreter, so it
    needs no ``densetact`` script on the PATH. A terminal's Ctrl-C reaches the step as it reaches any
    command in the foreground, so the step stops as it does by hand (simulate merges its finished trials,
    prepare keeps the episodes it wrote) and the demo waits for it; a SIGTERM, sent to the demo alone, is
    passed on to the step. Either way the demo then stops as its own Ctrl-C or SIGTERM does. A step that
    fails stops the demo with its title, its exit status and its command, and nothing it wrote is removed.
    """
    print(f"\n=== {step}", flush=True)
    print("$ " + shlex.join(command), flush=True)
    argv = (
        [sys.executable, "-m", "lerobot_densetact.cli.main", *command[1:]]
        if command[0] == "densetact"
        else command
    )
    start = time.perf_counter()
    process = subprocess.Popen(argv)
    try:
        status = process.wait()
    except KeyboardInterrupt as interrupt:
        if isinstance(interrupt, Terminated):
            process.terminate()
        process.wait()
        raise
    if status != 0:
        raise DenseTactError(
            f"step {step} stopped with exit status {status}; what it and the steps before it wrote is kept. "
            f"Its command: {shlex.join(command)}"
        )
    return time.perf_counter() - start


def demo(cfg: DemoConfig) -> dict:
    from lerobot_densetact.data.split import load_split

    out = cfg.output_dir.resolve()
    if out.exists():
        if not (out / MARKER).exists():
            raise DenseTactError(
                f"{out} exists and was not made by `densetact demo`; choose another --output_dir."
            )
        if not cfg.overwrite:
            raise DenseTactError(
                f"{out} holds a previous demo (its model and datasets). Pass --overwrite=true to replace it, or "
                f"choose another --output_dir."
            )
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).touch()
    timings = {}
    name = f"{cfg.material}_sim"
    raw_root, flow_root = out / "data" / name, out / "data" / f"{name}_flow"
    train_dir, eval_dir = out / "train", out / "evaluate"
    model = train_dir / "checkpoints" / "last" / "pretrained_model"

    timings["simulate_s"] = run_step("1/4 simulate", simulate_command(cfg, f"local/{name}", raw_root))
    timings["prepare_s"] = run_step(
        "2/4 prepare", prepare_command(cfg, f"local/{name}", raw_root, f"local/{name}_flow", flow_root)
    )
    train = train_command(
        cfg, f"local/{name}_flow", flow_root, sorted(load_split(flow_root)["train"]), train_dir
    )
    timings["train_s"] = run_step("3/4 train", train)
    timings["evaluate_s"] = run_step(
        "4/4 evaluate", evaluate_command(cfg, model, f"local/{name}_flow", flow_root, eval_dir)
    )
    results = json.loads((eval_dir / "results.json").read_text())
    summary = {
        "results": results,
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "model": str(model),
        "model_serves": serves(model),
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2, default=str))
    print(_table(results, timings, model, eval_dir, summary["model_serves"]))
    return summary


def _table(results: dict, timings: dict, model: Path, eval_dir: Path, model_serves: str) -> str:
    def pct(value) -> str:
        return "  n/a" if value is None else f"{100 * value:5.1f}%"

    def interval(scores: dict) -> str:
        if "accuracy_interval" not in scores:
            return ""
        lo, hi = scores["accuracy_interval"]
        return f"[{100 * lo:.0f}, {100 * hi:.0f}]"

    def pair(scores: dict, key: str) -> str:
        p = scores.get("pair_accuracy", {}).get(key)
        if not p or not p["n"]:
            return "  n/a"
        return f"{p['correct']:g}/{p['n']} {pct(p['accuracy']).strip()}"

    baseline = results.get("baseline", {})
    rows = [
        ("", "layer classifier", "static-grasp kNN"),
        ("test accuracy", pct(results["accuracy"]), pct(baseline.get("accuracy"))),
        ("  95% interval", interval(results), interval(baseline)),
    ]
    for key in results.get("pair_accuracy", {}):
        a, b = key.split("v")
        rows.append((f"  {a} vs {b} layers", pair(results, key), pair(baseline, key)))
    for k in sorted(results["per_class_accuracy"], key=int):
        rows.append(
            (
                f"  {k} layer{'' if k == '1' else 's'}",
                pct(results["per_class_accuracy"][k]),
                pct(baseline.get("per_class_accuracy", {}).get(k)),
            )
        )
    lines = ["", "=== results"]
    lines += [f"{a:<16}{b:>18}{c:>20}" for a, b, c in rows]
    lines.append(
        f"test episodes: {results['n_episodes']} ({results['n_correct']} right); chance is 25% (50% for a pair). "
        "A pair row: the trials of those two counts, each right when the true one is the likelier of the two."
    )
    lines.append("time: " + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in timings.items()))
    lines.append(f"model:   {model}")
    lines.append(f"         {model_serves}")
    lines.append(f"figures: {eval_dir} ({', '.join(results.get('figures', {}).values())})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return run_command("demo", DemoConfig, demo, argv, log_level=logging.WARNING)
