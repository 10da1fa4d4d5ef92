"""Change detection: does the detector notice a sheet pulled out of the stack mid-rub, within 1 s?

    .venv/bin/python benchmarks/bench_change.py [--calibration-seeds 10] [--test-seeds 15] [--materials cloth,paper]

Each trial is the paper's protocol in the simulator (``sim.simulate_trial``, physics only: the change
detector reads the motors and the wrench, not the images). A test trial with a change has one sheet pulled
out (``World.remove_layer``) at a time drawn uniformly over the part of the rub the detector watches (from
``ChangeDetector.first_frame`` to 1 s before the release, so that a whole second after it is still rub).
The stream is what ``DenseTactGripper.get_observation()`` reports: positions in degrees (encoder ticks),
Present_Current in mA, and the calibrated sensor's wrench estimate.

1. Calibration: the threshold is the largest statistic reached on calibration trials without a change
   (seeds of their own), over every class, so that none of them would have raised an alarm.
2. Test, on other seeds: a hit is a first alarm within 1 s after the removal and none before it; a false
   alarm is any alarm in a trial without a change. Rates with 95% Wilson intervals, per change (1->0, 2->1,
   3->2) and per material, and the latency of the hits.
3. The same for other channel sets: the squeeze without the wrench (a gripper without a wrench model),
   every joint with the whole wrench, and the proximal positions alone (all that lerobot-rollout gives a
   policy of this gripper).

Results in ``results/change.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from lerobot_densetact.constants import CURRENT_FEATURES, POSITION_FEATURES, WRENCH_FEATURES
from lerobot_densetact.detector.change import (
    SPREAD_FRAMES,
    SQUEEZE_CHANNELS,
    ChangeDetector,
    change_statistic,
)
from lerobot_densetact.eval.metrics import wilson_interval
from lerobot_densetact.protocol import PAPER
from lerobot_densetact.sim.trial import simulate_trial

RESULTS = Path(__file__).resolve().parent / "results"
FPS = 10.0
WITHIN_S = 1.0
PROXIMAL = [n for n in POSITION_FEATURES + CURRENT_FEATURES if "proximal" in n]
# The channel sets compared. The default (SQUEEZE_CHANNELS) was chosen on the development run
# (results/change_dev.md, --test-seed-base 20000) and then measured on seeds it had not seen (change.md).
NAMES = {
    "proximal positions (default; all that lerobot-rollout gives)": list(SQUEEZE_CHANNELS),
    "proximal positions and currents": PROXIMAL,
    "proximal positions and currents, normal force": [*PROXIMAL, WRENCH_FEATURES[0]],
    "every joint and the whole wrench": list(POSITION_FEATURES + CURRENT_FEATURES + WRENCH_FEATURES),
}


def stream(material: str, layers: int, seed: int, remove_at_s: float | None) -> dict:
    """One trial's channels, by name, as the gripper reports them."""
    trial = simulate_trial(material, layers, seed, render=False, fps=FPS, remove_layer_at_s=remove_at_s)
    channels = {}
    for i, name in enumerate(POSITION_FEATURES):
        channels[name] = np.degrees(trial.joint_pos[:, i])
    for i, name in enumerate(CURRENT_FEATURES):
        channels[name] = trial.current[:, i]
    for i, name in enumerate(WRENCH_FEATURES):
        channels[name] = trial.wrench_estimate[:, i]
    return {
        "material": material,
        "layers": layers,
        "seed": seed,
        "removed_at_s": trial.layer_removed_at_s,
        "t": trial.t,
        "channels": channels,
    }


def statistic(trial: dict, names: list[str], detector: ChangeDetector) -> np.ndarray:
    """The statistic over the armed frames (0 elsewhere)."""
    values = np.stack([trial["channels"][n] for n in names], axis=1)
    s = np.nan_to_num(change_statistic(values, detector.period_frames, detector.quanta))
    frames = np.arange(len(s))
    s[(frames < detector.first_frame) | (frames >= detector.last_frame)] = 0.0
    return s


def rate(hits: int, n: int) -> dict:
    lo, hi = wilson_interval(hits, n)
    return {"hits": hits, "n": n, "rate": hits / n if n else float("nan"), "ci95": [lo, hi]}


