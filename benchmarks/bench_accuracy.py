"""Accuracy of the layer classifier and its ablations on simulated trials, at the scale 2 cores afford.

    .venv/bin/python benchmarks/bench_accuracy.py --data data/cloth_sim20_flow [data/paper_sim20_flow] \
        [--runs default,no_flow,...] [--steps 150] [--seeds 1] [--out benchmarks/results/accuracy_cloth]

Datasets come from ``densetact simulate`` + ``densetact prepare`` (see docs/classifier.md for the exact
commands). Training here is lerobot-train's loop without its process and logging overhead: the same policy
(``make_policy`` with the dataset's metadata, so the split, train-only stats and ``drop_n_last_frames`` are
adopted as in lerobot-train), the same optimizer presets, windows sampled like lerobot-train's sampler (a
random training episode, a start frame uniform in ``[0, len - drop_n_last_frames)``). Model selection uses
the *val* episodes (evaluated every ``--eval-every`` steps, first best kept); reported is that model's
accuracy on the *test* episodes, each classified from its window at frame 0 as ``densetact evaluate`` does.
Also reported: the static-grasp kNN baseline of ``densetact evaluate`` on the same split. The training
recipes are compared as runs: ``--runs default,paper_recipe``; the paper's recipe gets 4 times the steps
and evaluation interval, so that with its batch of 2 it sees as many windows as the default with 8.

Every run prints a row as it finishes and the tables are rewritten after each run, so an interrupted
benchmark keeps what it measured. Wall times are from a shared 2-core machine: compare within one table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot_densetact.data.labels import parse_task
from lerobot_densetact.data.reader import EpisodeReader
from lerobot_densetact.data.split import load_split
from lerobot_densetact.eval.baseline import fit_static_grasp_knn, static_grasp_features
from lerobot_densetact.eval.predict import window
from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig
from lerobot_densetact.policies.layer_classifier.optim import PeriodicResetAdamConfig

ROOT = Path(__file__).resolve().parents[1]

# The affordable window: the paper's 200 frames, every 8th (25 tokens). See docs/classifier.md.
WINDOW = {"n_frames": 25, "frame_stride": 8}


@dataclass
class Run:
    """One row: a model configuration and a recipe."""

    name: str
    description: str
    policy: dict = field(default_factory=dict)
    recipe: str = "fast"  # fast: the policy's AdamW preset, batch 8; paper: Adam 5e-5 + resets, batch 2
    batch_size: int = 8


RUNS = {
    r.name: r
    for r in [
        Run("default", "paper architecture: flow L+R, wrench, joints; CNN; transformer"),
        Run("flow_only", "flow L+R only", {"inputs": ["flow_left", "flow_right"]}),
        Run("flow_left", "left flow only", {"inputs": ["flow_left"]}),
        Run("no_flow", "wrench + joints only", {"inputs": ["wrench", "joints"]}),
        Run("with_angle", "default + left flow angle", {"inputs": ["flow_left", "flow_right", "flow_angle_left", "wrench", "joints"]}),
        Run("cnn_bn", "CNN* (batch norm, dropout)", {"flow_backbone": "cnn_bn"}),
        Run("naive_cnn", "no transformer (mean of per-frame features)", {"head": "none"}),
        Run("resnet18", "ResNet-18 backbone", {"flow_backbone": "resnet18"}),
        Run("paper_recipe", "default model, paper recipe (Adam 5e-5, resets, batch 2)", recipe="paper", batch_size=2),
    ]
}  # fmt: skip


class Data:
    """All episodes of a prepared dataset in memory, with labels and the split."""

    def __init__(self, root: Path):
        from lerobot.datasets import LeRobotDatasetMetadata

        self.root = root
        info = json.loads((root / "meta" / "info.json").read_text())
        self.meta = LeRobotDatasetMetadata(info.get("repo_id", f"local/{root.name}"), root=root)
        self.split = load_split(root)
        keys = [k for k in self.meta.features if k.startswith("observation.")]
        reader = EpisodeReader(root, keys)
        tasks = {
            int(i): t
            for i, t in zip(self.meta.episodes["episode_index"], self.meta.episodes["tasks"], strict=True)
        }
        self.tasks = {i: t[0] if isinstance(t, list) else t for i, t in tasks.items()}
        self.labels = {i: parse_task(t).layers for i, t in self.tasks.items()}
        self.names = list(self.meta.features["observation.state"]["names"])
        wanted = sorted(int(e) for part in ("train", "val", "test") for e in self.split[part])
        self.episodes = {
            e: reader.episode(e) for e in tqdm(wanted, desc=f"Loading {root.name}", unit="episode")
        }

    def batch(self, episodes: list[int], starts: list[int], cfg: LayerClassifierConfig) -> dict:
        chunk = [
            window(self.episodes[e], s, cfg.n_frames, cfg.frame_stride)
            for e, s in zip(episodes, starts, strict=True)
        ]
        out = {k: torch.cat([c[k] for c in chunk]) for k in chunk[0]}
        out["task"] = [self.tasks[e] for e in episodes]
        return out


def accuracy(policy, pre, data: Data, episodes: list[int]) -> tuple[float, list[int]]:
    cfg = policy.config
    policy.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, len(episodes), 8):
            eps = episodes[i : i + 8]
            preds += policy.predict_layers(pre(data.batch(eps, [0] * len(eps), cfg))).argmax(-1).tolist()
    policy.train()
    labels = [data.labels[e] for e in episodes]
    return float(np.mean([p == y for p, y in zip(preds, labels, strict=True)])), preds


def knn_baseline(data: Data, k: int = 5) -> float:
    """``densetact evaluate``'s static-grasp baseline on the same split."""

    def features(eps):
        return np.stack(
            [static_grasp_features(data.episodes[e]["observation.state"], data.names) for e in eps]
        )

    train, test = data.split["train"], data.split["test"]
    knn, _ = fit_static_grasp_knn(features(train), np.asarray([data.labels[e] for e in train]), k)
    return float(np.mean(knn.predict(features(test)) == [data.labels[e] for e in test]))


