"""`densetact demo`'s time and peak memory, step by step, with the allocator settings on and off.

    .venv/bin/python benchmarks/bench_demo.py [--rounds 1] [--work_dir /tmp/bench_demo]

Each run is the README's command, ``densetact demo``, in its own output folder; "off" runs it with
``DENSETACT_MALLOC_TUNING=0`` (glibc's own settings; see ``lerobot_densetact/cli/allocator.py``). A round runs
both, in alternating order from round to round (on, off; then off, on), so that a drift of the machine's load
falls on both. The table gives each run's wall time, the demo's own step times (``demo.json``) and the peak
RSS, sampled every 0.1 s, of the largest process and of the whole process tree; the runs' test predictions
and probabilities are compared, which the settings must leave bit for bit the same.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from common import RESULTS, machine, portable, provenance, run_sampled, save, written_by

from lerobot_densetact.cli.allocator import OPT_OUT

SETTINGS = {"on": {}, "off": {OPT_OUT: "0"}}
STEPS = ("simulate", "prepare", "train", "evaluate")


def run_demo(out: Path, setting: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    densetact = Path(sys.executable).with_name("densetact")
    env = {k: v for k, v in os.environ.items() if k != OPT_OUT} | SETTINGS[setting]
    row = {"setting": setting} | run_sampled(
        [str(densetact), "demo", "--progress=false", f"--output_dir={out}"], env
    )
    demo = json.loads((out / "demo.json").read_text())
    row |= {step: demo["timings_s"][f"{step}_s"] for step in STEPS}
    row["accuracy"] = demo["results"]["accuracy"]
    row["answers"] = {k: demo["results"][k] for k in ("predictions", "probabilities")}
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--work_dir", type=Path, default=Path("/tmp/bench_demo"))
    args = parser.parse_args()

    rows = []
    for round_ in range(args.rounds):
        for setting in ("on", "off") if round_ % 2 == 0 else ("off", "on"):
            row = run_demo(args.work_dir / setting, setting)
            print({k: v for k, v in row.items() if k != "answers"}, flush=True)
            rows.append(row)
    same = all(row["answers"] == rows[0]["answers"] for row in rows)

    results = {
        "commands": [provenance()],
        "machine": machine(),
        "args": {**vars(args), "work_dir": portable(str(args.work_dir))},
        "same_answers": same,
        "rows": rows,
    }
    lines = [
        *written_by(results["commands"]),
        "",
        f"`densetact demo` ({machine()}), with `densetact`'s allocator settings (on) and glibc's own "
        f"({OPT_OUT}=0, off): wall time, the demo's step times, and the peak RSS sampled every 0.1 s.",
        "",
        "| allocator | wall s | simulate s | prepare s | train s | evaluate s | largest process MB | tree MB | "
        "test accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *(
            f"| {r['setting']} | {r['seconds']:.0f} | "
            + " | ".join(f"{r[step]:.0f}" for step in STEPS)
            + f" | {r['largest_mb']:.0f} | {r['tree_mb']:.0f} | {r['accuracy']:.3f} |"
            for r in rows
        ),
        "",
        f"Test predictions and probabilities the same in every run: {'yes' if same else 'NO'}.",
    ]
    print(save(RESULTS / "demo", "\n".join(lines) + "\n", results))


if __name__ == "__main__":
    main()
