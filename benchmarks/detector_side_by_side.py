"""``bench_detector.py --baseline REF``: the live detector of this tree and of commit ``REF``, side by side in
one run, for the configurations the 30 Hz goal names.

Each (tree, configuration) streams the same simulated trial (saved once by the parent) in a process of its
own, with ``PYTHONPATH`` pointing at its tree, so that two versions of the package never share a process.
The processes take turns, configuration by configuration and round by round (``--rounds``), so that the
shared machine's load falls on both trees alike. A process times ``LayerDetector.update`` on every frame
after the warm-up and returns the times and each frame's estimate; the parent pools the rounds and checks
that both trees give the same estimates.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEMO, PAPER = "demo (25 x 8)", "paper (200 x 1)"
# The default live configuration (the demo's window and flow, one thread) and the paper's window, with the
# head run whole every frame and, on this tree, spread over 3 frames (``head_every``).
CONFIGS: dict[str, dict] = {
    "live default: demo (25 x 8), dis_ultrafast": {"window": DEMO, "head_every": 1},
    "paper (200 x 1), dis_ultrafast": {"window": PAPER, "head_every": 1},
    "paper (200 x 1), dis_ultrafast, head every 3 frames": {"window": PAPER, "head_every": 3},
}
METHOD = "dis_ultrafast"


def child(config: dict, observations_path: str, warmup: int) -> dict:
    """Stream the saved trial through one detector of the tree on ``sys.path``: per-frame ms and estimates."""
    import bench_detector as bd
    import cv2
    import torch

    from lerobot_densetact.detector.layer_detector import LayerDetector

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    z = np.load(observations_path)
    names = [str(n) for n in z["names"]]
    scalars = z["scalars"]
    obs = [
        {**dict(zip(names, map(float, row), strict=True)), bd.TACTILE_LEFT: left, bd.TACTILE_RIGHT: right}
        for row, left, right in zip(scalars, z["left"], z["right"], strict=True)
    ]
    state = np.array([[o[k] for k in bd.STATE_FEATURES] for o in obs], dtype=np.float32)
    n_frames, stride = bd.WINDOWS[config["window"]]
    policy, pre = bd.build_policy(n_frames, stride, state.mean(0), state.std(0))
    policy.config.flow_info = bd.flow_info(METHOD)
    kwargs = {}
    if config["head_every"] != 1:
        if "head_every" not in inspect.signature(LayerDetector).parameters:
            raise SystemExit("this tree's LayerDetector has no head_every")
        kwargs["head_every"] = config["head_every"]
    detector = LayerDetector(policy, pre, **kwargs)
    before = _rss_mb("VmRSS")
    ms, probabilities, ages = [], [], []
    for o in obs:
        t = time.perf_counter()
        estimate = detector.update(o)
        ms.append((time.perf_counter() - t) * 1e3)
        probabilities.append(estimate.probabilities.tolist())
        ages.append(getattr(estimate, "age", 0))
    return {
        "rss_mb": {"before_streaming": before, "peak": _rss_mb("VmHWM")},
        "ms": ms[warmup:],
        "probabilities": probabilities,
        "ages": ages[warmup:],
        "full_window_from": policy.config.window_span,
    }


def _rss_mb(field: str) -> float:
    """This process's resident memory (``VmRSS``) or its peak so far (``VmHWM``), in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def save_observations(obs: list[dict], path: Path, tactile: tuple[str, str]) -> None:
    names = [k for k in obs[0] if k not in tactile]
    np.savez(
        path,
        names=np.array(names),
        scalars=np.array([[o[k] for k in names] for o in obs], dtype=np.float64),
        left=np.stack([o[tactile[0]] for o in obs]),
        right=np.stack([o[tactile[1]] for o in obs]),
    )


