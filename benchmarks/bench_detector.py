"""Streaming-detector benchmark: frames per second and latency of ``LayerDetector.update``, end to end, and
where each frame's time goes (flow, token, head), for every flow method and two model windows.

    .venv/bin/python benchmarks/bench_detector.py          # writes benchmarks/results/detector.json and .md
    .venv/bin/python benchmarks/bench_detector.py --quick  # a smoke run, fewer frames

Input: one simulated trial (``simulate_trial("cloth", 2, 0)``, both sensors at 1024x768, the paper's frame
size), turned frame by frame into the observation dict that ``DenseTactGripper.get_observation()`` returns
("<joint>.pos", "<joint>.current", "tactile_left.fx".."tz" floats, "tactile_left"/"tactile_right" HxWx3 uint8
RGB); the wrench is the simulated image-to-wrench estimate, as the gripper reports it. The trial is streamed
from its start (reset): the first ``--warmup`` frames (the idle phase) are excluded, the rest (closing,
settling, rub) are timed. Nothing the detector computes is cached: every update computes both sensors'
flow from the images, the token and the head.

Models: the paper's window (``LayerClassifierConfig()`` defaults, 200 frames, stride 1) and the demo's
(25 frames, stride 8), with untrained weights (random init; the cost does not depend on the weights), a
policy and preprocessor built as LeRobot builds them (``make_pre_post_processors`` with observation.state
stats). One policy per window serves the four detectors of that window (one per flow method), so the
methods differ only in their flow.

Every (window, flow method, threads) combination is its own detector, and all of them are measured
interleaved: at every frame each takes the same observation, in an order that rotates from frame to frame,
so that the shared machine's load falls on all of them alike and ratios between them are side by side.
Threads: the defaults a user has (``torch.get_num_threads()``, ``cv2.getNumThreads()``) and one thread
(``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``), set before each update. So that a run stays under
about 8 minutes on a loaded machine, each detector has a time budget: it is timed on up to ``--timed``
frames, but leaves the rotation after ``--min-timed`` once its timed updates have taken
``--detector-budget-s`` (the slow ones, far from the floor, get fewer frames; the fast ones all of them);
ratios between two rows are taken on the frames both saw.

Parts are timed inside the same run by instrumenting the detector's own calls (a subclass times
``_token`` and ``_estimate``; the flow computers and the preprocessor are wrapped; forward hooks time the
CNN, the MLPs and the transformer encoder); the remainder of ``update`` is "other". An uninstrumented
detector per window (dis_ultrafast, 1 thread) runs in the same rotation to show what the instrumentation costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import detector_side_by_side as side_by_side
import numpy as np
import torch
from common import RESULTS, provenance, save, written_by
from detector_inputs import HEIGHT, WIDTH, WINDOWS, build_policy, flow_info, observations

import lerobot_robot_densetact  # noqa: F401  (registers the policy with LeRobot, as lerobot-train does)
from lerobot_densetact.constants import (
    STATE_FEATURES,
    TACTILE_LEFT,
    TACTILE_RIGHT,
)
from lerobot_densetact.detector import LayerDetector
from lerobot_densetact.tactile.flow import DEFAULT_FLOW_METHOD, FLOW_METHODS

GOAL = (30.0, 33.0)  # fps at least, p99 ms under
FLOOR = (10.0, 100.0)
UNINSTRUMENTED = "dis_ultrafast, uninstrumented"
ONE_THREAD = "1"
PARTS = ("flow", "preprocessor", "cnn", "mlps", "token_rest", "encoder", "head_rest", "other")


def make_detector(policy, pre, method: str, cls=LayerDetector):
    """A detector of ``policy`` that computes ``method``'s flow (the detector reads the method from the
    checkpoint's flow_info when it is built)."""
    policy.config.flow_info = flow_info(method)
    detector = cls(policy, pre)
    assert detector.flow_method == method
    return detector


# ------------------------------------------------------------------------------------------ instruments