def train_one(data: Data, run: Run, seed: int, steps: int, eval_every: int) -> dict:
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = LayerClassifierConfig(device="cpu", **WINDOW, **run.policy, recipe=run.recipe)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=data.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=data.meta.stats)
    opt_cfg = (
        PeriodicResetAdamConfig(batch_size=run.batch_size)
        if run.recipe == "paper"
        else cfg.get_optimizer_preset()
    )
    optimizer = opt_cfg.build(policy.get_optim_params())
    train_eps = list(cfg.train_episodes)
    n_starts = {
        e: max(1, len(data.episodes[e]["observation.state"]) - cfg.drop_n_last_frames) for e in train_eps
    }
    rng = np.random.default_rng(seed)
    history, best, train_s = [], {"val_accuracy": -1.0}, 0.0
    policy.train()
    for step in tqdm(range(1, steps + 1), desc=f"{run.name} seed {seed}", unit="step", leave=False):
        t0 = time.perf_counter()
        eps = [int(e) for e in rng.choice(train_eps, size=run.batch_size)]
        starts = [int(rng.integers(n_starts[e])) for e in eps]
        loss, _ = policy.forward(pre(data.batch(eps, starts, cfg)))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm)
        optimizer.step()
        train_s += time.perf_counter() - t0
        if step % eval_every == 0 or step == steps:
            val_acc, _ = accuracy(policy, pre, data, data.split["val"])
            entry = {
                "step": step,
                "train_s": round(train_s, 1),
                "loss": round(loss.item(), 4),
                "val_accuracy": val_acc,
            }
            history.append(entry)
            if val_acc > best["val_accuracy"]:
                test_acc, preds = accuracy(policy, pre, data, data.split["test"])
                best = {**entry, "test_accuracy": test_acc, "test_predictions": preds}
    return {
        "run": run.name,
        "seed": seed,
        "recipe": run.recipe,
        "batch_size": run.batch_size,
        "steps": steps,
        "best_step": best["step"],
        "train_s_to_best": best["train_s"],
        "train_s": round(train_s, 1),
        "val_accuracy": best["val_accuracy"],
        "test_accuracy": best["test_accuracy"],
        "test_predictions": best["test_predictions"],
        "test_labels": [data.labels[e] for e in data.split["test"]],
        "history": history,
    }


def write_tables(results: dict, out: Path) -> str:
    lines = ["# Layer classifier on simulated trials", ""]
    for name, ds in results["datasets"].items():
        n = {k: len(ds["split"][k]) for k in ("train", "val", "test")}
        lines += [
            f"## {name}: {n.get('train')} train / {n.get('val')} val / {n.get('test')} test trials",
            "",
            f"Window {WINDOW['n_frames']} frames x stride {WINDOW['frame_stride']}. "
            f"Static-grasp kNN baseline (test): **{ds['knn_test_accuracy']:.3f}**. Chance: 0.25.",
            "",
            "| run | what | recipe, batch | steps | best-val step | train s to best | val acc | test acc |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in ds["runs"]:
            lines.append(
                f"| {r['run']} (seed {r['seed']}) | {RUNS[r['run']].description} | {r['recipe']}, {r['batch_size']} | "
                f"{r['steps']} | {r['best_step']} | {r['train_s_to_best']} | {r['val_accuracy']:.3f} | "
                f"**{r['test_accuracy']:.3f}** |"
            )
        lines.append("")
    text = "\n".join(lines)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(text)
    out.with_suffix(".json").write_text(json.dumps(results, indent=2))
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="prepared dataset roots")
    parser.add_argument("--runs", default="default", help=f"comma-separated, from {list(RUNS)}")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--paper-steps", type=int, default=None, help="steps for paper_recipe (default 4x)")
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "accuracy"))
    args = parser.parse_args()
    runs = [RUNS[name] for name in args.runs.split(",")]
    results = {"window": WINDOW, "torch_threads": torch.get_num_threads(), "datasets": {}}
    out = Path(args.out)
    for root in map(Path, args.data):
        data = Data(root)
        entry = {"root": str(root), "split": data.split, "knn_test_accuracy": knn_baseline(data), "runs": []}
        results["datasets"][root.name] = entry
        for run in runs:
            steps = args.steps if run.recipe == "fast" else (args.paper_steps or 4 * args.steps)
            for seed in range(args.seeds):
                row = train_one(
                    data, run, seed, steps, args.eval_every if run.recipe == "fast" else 4 * args.eval_every
                )
                entry["runs"].append(row)
                print(f"{root.name} {run.name} seed {seed}: val {row['val_accuracy']:.3f} test {row['test_accuracy']:.3f} "
                      f"(best step {row['best_step']}, {row['train_s_to_best']} s of {row['train_s']} s)", flush=True)  # fmt: skip
                write_tables(results, out)
    print(write_tables(results, out))


if __name__ == "__main__":
    sys.exit(main())