def baseline_tree(ref: str, into: Path) -> tuple[Path, str]:
    """The package as it was at ``ref``, unpacked under ``into``; and the full commit."""
    commit = subprocess.check_output(["git", "rev-parse", ref], cwd=ROOT, text=True).strip()
    archive = subprocess.run(
        ["git", "archive", commit, "lerobot_densetact", "lerobot_robot_densetact.py"],
        cwd=ROOT,
        capture_output=True,
    )
    if archive.returncode:
        raise SystemExit(f"git archive {ref}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into, commit


def run_child(tree: Path, config: dict, observations_path: Path, warmup: int) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), str(HERE)])}
    args = [sys.executable, str(HERE / "bench_detector.py"), "--child", json.dumps(config)]
    args += [str(observations_path), str(warmup)]
    done = subprocess.run(args, env=env, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"the {tree} detector failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def summarise(ms: np.ndarray) -> dict:
    return {
        "frames": int(ms.size),
        "fps": float(1000.0 / ms.mean()),
        "mean_ms": float(ms.mean()),
        "p50_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def compare(obs: list[dict], tactile: tuple[str, str], ref: str, rounds: int, warmup: int) -> dict:
    """Run every (tree, configuration) ``rounds`` times, in turns; the pooled timings and the checks."""
    with tempfile.TemporaryDirectory(prefix="bench_detector_") as tmp:
        tmp = Path(tmp)
        observations_path = tmp / "observations.npz"
        save_observations(obs, observations_path, tactile)
        base, commit = baseline_tree(ref, tmp)
        trees = {"this tree": ROOT, f"baseline {commit[:7]}": base}
        jobs = [
            (tree, name)
            for name, config in CONFIGS.items()
            for tree in trees
            if tree == "this tree" or config["head_every"] == 1
        ]
        runs: dict[tuple[str, str], list[dict]] = {job: [] for job in jobs}
        for r in range(rounds):
            order = jobs[r % len(jobs) :] + jobs[: r % len(jobs)]  # rotated, so no job always goes first
            for tree, name in order:
                print(f"round {r + 1}/{rounds}: {tree}, {name} ...", flush=True)
                runs[(tree, name)].append(run_child(trees[tree], CONFIGS[name], observations_path, warmup))
    rows = []
    for (tree, name), parts in runs.items():
        ms = np.concatenate([p["ms"] for p in parts])
        span = parts[0]["full_window_from"]
        full = np.concatenate([p["ms"][max(0, span - warmup) :] for p in parts])
        ages = np.concatenate([p["ages"] for p in parts])
        row = {"tree": tree, "configuration": name, **summarise(ms)}
        row["full_window"] = summarise(full) if full.size else None
        row["age_frames"] = {"min": int(ages.min()), "max": int(ages.max())}
        row["rss_mb"] = {
            "before_streaming": max(p["rss_mb"]["before_streaming"] for p in parts),
            "peak": max(p["rss_mb"]["peak"] for p in parts),
            "growth_while_streaming": max(
                p["rss_mb"]["peak"] - p["rss_mb"]["before_streaming"] for p in parts
            ),
        }
        row["meets_goal"] = bool(row["fps"] >= 30.0 and row["p99_ms"] < 33.0)
        rows.append(row)
    checks = {}
    for name, config in CONFIGS.items():
        if config["head_every"] != 1:
            continue
        a = np.array(runs[("this tree", name)][0]["probabilities"])
        b = np.array(runs[(next(t for t in trees if t != "this tree"), name)][0]["probabilities"])
        checks[f"{name}: this tree vs baseline, max |p difference|"] = float(np.abs(a - b).max())
    for name, config in CONFIGS.items():
        if config["head_every"] == 1:
            continue
        every = next(
            n for n, c in CONFIGS.items() if c["window"] == config["window"] and c["head_every"] == 1
        )
        whole = np.array(runs[("this tree", every)][0]["probabilities"])
        spread = runs[("this tree", name)][0]
        p = np.array(spread["probabilities"])[warmup:]
        ages = np.array(spread["ages"])
        frames = np.arange(warmup, warmup + len(ages))
        checks[f"{name}: vs the whole head on the same window, max |p difference|"] = float(
            np.abs(p - whole[frames - ages]).max()
        )
    return {"baseline": commit, "rounds": rounds, "warmup": warmup, "rows": rows, "checks": checks}


def to_markdown(res: dict) -> str:
    lines = [
        "| configuration | tree | frames | fps | mean ms | p50 ms | p99 ms | max ms | full window: p50 / p99 ms "
        "| estimate's age (frames) | RSS MB: before streaming / peak | 30 Hz, p99 < 33 ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(res["rows"], key=lambda r: (r["configuration"], r["tree"])):
        full = r["full_window"]
        age = r["age_frames"]
        lines.append(
            f"| {r['configuration']} | {r['tree']} | {r['frames']} | {r['fps']:.1f} | {r['mean_ms']:.1f} | "
            f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | "
            + (f"{full['p50_ms']:.1f} / {full['p99_ms']:.1f}" if full else "-")
            + f" | {age['min']}-{age['max']} | {r['rss_mb']['before_streaming']:.0f} / {r['rss_mb']['peak']:.0f} | {'yes' if r['meets_goal'] else 'no'} |"
        )
    lines += ["", "Checks (estimates, frame by frame):", ""]
    lines += [f"- {k}: {v:.2e}" for k, v in res["checks"].items()]
    return "\n".join(lines) + "\n"
