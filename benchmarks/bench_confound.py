"""The confound probe: does a classifier trained on trials recorded class by class learn the recording?

The paper recorded each class in its own block of trials. Whatever drifts during a session (the gel warming,
the LEDs dimming, the wrench estimate's offsets, the humidity) then changes with the label, and a model can
score by telling early trials from late ones. Two recordings of the same classes tell:

- ``blocked``: the classes one after the other (0 layers first), the way the paper and most people record;
- ``interleaved``: the classes taking turns, so the drift is spread over every class alike.

Rows, each over ``--split-seeds`` split seeds, all tested on trials of the *interleaved* recording except
the first:

- ``blocked -> blocked``: train and test on the blocked recording: what a user who recorded class by class
  reports to themselves;
- ``blocked -> interleaved``: the same training trials, tested on the interleaved recording's test trials;
- ``interleaved -> interleaved``: train and test on the interleaved recording.

For each: the model (``--runs``), the static-grasp kNN and the pre-contact probe (``densetact evaluate``'s
``confound_probe``: the kNN on what the trial records before the fingertips touch anything, which cannot know
the stack). A model that has learned the stack scores the same on both recordings; one that has learned
the drift loses accuracy on the interleaved one, and the probe beats chance on the blocked one.

Simulated, the two recordings are made by ``densetact simulate --order=blocked|interleaved --drift=...
--sessions=...`` (the drift: ``sim.materials.SessionDrift``; the sessions: ``sim.materials.RecordingSession``)
with different seeds, so no trial is in both, then prepared:

    .venv/bin/python benchmarks/bench_confound.py --simulate data/confound --episodes-per-class 30 \\
        [--drift 1.0] [--sessions 0] [--runs default] [--split-seeds 3] [--out benchmarks/results/accuracy_confound]

With real data, the check needs no second gripper: record a few trials of each class interleaved (a
``lerobot-record`` session whose ``--dataset.single_task`` changes every episode), prepare both, and run

    .venv/bin/python benchmarks/bench_confound.py --blocked data/mine_flow --interleaved data/mine_mixed_flow

or, with one recording only, ``--blocked data/mine`` (``--state-only``: a recorded dataset will do) for the
pre-contact probe alone. ``densetact evaluate`` runs the same probe on every evaluation and warns when it
beats chance.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bench_accuracy import RUNS, WINDOW, Data, knn_baseline, runs_named, train_one
from common import RESULTS, interval, provenance, save, summary, written_by
from sim_datasets import densetact

ROWS = ("blocked -> blocked", "blocked -> interleaved", "interleaved -> interleaved")


def record(root: Path, order: str, seed: int, args) -> Path:
    """Record and prepare one simulated session at ``root/<order>``; return the prepared root."""
    raw, prepared = root / order, root / f"{order}_flow"
    if (prepared / "meta" / "split.json").is_file():
        return prepared
    if args.state_only and (raw / "meta" / "info.json").is_file():
        return raw
    densetact(
        "simulate",
        f"--material={args.material}",
        f"--episodes_per_class={args.episodes_per_class}",
        f"--seed={seed}",
        f"--order={order}",
        f"--drift={args.drift}",
        f"--sessions={args.sessions}",
        f"--width={args.width}",
        f"--height={args.height}",
        f"--dataset.repo_id=local/confound_{order}",
        f"--dataset.root={raw}",
        "--dataset.video=false",
        "--resume=true",  # a recording made before (without --state-only, say) is kept, not recorded again
        *([f"--num_workers={args.workers}"] if args.workers else []),
    )
    if args.state_only:  # the kNNs read the recording itself
        return raw
    densetact(
        "prepare",
        f"--dataset.repo_id=local/confound_{order}",
        f"--dataset.root={raw}",
        "--flow_method=farneback_quarter",
        "--overwrite=true",
        *([f"--num_workers={args.workers}"] if args.workers else []),
    )
    return prepared


def cross_split(train_split: dict, test_split: dict) -> dict:
    """Train and val episodes of one recording, test episodes of the other."""
    return {**train_split, "test": list(test_split["test"])}


def write_table(results: dict, out: Path) -> str:
    lines = [
        "# Confound probe: blocked against interleaved recording",
        "",
        *written_by(results["commands"]),
        "",
    ]
    lines += [
        f"Recordings: {results['recordings']}. Window {WINDOW['n_frames']} x {WINDOW['frame_stride']}; "
        "test accuracy pooled over the split seeds, 95% Wilson; chance 0.25. The pre-contact probe is a kNN "
        "on the trial's first 5 frames (the gripper idling open): above chance, it has learned the recording, "
        "not the stack.",
        "",
        "| train -> test | what | seeds | test acc [95%] | 0 vs 1 | 1 vs 2 | 2 vs 3 |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in ROWS:
        entry = results["rows"].get(row)
        if not entry:
            continue
        for what, rows in entry.items():
            if not rows:
                continue
            s = summary(rows)
            pairs = " | ".join(interval(*s["pairs"][p]) for p in ("0v1", "1v2", "2v3"))
            lines.append(f"| {row} | {what} | {len(rows)} | **{interval(s['correct'], s['n'])}** | {pairs} |")
    lines.append("")
    return save(out, "\n".join(lines), results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--simulate", type=Path, help="record both sessions here (simulated)")
    parser.add_argument("--blocked", type=Path, help="a dataset recorded class by class")
    parser.add_argument("--interleaved", type=Path, help="a dataset of the same classes, interleaved")
    parser.add_argument("--material", default="cloth")
    parser.add_argument("--episodes-per-class", type=int, default=30)
    parser.add_argument("--drift", type=float, default=1.0, help="multiple of the nominal session drift")
    parser.add_argument(
        "--sessions",
        type=int,
        default=0,
        help="recording sessions each recording is cut into (densetact simulate --sessions; 0: none)",
    )
    parser.add_argument("--seed", type=int, default=21, help="the blocked session's; the interleaved: +1")
    parser.add_argument("--workers", type=int, default=None, help="processes for simulate and prepare")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--runs", default="default", help=f"comma-separated, from {list(RUNS)}; '' for none")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--split-seeds", type=int, default=3)
    parser.add_argument("--first-split-seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--state-only", action="store_true", help="read only observation.state: kNNs only")
    parser.add_argument("--out", default=str(RESULTS / "accuracy_confound"))
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    runs = runs_named(parser, args.runs, args.state_only)
    if args.simulate:
        blocked = record(args.simulate, "blocked", args.seed, args)
        interleaved = record(args.simulate, "interleaved", args.seed + 1, args)
    elif args.blocked:
        blocked, interleaved = args.blocked, args.interleaved
    else:
        parser.error("give --simulate <folder>, or --blocked <dataset> [--interleaved <dataset>]")

    def where(dataset: Path) -> str:
        """The dataset's folder under the data root, which holds the --simulate folder or the dataset."""
        return f"{args.simulate.name}/{dataset.name}" if args.simulate else dataset.name

    results = {
        "commands": [provenance()],
        "recordings": {
            "blocked": where(blocked),
            "interleaved": where(interleaved) if interleaved else None,
        },
        "drift": args.drift if args.simulate else None,
        "sessions": args.sessions if args.simulate else None,
        "window": WINDOW,
        "rows": {},
    }
    out = Path(args.out)
    data_b = Data(blocked, state_only=args.state_only)
    data_i = Data(interleaved, state_only=args.state_only) if interleaved else None
    seeds = range(args.first_split_seed, args.first_split_seed + args.split_seeds)
    # (row, training recording, the recording tested when it is the other one); each row's split per seed:
    # the training recording's train and val episodes, the test episodes of the recording tested.
    plans = [(ROWS[0], data_b, None)]
    if data_i is not None:
        plans += [(ROWS[1], data_b, data_i), (ROWS[2], data_i, None)]
    splits = {
        (row, seed): cross_split(train.resplit(seed), other.resplit(seed)) if other else train.resplit(seed)
        for row, train, other in plans
        for seed in seeds
    }
    for row, train, other in plans:
        entry = results["rows"].setdefault(row, {"static-grasp kNN": [], "pre-contact probe (kNN)": []})
        for seed in seeds:
            split = splits[(row, seed)]
            entry["static-grasp kNN"].append(
                {**knn_baseline(train, split, test_data=other), "split_seed": seed}
            )
            entry["pre-contact probe (kNN)"].append(
                {**knn_baseline(train, split, test_data=other, features="pre_contact"), "split_seed": seed}
            )
        write_table(results, out)
    for run in runs:
        for row, train, other in plans:
            rows = results["rows"][row].setdefault(run.description, [])
            for seed in seeds:
                t0 = time.perf_counter()
                r = train_one(train, run, seed, splits[(row, seed)], args.steps, args.eval_every, [],
                              test_data=other)  # fmt: skip
                r["wall_s"] = round(time.perf_counter() - t0, 1)
                rows.append(r)
                print(f"{row} {run.name} split seed {seed}: val {r['val_accuracy']:.3f} test {r['test_accuracy']:.3f}", flush=True)  # fmt: skip
                write_table(results, out)
    print(write_table(results, out))
    probe = results["rows"][ROWS[0]]["pre-contact probe (kNN)"]
    s = summary(probe)
    lo = s["wilson95"][0]
    verdict = "above chance: the recording order is a confound" if lo > 0.25 else "not above chance"
    print(f"\nPre-contact probe on {blocked}: {interval(s['correct'], s['n'])}, {verdict}.")
    if data_i is None:
        print(
            "To measure what it costs, record a few trials of each class interleaved into a second dataset "
            "and run again with --interleaved <that dataset>."
        )


if __name__ == "__main__":
    sys.exit(main())
