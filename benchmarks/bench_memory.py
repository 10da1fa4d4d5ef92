"""Peak memory of `densetact prepare` as the recording grows: the writer's bounded hand-over against
``Executor.map``'s.

    .venv/bin/python benchmarks/bench_memory.py --recording outputs/demo/data/cloth_sim [--copies 1 4]

``--recording`` is a recording as `densetact demo` leaves it (40 trials); ``--copies k`` merges k copies of
it with LeRobot's ``aggregate_datasets`` into a 40k-trial recording, so that 160 trials cost a merge instead
of 20 more minutes of simulation (prepare's memory depends on the number of episodes and their length, not
on their values). Each prepare runs as its own process, the way a user types it, with the demo's flow
method; its memory is sampled every 0.1 s with psutil: the main process's RSS, and the sum over it and its
flow workers. ``Executor.map`` (the baseline) runs in the same run, with ``data.prepare.bounded_map``
replaced by it: it submits every episode at once, so flows the workers finish faster than the main process
writes them would wait in it (on 2 cores they did not: docs/results.md#memory-of-densetact-prepare).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from common import RESULTS, machine, portable, provenance, run_sampled, save, written_by

from lerobot_densetact.cli.demo import DemoConfig

PREPARE = """
import sys
import lerobot_densetact.data.prepare as prepare
if sys.argv[1] == "Executor.map":
    prepare.bounded_map = lambda pool, fn, items, ahead: pool.map(fn, items)
from lerobot_densetact.cli.main import main
sys.exit(main(sys.argv[2:]))
"""
HAND_OVERS = ("bounded_map", "Executor.map")


def merged(recording: Path, copies: int, into: Path) -> Path:
    """``copies`` copies of ``recording`` as one recording under ``into``."""
    if copies == 1:
        return recording
    from lerobot.datasets.aggregate import aggregate_datasets

    root = into / f"x{copies}"
    aggregate_datasets(
        [f"bench/copy{i}" for i in range(copies)], "bench/merged", roots=[recording] * copies, aggr_root=root
    )
    return root


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=Path, required=True, help="a recording `densetact demo` made")
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--num_workers", type=int, default=2)
    parser.add_argument("--flow_method", default=DemoConfig.flow_method)
    args = parser.parse_args()
    if not (args.recording / "meta" / "info.json").is_file():
        sys.exit(f"{args.recording} holds no recording (no meta/info.json): run `densetact demo` first.")

    from lerobot.datasets import LeRobotDatasetMetadata

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for copies in args.copies:
            source = merged(args.recording.resolve(), copies, Path(tmp))
            meta = LeRobotDatasetMetadata("bench/merged", root=source)
            for hand_over in HAND_OVERS:
                out = Path(tmp) / f"flow_{copies}_{hand_over}"
                command = [
                    sys.executable, "-c", PREPARE, hand_over, "prepare", "--dataset.repo_id=bench/merged",
                    f"--dataset.root={source}", "--output.repo_id=bench/merged_flow", f"--output.root={out}",
                    f"--flow_method={args.flow_method}", f"--num_workers={args.num_workers}", "--progress=false",
                ]  # fmt: skip
                row = {"trials": meta.total_episodes, "frames": meta.total_frames, "hand_over": hand_over}
                row |= run_sampled(command)
                print(row, flush=True)
                rows.append(row)

    results = {
        "commands": [provenance()],
        "machine": machine(),
        "args": {**vars(args), "recording": portable(str(args.recording))},
        "rows": rows,
    }
    lines = [
        *written_by(results["commands"]),
        "",
        f"Peak RSS of `densetact prepare` ({machine()}, --flow_method={args.flow_method}, "
        f"--num_workers={args.num_workers}), sampled every 0.1 s: the main process (which writes the "
        "dataset) and the sum over it and its flow workers.",
        "",
        "| trials | frames | hand-over | seconds | main process MB | with its workers MB |",
        "| --- | --- | --- | --- | --- | --- |",
        *(
            f"| {r['trials']} | {r['frames']} | {r['hand_over']} | {r['seconds']:.0f} | {r['own_mb']:.0f} | "
            f"{r['tree_mb']:.0f} |"
            for r in rows
        ),
    ]
    print(save(RESULTS / "memory", "\n".join(lines) + "\n", results))


if __name__ == "__main__":
    main()
