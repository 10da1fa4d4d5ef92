"""The paper's training recipe against the default ("fast") recipe, on the same data and model.

    .venv/bin/python benchmarks/bench_recipes.py [--out benchmarks/results/recipes] [--quick]

Both recipes train the same small classifier (fewer CNN channels, ``n_frames`` 10) on the same fixture
dataset (tests/prepared_factory.py: synthetic, 8 trials per class, per-class 50/25/25 split). Model
selection uses the *val* episodes only: each run trains for its step budget, evaluating on val every few
steps, and keeps the first model with the best val accuracy; reported are that model's test accuracy, the
training wall time until it was reached, and the samples seen until then (a load-independent measure, since
the machine is shared). ``--target``: also report when val accuracy first reached it.

- paper: Adam lr 5e-5, optimizer state reset every 10 epochs (epoch = one pass over the training
  trials), gradient clip 1.0, batch 2 (``--policy.recipe=paper --batch_size=2`` in lerobot-train);
- fast: AdamW lr 1e-3, weight decay 1e-2, clip 1.0, batch 8 (``lerobot-train`` defaults of the policy
  with ``--batch_size=8``).

Windows are read once into memory (pyarrow), so the comparison measures optimisation, not data loading
(see bench_classifier.py for the loader). The numbers come from a 2-core shared CPU: compare ratios.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from prepared_factory import FixtureSpec, load_windows, make_prepared_dataset, take_rows  # noqa: E402

from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig  # noqa: E402
from lerobot_densetact.policies.layer_classifier.modeling_layer_classifier import labels_from_tasks  # noqa: E402
from lerobot_densetact.policies.layer_classifier.optim import PeriodicResetAdamConfig  # noqa: E402

RECIPES = {
    "paper": {"batch_size": 2, "max_steps": 400, "eval_every": 20},
    "fast": {"batch_size": 8, "max_steps": 100, "eval_every": 5},
}


def build(meta, seed):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = LayerClassifierConfig(
        device="cpu", n_frames=10, flow_channels=[8, 16, 16, 16], flow_hidden_dim=32, dim_feedforward=64
    )
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, policy, pre


def accuracy(policy, batch) -> float:
    policy.eval()
    acc = (policy.predict_layers(batch).argmax(-1) == labels_from_tasks(batch["task"])).float().mean().item()
    policy.train()
    return acc


def run(recipe: str, root: Path, meta, split, target: float, seed: int) -> dict:
    spec = RECIPES[recipe]
    cfg, policy, pre = build(meta, seed)
    starts = range(3)
    train = [pre(load_windows(root, cfg.n_frames, episodes=split["train"], start=s)) for s in starts]
    val = pre(load_windows(root, cfg.n_frames, episodes=split["val"]))
    test = pre(load_windows(root, cfg.n_frames, episodes=split["test"]))
    params = policy.get_optim_params()
    if recipe == "paper":
        opt_cfg = PeriodicResetAdamConfig(batch_size=spec["batch_size"])
        opt = opt_cfg.build(params)
        clip = opt_cfg.grad_clip_norm
    else:
        opt_cfg = cfg.get_optimizer_preset()
        opt = opt_cfg.build(params)
        clip = opt_cfg.grad_clip_norm
    n_train = len(split["train"])
    g = torch.Generator().manual_seed(seed)
    policy.train()
    t0 = time.perf_counter()
    train_time = 0.0
    history = []
    reached = None
    best = {"val_accuracy": -1.0}
    for step in range(1, spec["max_steps"] + 1):
        ts = time.perf_counter()
        b = train[int(torch.randint(len(train), (1,), generator=g))]
        idx = torch.randperm(n_train, generator=g)[: spec["batch_size"]]
        batch = take_rows(b, idx)
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        opt.step()
        train_time += time.perf_counter() - ts
        if step % spec["eval_every"] == 0:
            val_acc = accuracy(policy, val)
            entry = {
                "step": step,
                "train_s": round(train_time, 2),
                "loss": round(loss.item(), 4),
                "val_accuracy": val_acc,
            }
            history.append(entry)
            if val_acc >= target and reached is None:
                reached = entry
            if val_acc > best["val_accuracy"]:
                best = {
                    **entry,
                    "test_accuracy": accuracy(policy, test),
                    "samples": step * spec["batch_size"],
                }
    return {
        "recipe": recipe,
        "batch_size": spec["batch_size"],
        "optimizer": opt_cfg.type,
        "lr": opt_cfg.lr,
        "budget_steps": spec["max_steps"],
        "best_step": best.get("step"),
        "train_wall_s": best.get("train_s"),  # until the selected (best-val) model
        "samples": best.get("samples"),
        "val_accuracy": best["val_accuracy"],
        "test_accuracy": best.get("test_accuracy"),
        "target_reached_at": reached,
        "budget_wall_s": round(train_time, 2),
        "total_wall_s": round(time.perf_counter() - t0, 2),
        "history": history,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "recipes"))
    parser.add_argument("--data", default="/tmp/bench_recipes_data")
    parser.add_argument("--target", type=float, default=0.75)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="smaller step budgets (a smoke run)")
    args = parser.parse_args()
    if args.quick:
        RECIPES["paper"]["max_steps"] = 60
        RECIPES["fast"]["max_steps"] = 20
    from lerobot.datasets import LeRobotDatasetMetadata

    root = Path(args.data)
    if not (root / "meta" / "split.json").is_file():
        spec = FixtureSpec(
            episodes_per_class=8, frames=12, close_frames=3, open_frames=1, seed=5, separation=2.0
        )
        make_prepared_dataset(root, spec, repo_id="local/bench_recipes")
    meta = LeRobotDatasetMetadata("local/bench_recipes", root=root)
    split = json.loads((root / "meta" / "split.json").read_text())
    runs = [
        run(r, root, meta, split, args.target, seed) for seed in range(args.seeds) for r in ("paper", "fast")
    ]
    summary = {}
    for r in ("paper", "fast"):
        rs = [x for x in runs if x["recipe"] == r]
        summary[r] = {
            "train_wall_s": sum(x["train_wall_s"] for x in rs) / len(rs),
            "test_accuracy": sum(x["test_accuracy"] for x in rs) / len(rs),
            "samples": sum(x["samples"] for x in rs) / len(rs),
        }
    summary["wall_time_ratio_paper_over_fast"] = round(
        summary["paper"]["train_wall_s"] / max(summary["fast"]["train_wall_s"], 1e-9), 2
    )
    summary["sample_ratio_paper_over_fast"] = round(
        summary["paper"]["samples"] / max(summary["fast"]["samples"], 1), 2
    )
    result = {
        "target_val_accuracy": args.target,
        "n_train": len(split["train"]),
        "n_val": len(split["val"]),
        "n_test": len(split["test"]),
        "summary": summary,
        "runs": runs,
        "torch_threads": torch.get_num_threads(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    lines = [
        "# Training recipes: paper vs fast",
        "",
        f"Target val accuracy {args.target}; {len(split['train'])} "
        f"train / {len(split['val'])} val / {len(split['test'])} test episodes (synthetic fixture).",
        "",
        "| recipe | batch | optimizer | lr | best-val step (budget) | samples | train wall s | val acc | test acc |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for x in runs:
        lines.append(
            f"| {x['recipe']} | {x['batch_size']} | {x['optimizer']} | {x['lr']} | {x['best_step']} "
            f"({x['budget_steps']}) | {x['samples']} | {x['train_wall_s']} | {x['val_accuracy']:.3f} | "
            f"{x['test_accuracy']:.3f} |"
        )
    lines += [
        "",
        f"Wall-time ratio paper / fast (until the selected model): **{summary['wall_time_ratio_paper_over_fast']}**;"
        f" samples ratio {summary['sample_ratio_paper_over_fast']}.",
        "",
    ]
    out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
