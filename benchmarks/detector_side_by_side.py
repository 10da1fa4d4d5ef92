"""``bench_detector.py --baseline REF``: the live detector of this tree and of commit ``REF``, side by side in
one run, for the configurations the 30 Hz goal names.

Each (tree, configuration) is a detector in a process of its own, with ``PYTHONPATH`` at its tree, so that
two versions of the package never share a process. All of them stay up and take the same frame in turn,
frame by frame, in an order that rotates from frame to frame, so that the shared machine's load falls on
every row alike; the trial (saved once by the parent as ``.npy`` files, mapped by each process) is streamed
from a reset ``--rounds`` times. A process times ``LayerDetector.update`` itself; the parent pools the rounds
and checks that the trees give the same estimates.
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


def child(config: dict, observations_dir: str) -> None:
    """One detector of the tree on ``sys.path``, serving the parent over stdin/stdout: a line with a frame
    index streams that frame and answers its ms, estimate and age; "reset" starts the trial again; "end"
    answers the process's memory and exits."""
    import cv2
    import detector_inputs as di
    import torch

    from lerobot_densetact.constants import STATE_FEATURES, TACTILE_LEFT, TACTILE_RIGHT
    from lerobot_densetact.detector.layer_detector import LayerDetector

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    folder = Path(observations_dir)
    names = [str(n) for n in np.load(folder / "names.npy")]
    scalars = np.load(folder / "scalars.npy")
    left, right = (np.load(folder / f"{s}.npy", mmap_mode="r") for s in ("left", "right"))
    state = scalars[:, [names.index(k) for k in STATE_FEATURES]].astype(np.float32)
    n_frames, stride = di.WINDOWS[config["window"]]
    policy, pre = di.build_policy(n_frames, stride, state.mean(0), state.std(0))
    policy.config.flow_info = di.flow_info(METHOD)
    kwargs = {}
    if config["head_every"] != 1:
        if "head_every" not in inspect.signature(LayerDetector).parameters:
            raise SystemExit("this tree's LayerDetector has no head_every")
        kwargs["head_every"] = config["head_every"]
    detector = LayerDetector(policy, pre, **kwargs)
    before = _rss_mb("RssAnon")
    print(json.dumps({"window_span": policy.config.window_span}), flush=True)
    for line in sys.stdin:
        command = line.strip()
        if command == "reset":
            detector.reset()
            print("{}", flush=True)
            continue
        if command == "end":
            print(json.dumps({"before_streaming": before, "after_streaming": _rss_mb("RssAnon")}), flush=True)
            return
        i = int(command)
        observation = dict(zip(names, map(float, scalars[i]), strict=True))
        observation[TACTILE_LEFT] = np.array(left[i])  # in memory, as a camera's frame is
        observation[TACTILE_RIGHT] = np.array(right[i])
        t = time.perf_counter()
        estimate = detector.update(observation)
        ms = (time.perf_counter() - t) * 1e3
        answer = {"ms": ms, "p": estimate.probabilities.tolist(), "age": getattr(estimate, "age", 0)}
        print(json.dumps(answer), flush=True)


def _rss_mb(field: str) -> float:
    """A field of this process's ``/proc/self/status`` in MB: ``RssAnon``, its own resident memory, leaves
    out the trial's frames, which it maps from files."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def save_observations(obs: list[dict], folder: Path, tactile: tuple[str, str]) -> None:
    names = [k for k in obs[0] if k not in tactile]
    np.save(folder / "names.npy", np.array(names))
    np.save(folder / "scalars.npy", np.array([[o[k] for k in names] for o in obs], dtype=np.float64))
    for name, key in zip(("left", "right"), tactile, strict=True):
        np.save(folder / f"{name}.npy", np.stack([o[key] for o in obs]))


def baseline_commit(ref: str) -> str:
    """``ref``'s full commit, or an error that names it, before any work is done."""
    found = subprocess.run(
        ["git", "rev-parse", "--verify", f"{ref}^{{commit}}"], cwd=ROOT, capture_output=True, text=True
    )
    if found.returncode:
        raise SystemExit(f"--baseline {ref}: no such commit in {ROOT} (give a commit, tag or branch).")
    return found.stdout.strip()