class _Timed:
    """Calls ``inner`` and adds its wall time to ``times[key]``; other attributes pass through."""

    def __init__(self, inner, times: dict, key: str):
        self._inner, self._times, self._key = inner, times, key

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self._inner(*args, **kwargs)
        self._times[self._key] += time.perf_counter() - t0
        return out

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _hook(module: torch.nn.Module, times: dict, key: str) -> None:
    start = []

    def pre(_module, _args):
        start.append(time.perf_counter())

    def post(_module, _args, _out):
        times[key] += time.perf_counter() - start.pop()

    module.register_forward_pre_hook(pre)
    module.register_forward_hook(post)


class TimedDetector(LayerDetector):
    """A LayerDetector whose own calls are timed: ``_token`` (preprocessor, CNN, MLPs inside it), ``_estimate``
    (the transformer encoder inside it) and each sensor's flow computer. ``times`` holds the current frame's
    seconds by part; the model hooks are installed once per policy (see :func:`instrument_policy`)."""

    def __init__(self, policy, preprocessor, times: dict):
        self.times = times
        super().__init__(policy, _Timed(preprocessor, times, "preprocessor"))
        self._flow = {s: _Timed(c, times, "flow") for s, c in self._flow.items()}

    def _token(self, flows, state):
        t0 = time.perf_counter()
        out = super()._token(flows, state)
        self.times["token"] += time.perf_counter() - t0
        return out

    def _estimate(self):
        t0 = time.perf_counter()
        out = super()._estimate()
        self.times["head"] += time.perf_counter() - t0
        return out


def instrument_policy(policy, times: dict) -> None:
    model = policy.model
    _hook(model.flow_net, times, "cnn")
    for name in ("wrench_net", "joint_net"):
        _hook(getattr(model, name), times, "mlps")
    _hook(model.encoder, times, "encoder")


# --------------------------------------------------------------------------------------------- the run


def run_stream(
    obs: list[dict], warmup: int, models: dict, threads: dict, limits: tuple[int, int, float, float]
) -> dict:
    """Stream ``obs`` through every detector, interleaved: per detector the per-frame end-to-end, CPU and
    part milliseconds of the timed frames. ``threads``: label -> (torch threads, OpenCV threads), set
    before each update (switching costs about a microsecond). ``limits``: (max timed, min timed, seconds of
    timed updates per detector, seconds in all): a detector leaves the rotation after max timed frames, or
    after min timed frames once its timed updates have taken its seconds; the stream ends when all have
    left or, once each has min timed frames, when the seconds in all have passed."""
    detectors = {}  # (window, method, threads label) -> detector
    for window, (policy, pre, times) in models.items():
        for label in threads:
            for method in FLOW_METHODS:
                detectors[(window, method, label)] = make_detector(
                    policy, pre, method, lambda p, q, t=times: TimedDetector(p, q, t)
                )
        detectors[(window, UNINSTRUMENTED, ONE_THREAD)] = make_detector(policy, pre, "dis_ultrafast")
    record = {k: {"e2e": [], "cpu": [], **{p: [] for p in PARTS}} for k in detectors}
    max_timed, min_timed, per_detector_s, budget_s = limits
    active = list(detectors)
    spent = dict.fromkeys(detectors, 0.0)
    t_start = time.perf_counter()
    for t, o in enumerate(obs):
        if not active:
            break
        order = active[t % len(active) :] + active[: t % len(active)]
        for key in order:
            d = detectors[key]
            torch.set_num_threads(threads[key[2]][0])
            cv2.setNumThreads(threads[key[2]][1])
            times = getattr(d, "times", None)
            if times is not None:
                times.clear()
            c0 = time.process_time()
            t0 = time.perf_counter()
            estimate = d.update(o)
            e2e = time.perf_counter() - t0
            cpu = time.process_time() - c0
            assert estimate.bridged == 0 and estimate.frames == t + 1
            if t < warmup:
                continue
            rec = record[key]
            rec["e2e"].append(e2e)
            rec["cpu"].append(cpu)
            spent[key] += e2e
            count = len(rec["e2e"])
            if count >= max_timed or (count >= min_timed and spent[key] >= per_detector_s):
                active.remove(key)
            if times is not None:
                parts = {
                    "flow": times["flow"],
                    "preprocessor": times["preprocessor"],
                    "cnn": times["cnn"],
                    "mlps": times["mlps"],
                    "token_rest": times["token"] - times["preprocessor"] - times["cnn"] - times["mlps"],
                    "encoder": times["encoder"],
                    "head_rest": times["head"] - times["encoder"],
                }
                parts["other"] = e2e - times["flow"] - times["token"] - times["head"]
                for p, v in parts.items():
                    rec[p].append(v)
        elapsed = time.perf_counter() - t_start
        if t % 5 == 0 or t == len(obs) - 1:
            print(
                f"    frame {t + 1}/{len(obs)}  ({elapsed:.0f} s, {len(active)} detectors left)", flush=True
            )
        if elapsed > budget_s and all(len(record[k]["e2e"]) >= min_timed for k in active):
            print(f"    the run's {budget_s:g} s passed after frame {t + 1}", flush=True)
            break
    return {k: {p: np.asarray(v) * 1000 for p, v in rec.items()} for k, rec in record.items()}


