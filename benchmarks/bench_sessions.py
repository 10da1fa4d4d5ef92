"""How well the closing angle tells neighbouring layer counts apart within one recording session, against how
far the gels' modulus wanders from trial to trial inside it.

    python benchmarks/bench_sessions.py [--seeds 20] [--sessions 2] [--workers 2]

The trials of a session share its lab temperature, hence the gels' modulus (``sim.materials.RecordingSession``:
drawn once a session with the 8 % spread that a 15-30 degC lab gives silicone, at ~1 % per degC). How far a
trial's modulus still wanders inside a session has no measurement on record (``WITHIN_SESSION_MODULUS``, 1 %,
is an assumption), so this reports the contrast at several wanders instead of resting on one. The contrast
is d' = (mean of the thicker stack - mean of the thinner) / their pooled SD, of the closing angle (right
minus left proximal joint by the encoders, averaged over the rub's frames: the static cue, about 2 mrad a
layer, under 1.5 ticks; averaged, the rub's wiggle dithers it finer than one tick), on seeds of their own
for every class, physics only, the paper's trial. Every wander reuses the same
seeds and sessions, so the rows differ by the wander alone; the last rows are every trial a session of its
own, which draws the between-session spread for every trial. Writes ``results/sessions.{md,json}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from common import RESULTS, machine, provenance, save, written_by

from lerobot_densetact.sim import simulate_trial
from lerobot_densetact.sim.materials import sample_recording_session

MATERIALS = ("cloth", "paper")
LAYERS = (1, 2, 3)
WANDERS = (0.0, 0.01, 0.02, 0.04, 0.08)
OWN = "own"  # every trial a session of its own


def closing_angle_mrad(job: tuple) -> float:
    material, layers, seed, recording_session_seed, wander = job
    session = None
    if wander != OWN:
        session = dataclasses.replace(
            sample_recording_session(recording_session_seed), within_session_modulus=wander
        )
    trial = simulate_trial(material, layers, seed, render=False, recording_session=session)
    rub = trial.rub()
    return 1e3 * float(np.mean(trial.joint_pos[rub, 2] - trial.joint_pos[rub, 0]))


def d_prime(thin: np.ndarray, thick: np.ndarray) -> float:
    return float((thick.mean() - thin.mean()) / np.sqrt((thin.var(ddof=1) + thick.var(ddof=1)) / 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="trials a class, session and wander")
    ap.add_argument("--sessions", type=int, default=2, help="sessions, each with its own draws")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="sessions")
    args = ap.parse_args()
    t0 = time.perf_counter()
    sessions = [900_000 + k for k in range(args.sessions)]
    jobs = [
        (material, layers, 500_000 + 1000 * layers + i, session, wander)
        for material in MATERIALS
        for wander in (*WANDERS, OWN)
        for session in (sessions if wander != OWN else sessions[:1])
        for layers in LAYERS
        for i in range(args.seeds)
    ]
    print(f"{len(jobs)} trials on {args.workers} worker(s)...", flush=True)
    with ProcessPoolExecutor(args.workers) as pool:
        angles = list(pool.map(closing_angle_mrad, jobs, chunksize=8))
    by: dict = {}
    for (material, layers, _, session, wander), angle in zip(jobs, angles, strict=True):
        by.setdefault((material, wander, session), {}).setdefault(layers, []).append(angle)
    rows = []
    for (material, wander, session), classes in by.items():
        a = {k: np.array(v) for k, v in classes.items()}
        rows.append(
            {
                "material": material,
                "wander": wander,
                "session": session if wander != OWN else None,
                "sd_mrad": {k: float(v.std(ddof=1)) for k, v in a.items()},
                "d_prime": {f"{k}v{k + 1}": d_prime(a[k], a[k + 1]) for k in LAYERS[:-1]},
            }
        )
    seconds = time.perf_counter() - t0
    results = {"commands": [provenance()], "machine": machine(), "seconds": round(seconds, 1), "rows": rows}
    lines = [
        "# The closing angle's layer contrast within a session, against the gels' wander inside it",
        "",
        *written_by(results["commands"]),
        "",
        f"{args.seeds} trials a class (seeds of their own), the paper's trial, physics only; sessions drawn "
        f"from seeds {sessions[0]}-{sessions[-1]}; {machine()}, {seconds:.0f} s. d' = (mean of the thicker "
        "stack - mean of the thinner) / pooled SD of the closing angle; 'own': every trial a session of its "
        "own (the 8 % spread between sessions, trial by trial).",
        "",
        "| material | modulus wander in a session | session | SD of 2 sheets (mrad) | d' 1 vs 2 | d' 2 vs 3 |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        wander = "own" if r["wander"] == OWN else f"{100 * r['wander']:g} %"
        lines.append(
            f"| {r['material']} | {wander} | {r['session'] if r['session'] is not None else '-'} | "
            f"{r['sd_mrad'][2]:.2f} | {r['d_prime']['1v2']:.2f} | {r['d_prime']['2v3']:.2f} |"
        )
    print(save(RESULTS / args.out, "\n".join(lines) + "\n", results))


if __name__ == "__main__":
    main()
