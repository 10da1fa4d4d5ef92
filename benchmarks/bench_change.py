"""Change detection: does the detector notice a sheet pulled out of the stack mid-rub, within 1 s?

    .venv/bin/python benchmarks/bench_change.py [--calibration-seeds 10] [--test-seeds 15] [--materials cloth,paper]

Each trial is the paper's protocol in the simulator (``sim.simulate_trial``, tactile frames rendered at
128x96). A test trial with a change has one sheet pulled out (``World.remove_layer``) at a time drawn
uniformly over the part of the rub the detector watches (from ``ChangeDetector.first_frame`` to 1 s before
the release, so that a whole second after it is still rub). The joints are what
``DenseTactGripper.get_observation()`` reports: positions in degrees (encoder ticks), Present_Current in mA,
the calibrated sensor's wrench estimate.

1. Calibration, on unchanged trials with seeds of their own: the frame distance's centre, spread and
   threshold (``calibrate_frame_change``) and each joint set's threshold, the largest statistic reached, so
   that none of them would have raised an alarm.
2. Test, on other seeds: a hit is a first alarm within 1 s after the removal and none before it; a false
   alarm is any alarm in a trial without a change. Rates with 95% Wilson intervals, per change (1->0, 2->1,
   3->2) and per material, and the latency of the hits.
3. Inputs compared: the tactile images (the default where the detector is given frames), the proximal
   positions (its default without them), either of the two, and other joint sets (the proximal currents
   and normal force added; every joint with the whole wrench).

Seeds: the inputs were chosen on the development run (``--test-seed-base 20000``, results/change_dev.md,
where "tactile images and proximal positions (default)" was the row now called "either").
Seeds from 50000 tested thresholds pooled over both materials, which paper's slips set so high that cloth's
3->2 changes went unseen (cloth 34/45, paper 40/45, no false alarm); per-material calibration was chosen
from that, so its test is on seeds from 80000, the default.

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
    calibrate_frame_change,
    change_statistic,
    frame_distances,
)
from lerobot_densetact.eval.metrics import wilson_interval
from lerobot_densetact.protocol import PAPER
from lerobot_densetact.sim.trial import simulate_trial

RESULTS = Path(__file__).resolve().parent / "results"
FPS = 10.0
WIDTH, HEIGHT = 128, 96  # rendered tactile frames (the frame distance compares them at 64x48)
WITHIN_S = 1.0
PROXIMAL = [n for n in POSITION_FEATURES + CURRENT_FEATURES if "proximal" in n]
# The joint sets compared. The default (SQUEEZE_CHANNELS) was chosen on the development run
# (results/change_dev.md, --test-seed-base 20000) and then measured on seeds it had not seen (change.md).
NAMES = {
    "proximal positions (default without frames, e.g. on a prepared dataset)": list(SQUEEZE_CHANNELS),
    "proximal positions and currents": PROXIMAL,
    "proximal positions and currents, normal force": [*PROXIMAL, WRENCH_FEATURES[0]],
    "every joint and the whole wrench": list(POSITION_FEATURES + CURRENT_FEATURES + WRENCH_FEATURES),
}


def stream(material: str, layers: int, seed: int, remove_at_s: float | None) -> dict:
    """One trial's joint channels, by name, as the gripper reports them, and each sensor's frame distance."""
    trial = simulate_trial(
        material, layers, seed, width=WIDTH, height=HEIGHT, fps=FPS, remove_layer_at_s=remove_at_s
    )
    period = round(PAPER.rub_period_s * FPS)
    distances = [frame_distances(frames, period) for frames in (trial.image_left, trial.image_right)]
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
        "frame_distances": distances,
    }


def armed(trial: dict, detector: ChangeDetector) -> np.ndarray:
    frames = np.arange(len(trial["t"]))
    return (frames >= detector.first_frame) & (frames < detector.last_frame)


def joint_statistic(trial: dict, names: list[str], detector: ChangeDetector) -> np.ndarray:
    """The joints' statistic over the armed frames (0 elsewhere)."""
    values = np.stack([trial["channels"][n] for n in names], axis=1)
    s = np.nan_to_num(change_statistic(values, detector.period_frames, detector.quanta))
    s[~armed(trial, detector)] = 0.0
    return s