def head_fill_check(models: dict, reps: int) -> dict:
    """ms of the head (embed_tokens + head) with one valid token and with a full window: the detector pads
    the window to n_frames, so its cost should not depend on how much of the window is seen."""
    out = {}
    for window, (policy, _, _) in models.items():
        model, n = policy.model, policy.config.n_frames
        x = torch.randn(1, n, model.token_dim)
        res = {"one_token": [], "full": []}
        with torch.no_grad():
            for i in range(2 * reps + 2):
                case = ("one_token", "full")[i % 2]
                valid = torch.zeros(1, n, dtype=torch.bool)
                valid[0, : 1 if case == "one_token" else n] = True
                t0 = time.perf_counter()
                model.head(model.embed_tokens(x, valid))
                if i >= 2:
                    res[case].append((time.perf_counter() - t0) * 1000)
        out[window] = {k: float(np.median(v)) for k, v in res.items()}
    return out


def array_equal_ms(obs: list[dict], reps: int = 50) -> float:
    """The detector's repeated-frame check compares a new image with the last one (np.array_equal)."""
    a, b = obs[-2][TACTILE_LEFT], obs[-1][TACTILE_LEFT]
    t0 = time.perf_counter()
    for _ in range(reps):
        np.array_equal(a, b)
    return (time.perf_counter() - t0) / reps * 1000


def cnn_probe(threads: int) -> float:
    """Median ms of one CNN pass (the token's main cost) at ``threads`` torch threads, with an OpenCV
    gray + resize of a 1024x768 frame between passes, as in the detector."""
    torch.set_num_threads(threads)
    img = np.random.default_rng(0).integers(0, 255, (HEIGHT, WIDTH, 3), np.uint8)
    policy, _ = build_policy(25, 8, np.zeros(len(STATE_FEATURES)), np.ones(len(STATE_FEATURES)))
    net, x = policy.model.flow_net, torch.randn(1, 1, 96, 128)
    ms = []
    with torch.no_grad():
        net(x)
        for _ in range(40):
            cv2.resize(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), (512, 384), interpolation=cv2.INTER_AREA)
            t0 = time.perf_counter()
            net(x)
            ms.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ms))