def fmt(r: dict) -> str:
    return f"{r['hits']}/{r['n']} = {r['rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration-seeds", type=int, default=10)
    parser.add_argument("--test-seeds", type=int, default=15)
    parser.add_argument("--materials", default="cloth,paper")
    parser.add_argument(
        "--test-seed-base",
        type=int,
        default=50_000,
        help="test trials' seeds start here (the development run that chose the default used 20000)",
    )
    parser.add_argument("--out", default="change", help="results/<out>.{json,md}")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()
    materials = args.materials.split(",")
    t_start, load0 = time.time(), os.getloadavg()

    probe = ChangeDetector(list(SQUEEZE_CHANNELS), fps=FPS)
    watched = (probe.first_frame / FPS, PAPER.phase_starts["release"] - WITHIN_S)
    rng = np.random.default_rng(args.test_seed_base)
    jobs = []
    for material in materials:
        for layers in range(4):
            for seed in range(args.calibration_seeds):
                jobs.append(("calibration", material, layers, 10_000 + seed, None))
            for seed in range(args.test_seeds):
                jobs.append(("test", material, layers, args.test_seed_base + seed, None))
                if layers > 0:
                    removed_at = float(rng.uniform(*watched))
                    jobs.append(("test", material, layers, args.test_seed_base + 10_000 + seed, removed_at))
    print(f"{len(jobs)} simulated trials on {args.workers} worker(s)...", flush=True)
    with ProcessPoolExecutor(args.workers) as pool:
        trials = list(pool.map(stream, *zip(*[j[1:] for j in jobs], strict=True), chunksize=4))
    for job, trial in zip(jobs, trials, strict=True):
        trial["split"] = job[0]
    print(f"simulated in {time.time() - t_start:.0f} s", flush=True)

    report: dict = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average_start": [round(v, 2) for v in load0],
        "within_s": WITHIN_S,
        "fps": FPS,
        "watched_s": [round(v, 2) for v in watched],
        "rub_s": [PAPER.phase_starts["rub"], PAPER.phase_starts["release"]],
        "spread_frames": SPREAD_FRAMES,
        "period_frames": probe.period_frames,
        "seeds": {
            "calibration": args.calibration_seeds,
            "test": args.test_seeds,
            "test_base": args.test_seed_base,
        },
        "inputs": {},
    }
    for inputs, names in NAMES.items():
        detector = ChangeDetector(names, fps=FPS)
        stats = [statistic(t, names, detector) for t in trials]
        calibration = [s for t, s in zip(trials, stats, strict=True) if t["split"] == "calibration"]
        threshold = float(max(s.max() for s in calibration))
        out: dict = {"threshold": threshold, "materials": {}}
        for material in materials:
            hits: dict[str, list[bool]] = {}
            latency: list[float] = []
            alarms: list[bool] = []
            missed_sizes: list[float] = []
            for trial, s in zip(trials, stats, strict=True):
                if trial["split"] != "test" or trial["material"] != material:
                    continue
                t = trial["t"]
                if trial["removed_at_s"] is None:
                    alarms.append(bool((s > threshold).any()))
                    continue
                removed = trial["removed_at_s"]
                before = t < removed
                after = (t >= removed) & (t < removed + WITHIN_S)
                hit = bool((s[after] > threshold).any()) and not bool((s[before] > threshold).any())
                key = f"{trial['layers']}->{trial['layers'] - 1}"
                hits.setdefault(key, []).append(hit)
                if hit:
                    latency.append(float(t[after][np.argmax(s[after] > threshold)] - removed))
                else:
                    missed_sizes.append(float(s[after].max()))
            every = [h for v in hits.values() for h in v]
            out["materials"][material] = {
                "changes": {k: rate(sum(v), len(v)) for k, v in sorted(hits.items())},
                "all_changes": rate(sum(every), len(every)),
                "false_alarms": rate(sum(alarms), len(alarms)),
                "latency_s": {
                    "p50": float(np.median(latency)) if latency else None,
                    "max": float(np.max(latency)) if latency else None,
                },
                "missed_peak_statistic": [round(v, 2) for v in missed_sizes],
            }
        report["inputs"][inputs] = out
    report["seconds"] = round(time.time() - t_start, 1)
    report["load_average_end"] = [round(v, 2) for v in os.getloadavg()]

    lines = [
        "# Change detection: a sheet pulled out mid-rub",
        "",
        f"Written by `benchmarks/bench_change.py` (`{report['command']}`), {report['seconds']:.0f} s on "
        f"{report['machine']}. Paper protocol in the simulator (physics only), {FPS:g} Hz; the rub runs "
        f"{report['rub_s'][0]:g} s to {report['rub_s'][1]:g} s into the trial. The detector compares each "
        f"channel with its value one rub period ({probe.period_frames} frames) earlier and scores the residual "
        f"against its own spread over the previous {SPREAD_FRAMES} frames (`detector/change.py`). It is armed "
        f"from {watched[0]:.1f} s ({watched[0] - report['rub_s'][0]:.1f} s into the rub: one period, the "
        f"transient after its start and the spread's {SPREAD_FRAMES} frames), so changes were drawn uniformly over "
        f"{watched[0]:.1f} s to {watched[1]:.1f} s. Threshold: the largest statistic on "
        f"{args.calibration_seeds} calibration trials a class and material without a change (own seeds). "
        f"Test: {args.test_seeds} trials a class with a change (1, 2, 3 layers) and {args.test_seeds} a class "
        f"without (0 to 3 layers), seeds from {args.test_seed_base}. A hit is the first alarm within {WITHIN_S:g} s after the "
        f"removal, none before. Rates with 95% Wilson intervals.",
        "",
    ]
    for inputs, out in report["inputs"].items():
        lines += [f"## {inputs} (threshold {out['threshold']:.2f})", ""]
        keys = sorted({k for m in out["materials"].values() for k in m["changes"]})
        lines.append(
            "| material | " + " | ".join(keys) + " | all changes | false alarms | latency p50 / max |"
        )
        lines.append("|---|" + "---|" * (len(keys) + 3))
        for material, m in out["materials"].items():
            cells = [fmt(m["changes"][k]) for k in keys]
            lat = m["latency_s"]
            latency = f"{lat['p50']:.2f} s / {lat['max']:.2f} s" if lat["p50"] is not None else "-"
            lines.append(
                f"| {material} | "
                + " | ".join(cells)
                + f" | {fmt(m['all_changes'])} | {fmt(m['false_alarms'])} | {latency} |"
            )
        lines.append("")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.out}.json").write_text(json.dumps(report, indent=2) + "\n")
    (RESULTS / f"{args.out}.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