def frame_statistic(trial: dict, detector: ChangeDetector, centre: float, spread: float) -> np.ndarray:
    """The frames' score (the larger sensor's) over the armed frames (0 elsewhere)."""
    score = (np.fmax(*trial["frame_distances"]) - centre) / spread
    score = np.nan_to_num(score, nan=0.0)
    score[~armed(trial, detector)] = 0.0
    return score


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
        default=80_000,
        help="test trials' seeds start here: 20000 was the development run that chose the inputs, 50000 the "
        "test of the thresholds pooled over materials (see the module docstring)",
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
    # Calibration on each material's unchanged calibration trials (the user says what the gripper holds):
    # each input's threshold is the largest score those trials reached.
    images = "tactile images (default, given frames)"
    either = "tactile images or proximal positions, whichever passes first"
    alarms_by_inputs: dict[str, list] = {images: [None] * len(trials), either: [None] * len(trials)}
    alarms_by_inputs.update({inputs: [None] * len(trials) for inputs in NAMES})
    thresholds: dict[str, dict] = {inputs: {} for inputs in alarms_by_inputs}
    report["calibration"] = {}
    for material in materials:
        own = [i for i, t in enumerate(trials) if t["material"] == material]
        calibration = [trials[i] for i in own if trials[i]["split"] == "calibration"]
        centre, spread, frame_threshold = calibrate_frame_change(
            [d for t in calibration for d in t["frame_distances"]],
            [armed(t, probe) for t in calibration for _ in t["frame_distances"]],
        )
        report["calibration"][material] = {
            "frame_centre": centre,
            "frame_spread": spread,
            "frame_threshold": frame_threshold,
        }
        thresholds[images][material] = frame_threshold
        for i in own:
            alarms_by_inputs[images][i] = frame_statistic(trials[i], probe, centre, spread) > frame_threshold
        for inputs, names in NAMES.items():
            detector = ChangeDetector(names, fps=FPS)
            stats = {i: joint_statistic(trials[i], names, detector) for i in own}
            threshold = float(max(stats[i].max() for i in own if trials[i]["split"] == "calibration"))
            thresholds[inputs][material] = threshold
            for i in own:
                alarms_by_inputs[inputs][i] = stats[i] > threshold
        joints = next(iter(NAMES))
        report["calibration"][material]["joint_threshold"] = thresholds[joints][material]
        thresholds[either][material] = (
            f"{frame_threshold:.2f} (images), {thresholds[joints][material]:.2f} (joints)"
        )
        for i in own:
            alarms_by_inputs[either][i] = alarms_by_inputs[images][i] | alarms_by_inputs[joints][i]
    for inputs, all_alarms in alarms_by_inputs.items():
        threshold = thresholds[inputs]
        out: dict = {"threshold": threshold, "materials": {}}
        for material in materials:
            hits: dict[str, list[bool]] = {}
            latency: list[float] = []
            alarms: list[bool] = []
            for trial, alarm in zip(trials, all_alarms, strict=True):
                if trial["split"] != "test" or trial["material"] != material:
                    continue
                t = trial["t"]
                if trial["removed_at_s"] is None:
                    alarms.append(bool(alarm.any()))
                    continue
                removed = trial["removed_at_s"]
                before = t < removed
                after = (t >= removed) & (t < removed + WITHIN_S)
                hit = bool(alarm[after].any()) and not bool(alarm[before].any())
                key = f"{trial['layers']}->{trial['layers'] - 1}"
                hits.setdefault(key, []).append(hit)
                if hit:
                    latency.append(float(t[after][np.argmax(alarm[after])] - removed))
            every = [h for v in hits.values() for h in v]
            out["materials"][material] = {
                "changes": {k: rate(sum(v), len(v)) for k, v in sorted(hits.items())},
                "all_changes": rate(sum(every), len(every)),
                "false_alarms": rate(sum(alarms), len(alarms)),
                "latency_s": {
                    "p50": float(np.median(latency)) if latency else None,
                    "max": float(np.max(latency)) if latency else None,
                },
            }
        report["inputs"][inputs] = out
    report["seconds"] = round(time.time() - t_start, 1)
    report["load_average_end"] = [round(v, 2) for v in os.getloadavg()]

    lines = [
        "# Change detection: a sheet pulled out mid-rub",
        "",
        f"Written by `benchmarks/bench_change.py` (`{report['command']}`), {report['seconds']:.0f} s on "
        f"{report['machine']}. Paper protocol in the simulator, frames at {WIDTH}x{HEIGHT}, {FPS:g} Hz; the rub runs "
        f"{report['rub_s'][0]:g} s to {report['rub_s'][1]:g} s into the trial. The detector compares each "
        f"joint with its value one rub period ({probe.period_frames} frames) earlier and scores the residual "
        f"against its own spread over the previous {SPREAD_FRAMES} frames; it scores each tactile frame's "
        f"distance from the frame a period earlier against unchanged trials' (`detector/change.py`). It is armed "
        f"from {watched[0]:.1f} s ({watched[0] - report['rub_s'][0]:.1f} s into the rub: one period, the "
        f"transient after its start and the spread's {SPREAD_FRAMES} frames), so changes were drawn uniformly over "
        f"{watched[0]:.1f} s to {watched[1]:.1f} s. Thresholds, per material: the largest statistic on "
        f"{args.calibration_seeds} calibration trials a class of that material without a change (own seeds). "
        f"Test: {args.test_seeds} trials a class with a change (1, 2, 3 layers) and {args.test_seeds} a class "
        f"without (0 to 3 layers), seeds from {args.test_seed_base}. A hit is the first alarm within {WITHIN_S:g} s after the "
        f"removal, none before. Rates with 95% Wilson intervals.",
        "",
    ]
    for inputs, out in report["inputs"].items():
        shown = "; ".join(
            f"{m} {v if isinstance(v, str) else format(v, '.2f')}" for m, v in out["threshold"].items()
        )
        lines += [f"## {inputs} (thresholds: {shown})", ""]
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