def omp_wait_probe(threads: list[int]) -> dict:
    """:func:`cnn_probe` in a fresh process per setting, with OpenMP's default wait policy and with
    OMP_WAIT_POLICY=PASSIVE (which must be set before the OpenMP runtime starts)."""
    out: dict = {}
    for label, policy in (("default", None), ("OMP_WAIT_POLICY=PASSIVE", "PASSIVE")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if policy:
            env["OMP_WAIT_POLICY"] = policy
        out[label] = {}
        for n in threads:
            proc = subprocess.run(
                [sys.executable, __file__, "--cnn-probe", str(n)], env=env, capture_output=True, text=True
            )
            if proc.returncode:
                raise RuntimeError(f"the CNN probe failed: {proc.stderr[-2000:]}")
            out[label][str(n)] = float(proc.stdout.strip().splitlines()[-1])
    return out


def summarise(rec: dict) -> dict:
    e2e = rec["e2e"]
    mean = float(e2e.mean())
    row = {
        "frames_timed": int(len(e2e)),
        "fps": 1000.0 / mean,
        "mean_ms": mean,
        "p50_ms": float(np.percentile(e2e, 50)),
        "p99_ms": float(np.percentile(e2e, 99)),
        "max_ms": float(e2e.max()),
        "cpu_ms_mean": float(rec["cpu"].mean()),
    }
    if len(rec["flow"]):
        row["parts_mean_ms"] = {p: float(rec[p].mean()) for p in PARTS}
        row["parts_p50_ms"] = {p: float(np.percentile(rec[p], 50)) for p in PARTS}
        row["parts_sum_ms"] = float(sum(rec[p].mean() for p in PARTS if p != "other"))
    row["meets_goal"] = bool(row["fps"] >= GOAL[0] and row["p99_ms"] < GOAL[1])
    row["meets_floor"] = bool(row["fps"] >= FLOOR[0] and row["p99_ms"] < FLOOR[1])
    return row


def verdict(row: dict) -> str:
    return "goal" if row["meets_goal"] else ("floor" if row["meets_floor"] else "neither")


# ------------------------------------------------------------------------------------------------ output


def _token_ms(parts: dict) -> float:
    return sum(parts[k] for k in ("preprocessor", "cnn", "mlps", "token_rest"))


def _head_ms(parts: dict) -> float:
    return parts["encoder"] + parts["head_rest"]


def to_markdown(res: dict) -> str:
    d = res["threads_default"]
    lim = res["limits"]
    lines = [
        "# Streaming detector benchmark",
        "",
        *written_by(res["commands"]),
        "",
        f"Machine: {res['machine']}, shared. Load average (1, 5, 15 min) at start {res['load_start']}, at end "
        f"{res['load_end']}. The run took {res['wall_s']:.0f} s.",
        "",
        f"What was timed: `LayerDetector.update(observation)`, end to end, on {res['frames']['source']}; the "
        "observation dict as `DenseTactGripper.get_observation()` returns it (4 joint positions, 4 currents, "
        f"the left sensor's 6-axis wrench estimate, two {WIDTH}x{HEIGHT}x3 uint8 RGB images). The trial is "
        f"streamed from its start; the first {res['warmup']} frames ({res['frames']['phases_warmup']}) are "
        f"warm-up and excluded, the next ones are timed: up to {lim['max_timed']} a detector "
        f"({res['frames']['phases_timed']}), but a detector leaves the rotation after {lim['min_timed']} "
        f"once its timed updates have taken {lim['detector_budget_s']:g} s, so that the run fits in about 8 "
        f"minutes (the first {lim['min_timed']}, seen by all: {res['frames']['phases_timed_by_all']}). "
        "Both sensors' flow, the token and the head are computed at every frame; nothing is cached.",
        "",
        "Models: **untrained weights** (random init: timing only; the cost does not depend on them), built as "
        "LeRobot builds them (`LayerClassifierPolicy` + `make_pre_post_processors` with observation.state "
        "stats). Paper window: `LayerClassifierConfig()` defaults, 200 frames, stride 1. Demo window: 25 "
        "frames, stride 8 (`densetact demo`).",
        "",
        f"Threads: the defaults a user has are torch {d['torch']} (`torch.get_num_threads()`) and OpenCV "
        f'{d["opencv"]} (`cv2.getNumThreads()`); "1 thread" rows set `torch.set_num_threads(1)` and '
        "`cv2.setNumThreads(1)`. Every (window, method, threads) detector took each frame in turn, in an "
        "order rotating from frame to frame, so that the shared machine's load fell on all of them alike and "
        "ratios between rows are side by side.",
        "",
        f"Goal: {GOAL[0]:g} Hz with p99 under {GOAL[1]:g} ms. Floor: {FLOOR[0]:g} Hz with p99 under "
        f"{FLOOR[1]:g} ms. fps = 1000 / mean ms (frames one after another in one process). p99 is numpy's "
        "interpolated 99th percentile of the row's timed frames: of 150 frames, between the largest two; of "
        "fewer than 100, close to the largest.",
        "",
        "## Verdict",
        "",
        "Goal met by: "
        + _names(res["rows"], "meets_goal")
        + ". Floor met by: "
        + _names(res["rows"], "meets_floor")
        + ". Every other row meets neither.",
        "",
        "## End to end",
        "",
        "| window | flow method | threads | frames timed | fps | mean ms | p50 ms | p99 ms | max ms | "
        "CPU ms/frame | 1 thread / default (mean, same frames) | meets |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        ratio = (
            f"{r['ratio_1_thread_vs_default']:.2f} ({r['ratio_frames']} frames)"
            if "ratio_1_thread_vs_default" in r
            else ""
        )
        lines.append(
            f"| {r['window']} | {r['method']}{' (default)' if r['method'] == DEFAULT_FLOW_METHOD else ''} | "
            f"{r['threads']} | {r['frames_timed']} | {r['fps']:.1f} | {r['mean_ms']:.1f} | {r['p50_ms']:.1f} | "
            f"{r['p99_ms']:.1f} | "
            f"{r['max_ms']:.1f} | {r['cpu_ms_mean']:.1f} | {ratio} | {verdict(r)} |"
        )
    lines += [
        "",
        "CPU ms/frame: this process's CPU time (all its threads) per update.",
        "",
        "## Where the time goes (mean ms per frame)",
        "",
        "flow: both sensors' `FlowComputer` (gray + resize of the new frame, flow, pooling, polar). token: "
        "`_token`, i.e. the preprocessor (LeRobot's pipeline: batch, device, state normalisation), the CNN "
        "(one pass per sensor), the wrench and joint MLPs, and the rest (tensors from numpy, the "
        "concatenation). head: `_estimate`, i.e. the transformer encoder over the window and the rest "
        "(stacking the window's tokens, positional embedding, masked mean, the 160-40-4 head, softmax). other: "
        "the remainder of `update` (input checks, the repeated-frame check, the state vector). The last column "
        "checks that the parts timed inside the run add up to the end-to-end time.",
        "",
        "| window | flow method | threads | end to end | flow | token | (preprocessor | CNN x2 | MLPs | rest) "
        "| head | (encoder | rest) | other | timed parts / end to end |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        p = r["parts_mean_ms"]
        lines.append(
            f"| {r['window']} | {r['method']} | {r['threads']} | {r['mean_ms']:.1f} | {p['flow']:.1f} | "
            f"{_token_ms(p):.1f} | {p['preprocessor']:.2f} | {p['cnn']:.2f} | {p['mlps']:.2f} | "
            f"{p['token_rest']:.2f} | {_head_ms(p):.1f} | {p['encoder']:.2f} | {p['head_rest']:.2f} | "
            f"{p['other']:.2f} | {r['parts_sum_ms'] / r['mean_ms']:.3f} |"
        )
    lines += [""]
    for label, g in res["groups"].items():
        lines.append(
            f"- {label}: token {g['token_ms']:.1f} ms, head {g['head_ms']:.1f} ms a frame (mean over "
            f"the four methods, which share the model); flow "
            + ", ".join(f"{m} {v:.1f}" for m, v in g["flow_ms"].items())
            + " ms."
        )
    lines += [
        f"- The detector's repeated-frame check (`np.array_equal` of a new {WIDTH}x{HEIGHT} RGB frame with the "
        f"last one) costs {res['array_equal_ms']:.2f} ms when they differ (it compares the whole frame); it is "
        'part of "other".',
        "- The head always runs on n_frames tokens with a padding mask, but its cost still depends on how much "
        "of the window is valid; median ms, same process, 1 thread: "
        + "; ".join(
            f"{w}: one valid token {c['one_token']:.1f}, full window {c['full']:.1f}"
            for w, c in res["head_fill_check"].items()
        )
        + f". The timed frames are the trial's first {res['warmup'] + res['timed']}, so no window was ever full "
        "(the paper's holds 200 frames, the demo's spans 193): with a full window, add the difference to the "
        "head's time in the tables.",
        "- Instrumentation: an uninstrumented dis_ultrafast detector at 1 thread ran in the same rotation: "
        + "; ".join(
            f"{w}: {c['uninstrumented_mean_ms']:.2f} ms a frame against {c['instrumented_mean_ms']:.2f} ms "
            "instrumented"
            for w, c in res["instrumentation"].items()
        )
        + ".",
        "- Why the default threads are slow here: torch's OpenMP threads spin-wait after each operation and "
        "fight OpenCV's worker threads and the machine's other load for the 2 cores. Median ms of one CNN "
        "pass with an OpenCV gray + resize between passes, one fresh process per setting (`--cnn-probe`), by "
        "torch threads: "
        + "; ".join(
            f"{k}: " + ", ".join(f"{n} thread(s) {ms:.1f}" for n, ms in v.items())
            for k, v in res["omp_wait_probe"].items()
        )
        + ". Environment of the run: "
        + ", ".join(f"{k}={v}" for k, v in res["env"].items())
        + ".",
        "",
        "## Accuracy",
        "",
        "What each flow method costs in accuracy is **not measured** here: it needs a model trained per method "
        "on a large simulated dataset (another issue's work). For how far each method's flow is from the "
        "paper's (pixel error and correlation of the pooled magnitude, on simulated and real frames) see "
        "[flow.md](flow.md).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--warmup", type=int, default=10, help="frames after reset excluded from the timing")
    ap.add_argument("--timed", type=int, default=150, help="timed frames per detector, at most")
    ap.add_argument("--min-timed", type=int, default=10, help="timed frames per detector, at least")
    ap.add_argument(
        "--detector-budget-s", type=float, default=20.0, help="timed seconds after which a detector may stop"
    )
    ap.add_argument("--budget-s", type=float, default=420.0, help="seconds of streaming in all, about")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 3 warm-up frames, 3 to 6 timed")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--cnn-probe", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--markdown-only", action="store_true", help="rewrite detector.md from detector.json")
    ap.add_argument(
        "--baseline",
        default=None,
        metavar="REF",
        help="instead: this tree's live detector beside commit REF's, side by side (detector_side_by_side.py)",
    )
    ap.add_argument("--rounds", type=int, default=3, help="with --baseline: times the trial is streamed")
    ap.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        side_by_side.child(json.loads(args.child[0]), args.child[1])
        return
    if args.baseline:
        compare_with(args)
        return
    if args.markdown_only:
        res = json.loads((args.out / "detector.json").read_text())
        res["commands"].append(provenance())
        (args.out / "detector.md").write_text(to_markdown(res))
        return
    if args.cnn_probe is not None:
        print(cnn_probe(args.cnn_probe))
        return
    if args.quick:
        args.warmup, args.timed, args.min_timed, args.detector_budget_s = 3, 6, 3, 2.0
    t_all = time.perf_counter()
    load_start = [round(x, 2) for x in os.getloadavg()]
    default = {"torch": torch.get_num_threads(), "opencv": cv2.getNumThreads()}
    threads = {f"default ({default['torch']})": (default["torch"], default["opencv"]), ONE_THREAD: (1, 1)}
    print(f"load average {load_start}; default threads: torch {default['torch']}, OpenCV {default['opencv']}")
    n = args.warmup + args.timed
    print(f"simulating a trial at {WIDTH}x{HEIGHT} ...", flush=True)
    obs, frames = observations(n)
    if len(obs) < n:
        raise SystemExit(f"the trial has {len(obs)} frames, fewer than {n}")
    state = np.array([[o[k] for k in STATE_FEATURES] for o in obs], dtype=np.float32)
    models = {}
    for window, (n_frames, stride) in WINDOWS.items():
        policy, pre = build_policy(n_frames, stride, state.mean(0), state.std(0))
        times: dict = defaultdict(float)
        instrument_policy(policy, times)
        models[window] = (policy, pre, times)
    count = len(models) * (len(threads) * len(FLOW_METHODS) + 1)
    print(f"streaming {n} frames through {count} detectors, interleaved", flush=True)
    limits = (args.timed, args.min_timed, args.detector_budget_s, args.budget_s)
    rec = run_stream(obs, args.warmup, models, threads, limits)
    timed = max(len(r["e2e"]) for r in rec.values())
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    fill = head_fill_check(models, 10)
    torch.set_num_threads(default["torch"])
    cv2.setNumThreads(default["opencv"])
    print("OpenMP wait-policy probe ...", flush=True)
    omp = omp_wait_probe(sorted({default["torch"], 1}, reverse=True))

    rows, groups, instrumentation = [], {}, {}
    for (window, method, label), r in rec.items():
        if method == UNINSTRUMENTED:
            continue
        row = {"window": window, "method": method, "threads": label, **summarise(r)}
        if label == ONE_THREAD:  # side by side: on the frames both rows saw
            base = rec[(window, method, next(iter(threads)))]["e2e"]
            k = min(len(base), len(r["e2e"]))
            row["ratio_1_thread_vs_default"] = float(r["e2e"][:k].mean() / base[:k].mean())
            row["ratio_frames"] = k
        rows.append(row)
    for window in models:
        for label in threads:
            ws = [r for r in rows if r["window"] == window and r["threads"] == label]
            groups[(window, label)] = {
                "token_ms": float(np.mean([_token_ms(r["parts_mean_ms"]) for r in ws])),
                "head_ms": float(np.mean([_head_ms(r["parts_mean_ms"]) for r in ws])),
                "flow_ms": {r["method"]: r["parts_mean_ms"]["flow"] for r in ws},
            }
        instrumentation[window] = {
            "instrumented_mean_ms": float(rec[(window, "dis_ultrafast", ONE_THREAD)]["e2e"].mean()),
            "uninstrumented_mean_ms": float(rec[(window, UNINSTRUMENTED, ONE_THREAD)]["e2e"].mean()),
        }
    phases = frames.pop("phases")
    frames["phases_warmup"] = _count(phases[: args.warmup])
    frames["phases_timed"] = _count(phases[args.warmup : args.warmup + timed])
    frames["phases_timed_by_all"] = _count(
        phases[args.warmup : args.warmup + min(len(r["e2e"]) for r in rec.values())]
    )
    res = {
        "commands": [provenance()],
        "machine": f"{platform.processor() or platform.machine()} ({_cpu_model()}), {os.cpu_count()} cores, "
        f"torch {torch.__version__}, OpenCV {cv2.__version__}",
        "load_start": load_start,
        "load_end": [round(x, 2) for x in os.getloadavg()],
        "threads_default": default,
        "threads": {k: {"torch": a, "opencv": b} for k, (a, b) in threads.items()},
        "frame_size": [WIDTH, HEIGHT],
        "frames": frames,
        "warmup": args.warmup,
        "timed": timed,
        "limits": {
            "max_timed": args.timed,
            "min_timed": args.min_timed,
            "detector_budget_s": args.detector_budget_s,
            "budget_s": args.budget_s,
        },
        "weights": "untrained (random init, torch.manual_seed(0)); timing only",
        "windows": {w: {"n_frames": a, "frame_stride": b} for w, (a, b) in WINDOWS.items()},
        "goal": {"fps_at_least": GOAL[0], "p99_ms_under": GOAL[1]},
        "floor": {"fps_at_least": FLOOR[0], "p99_ms_under": FLOOR[1]},
        "rows": rows,
        "groups": groups,
        "instrumentation": instrumentation,
        "array_equal_ms": array_equal_ms(obs),
        "head_fill_check": fill,
        "omp_wait_probe": omp,
        "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS")},
        "accuracy": "not measured: needs a model trained per flow method on a large simulated dataset; "
        "see benchmarks/results/flow.md for each method's pixel error against the paper's flow",
    }
    res["wall_s"] = time.perf_counter() - t_all

    print()
    print(
        f"{'window':16s} {'method':18s} {'threads':11s} {'fps':>6s} {'p50':>7s} {'p99':>7s}  {'meets':7s} | "
        "flow   token    head   other (mean ms)"
    )
    for r in rows:
        p = r["parts_mean_ms"]
        print(
            f"{r['window']:16s} {r['method']:18s} {r['threads']:11s} {r['fps']:6.1f} {r['p50_ms']:7.1f} "
            f"{r['p99_ms']:7.1f}  {verdict(r):7s} | {p['flow']:6.1f} {_token_ms(p):7.2f} {_head_ms(p):7.2f} "
            f"{p['other']:6.2f}"
        )
    print(
        f"{timed} timed frames; load average start {res['load_start']} end {res['load_end']}; {res['wall_s']:.0f} s"
    )
    out = dict(res, groups={f"{w}, {t} thread(s)": g for (w, t), g in groups.items()})
    save(args.out / "detector", to_markdown(out), out, default=float)
    print(f"wrote {args.out / 'detector.json'} and {args.out / 'detector.md'}")