def baseline_tree(commit: str, into: Path) -> Path:
    """The package as it was at ``commit``, unpacked under ``into``."""
    archive = subprocess.run(
        ["git", "archive", commit, "lerobot_densetact", "lerobot_robot_densetact.py"],
        cwd=ROOT,
        capture_output=True,
    )
    if archive.returncode:
        raise SystemExit(f"git archive {commit}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


class Detector:
    """A child process holding one (tree, configuration) detector."""

    def __init__(self, tree: Path, config: dict, observations_dir: Path):
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), str(HERE)])}
        args = [sys.executable, str(HERE / "bench_detector.py"), "--child", json.dumps(config)]
        self.tree = tree
        self.process = subprocess.Popen(
            [*args, str(observations_dir)], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        self.window_span = self.ask(None)["window_span"]

    def ask(self, command: str | None) -> dict:
        if command is not None:
            self.process.stdin.write(command + "\n")
            self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"the {self.tree} detector exited with status {self.process.wait()}")
        return json.loads(line)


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
    """Stream the trial ``rounds`` times through every (tree, configuration), frame by frame in turns; the
    pooled timings and the checks."""
    with tempfile.TemporaryDirectory(prefix="bench_detector_") as tmp:
        tmp = Path(tmp)
        save_observations(obs, tmp, tactile)
        commit = baseline_commit(ref)
        base = baseline_tree(commit, tmp)
        trees = {"this tree": ROOT, f"baseline {commit[:7]}": base}
        jobs = [
            (tree, name)
            for name, config in CONFIGS.items()
            for tree in trees
            if tree == "this tree" or config["head_every"] == 1
        ]
        print(f"starting {len(jobs)} detectors ...", flush=True)
        detectors = {job: Detector(trees[job[0]], CONFIGS[job[1]], tmp) for job in jobs}
        answers: dict[tuple[str, str], list[list[dict]]] = {job: [] for job in jobs}
        turn = 0
        for r in range(rounds):
            print(
                f"round {r + 1}/{rounds}: {len(obs)} frames, each through {len(jobs)} detectors", flush=True
            )
            for job, detector in detectors.items():
                detector.ask("reset")
                answers[job].append([])
            for i in range(len(obs)):
                order = jobs[turn % len(jobs) :] + jobs[: turn % len(jobs)]
                turn += 1
                for job in order:
                    answers[job][-1].append(detectors[job].ask(str(i)))
        memory = {job: detector.ask("end") for job, detector in detectors.items()}
        for detector in detectors.values():
            detector.process.wait()
    rows = []
    for job, streams in answers.items():
        tree, name = job
        span = detectors[job].window_span
        ms = np.array([a["ms"] for stream in streams for a in stream[warmup:]])
        full = np.array([a["ms"] for stream in streams for a in stream[max(warmup, span) :]])
        ages = np.array([a["age"] for stream in streams for a in stream[warmup:]])
        row = {"tree": tree, "configuration": name, **summarise(ms)}
        row["full_window"] = summarise(full) if full.size else None
        row["age_frames"] = {"min": int(ages.min()), "max": int(ages.max())}
        row["rss_mb"] = memory[job]
        row["meets_goal"] = bool(row["fps"] >= 30.0 and row["p99_ms"] < 33.0)
        rows.append(row)

    def probabilities(job: tuple[str, str]) -> np.ndarray:
        return np.array([[a["p"] for a in stream] for stream in answers[job]])  # (rounds, frames, 4)

    checks = {}
    baseline = next(t for t in trees if t != "this tree")
    for name, config in CONFIGS.items():
        if config["head_every"] == 1:
            diff = np.abs(probabilities(("this tree", name)) - probabilities((baseline, name))).max()
            checks[f"{name}: this tree vs baseline, max |p difference|"] = float(diff)
            continue
        every = next(
            n for n, c in CONFIGS.items() if c["window"] == config["window"] and c["head_every"] == 1
        )
        whole = probabilities(("this tree", every))
        spread = probabilities(("this tree", name))
        ages = np.array([[a["age"] for a in stream] for stream in answers[("this tree", name)]])
        frames = np.arange(ages.shape[1])
        diff = max(np.abs(spread[r] - whole[r][frames - ages[r]]).max() for r in range(rounds))
        checks[f"{name}: vs the whole head on the same window, max |p difference|"] = float(diff)
    return {"baseline": commit, "rounds": rounds, "warmup": warmup, "rows": rows, "checks": checks}


def to_markdown(res: dict) -> str:
    lines = [
        "| configuration | tree | frames | fps | mean ms | p50 ms | p99 ms | max ms | full window: p50 / p99 ms "
        "| estimate's age (frames) | own RSS MB: before / after streaming | 30 Hz, p99 < 33 ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(res["rows"], key=lambda r: (r["configuration"], r["tree"])):
        full = r["full_window"]
        age = r["age_frames"]
        lines.append(
            f"| {r['configuration']} | {r['tree']} | {r['frames']} | {r['fps']:.1f} | {r['mean_ms']:.1f} | "
            f"{r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | "
            + (f"{full['p50_ms']:.1f} / {full['p99_ms']:.1f}" if full else "-")
            + f" | {age['min']}-{age['max']} | {r['rss_mb']['before_streaming']:.0f} / {r['rss_mb']['after_streaming']:.0f} | {'yes' if r['meets_goal'] else 'no'} |"
        )
    lines += ["", "Checks (estimates, frame by frame):", ""]
    lines += [f"- {k}: {v:.2e}" for k, v in res["checks"].items()]
    return "\n".join(lines) + "\n"