def compare_with(args: argparse.Namespace) -> None:
    """``--baseline REF``: the live configurations of this tree and of REF side by side, in one run."""
    side_by_side.baseline_commit(args.baseline)  # a wrong REF fails before a minute of simulating
    t_all = time.perf_counter()
    load_start = [round(x, 2) for x in os.getloadavg()]
    print(f"load average {load_start}; simulating a trial at {WIDTH}x{HEIGHT} ...", flush=True)
    obs, frames = observations(10_000)
    res = side_by_side.compare(obs, (TACTILE_LEFT, TACTILE_RIGHT), args.baseline, args.rounds, args.warmup)
    frames.pop("phases")
    res.update(
        commands=[provenance()],
        machine=f"{platform.processor() or platform.machine()} ({_cpu_model()}), {os.cpu_count()} cores, "
        f"torch {torch.__version__}, OpenCV {cv2.__version__}",
        load_start=load_start,
        load_end=[round(x, 2) for x in os.getloadavg()],
        frames=frames,
        wall_s=time.perf_counter() - t_all,
    )
    md = "\n".join(
        [
            "# The live detector beside its baseline, side by side",
            "",
            *written_by(res["commands"]),
            "",
            f"Machine: {res['machine']}. Load average (1, 5, 15 min) at start {res['load_start']}, at end "
            f"{res['load_end']}. The run took {res['wall_s']:.0f} s.",
            "",
            f"What was timed: `LayerDetector.update(observation)`, end to end, on {frames['source']}, every frame "
            f"after the first {res['warmup']}; the observation as `DenseTactGripper.get_observation()` returns "
            "it. Untrained weights (the cost does not depend on them), torch and OpenCV set to one thread each "
            "(this tree's detector computes its two sensors' flows at once, one in a worker thread). Each "
            "(tree, configuration) ran in a process of its own with `PYTHONPATH` at its tree, all of them up at "
            "once and taking each frame in turn, in an order rotating from frame to frame; the trial was "
            f"streamed {res['rounds']} times from a reset, and the frames of all rounds are pooled. The paper's window is full "
            "from frame 200 on: its 'full window' column is those frames alone. Own RSS: a process's anonymous "
            "resident memory (`RssAnon`), without the trial's frames, which it maps from files. Goal: 30 Hz (1000 / mean ms) and p99 "
            "under 33 ms.",
            "",
            side_by_side.to_markdown(res),
        ]
    )
    out = args.out / "detector_side_by_side"
    save(out, md, res, default=float)
    print(md)
    print(f"wrote {out}.json and {out}.md")


def _names(rows: list[dict], key: str) -> str:
    hits = [f"{r['window']}, {r['method']}, {r['threads']} thread(s)" for r in rows if r[key]]
    return "; ".join(hits) if hits else "none"


def _count(items: list[str]) -> str:
    return ", ".join(f"{items.count(p)} {p}" for p in dict.fromkeys(items))


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    main()
