"""The gate, live: stock `lerobot-rollout` runs the `layer_gate` on the wall-clock simulated gripper with the
demo's own detector, for each true count; how many grasps until it hands over, and why it regrasped.

    .venv/bin/densetact demo --output_dir=outputs/demo          # the detector, by the demo's recipe
    .venv/bin/python benchmarks/bench_gate.py --demo_dir=outputs/demo [--seeds 3] [--workers 3] [--inference both]

1. ``densetact add-layers --rollout_state=true`` on the demo's recorded dataset, then a small ACT
   (``lerobot-train --policy.type=act``, few steps: it only has to act once handed over) on the copy.
2. A gate folder per wanted count (``save_layer_gate``), ``want_layers`` = the stack's true count.
3. For each true count and seed: ``lerobot-rollout --strategy.type=base --policy.path=<gate>
   --robot.type=densetact_gripper --robot.port=sim --robot.sim.layers=<k> --robot.sim.seed=<s> --fps=10``
   for ``--duration`` seconds, the gate's ``--policy.max_attempts``; its log gives each attempt's end
   (a count, a change, no settled estimate), the tick of the handover, and the loop's rate.
4. With ``--inference remote`` (or ``both``, each run both ways): the gate saved once per wanted count,
   ``densetact policy-server-config`` for it, ``lerobot-policy-server --config_path=...``, and the same
   rollout with ``--inference.type=remote`` against it over Zenoh on loopback; the gate's lines are then
   in the server's log.

Results in ``results/<out>.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from common import provenance, written_by

RESULTS = Path(__file__).resolve().parent / "results"
BIN = Path(sys.executable).parent
SIZE = {"width": 128, "height": 96}


def run(cmd: list[str], timeout: float = 1800) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    log = done.stdout + done.stderr
    if done.returncode:
        raise RuntimeError(f"{cmd[0]} failed ({done.returncode}):\n{log[-4000:]}")
    return log


def make_act(demo: Path, work: Path, detector: Path, steps: int) -> Path:
    from lerobot_densetact.cli.options import tracking_off_flag

    recorded = demo / "data" / "cloth_sim"
    layers = work / "cloth_sim_layers"
    if not layers.exists():
        run(
            [
                str(BIN / "densetact"),
                "add-layers",
                "--dataset.repo_id=local/cloth_sim",
                f"--dataset.root={recorded}",
                f"--detector_path={detector}",
                "--rollout_state=true",
                f"--output.root={layers}",
                "--progress=false",
            ]
        )
    act = work / "act"
    model = act / "checkpoints" / "last" / "pretrained_model"
    if not model.exists():
        run(
            [
                str(BIN / "lerobot-train"),
                "--policy.type=act",
                "--dataset.repo_id=local/cloth_sim_layers",
                f"--dataset.root={layers}",
                f"--output_dir={act}",
                f"--steps={steps}",
                "--batch_size=2",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                "--policy.pretrained_backbone_weights=null",
                "--policy.chunk_size=10",
                "--policy.n_action_steps=10",
                "--policy.dim_model=64",
                "--policy.dim_feedforward=128",
                "--policy.n_encoder_layers=1",
                "--policy.n_decoder_layers=1",
                "--num_workers=0",
                "--save_freq=1000000",
                "--log_freq=1000000",
                tracking_off_flag(),
            ]
        )
    return model


ROBOT = [f"--robot.{s}.{k}={v}" for s in ("tactile_left", "tactile_right") for k, v in SIZE.items()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def served(gate: Path, client: list[str], timeout: float) -> str:
    """The server's log (where the gate logs) of ``lerobot-policy-server`` serving ``gate`` while the
    ``client`` command (``lerobot-rollout --inference.type=remote ...``) runs against it."""
    from lerobot_densetact.cli.policy_server_config import (
        PolicyServerConfig,
        PolicyServerPolicy,
        policy_server_config,
        run_policy_server,
    )
    from lerobot_densetact.robots.densetact_gripper import DenseTactGripperConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = DenseTactGripperConfig(port="sim")
    for camera in (robot.tactile_left, robot.tactile_right):
        camera.width, camera.height = SIZE["width"], SIZE["height"]
    config = PolicyServerConfig(
        policy=PolicyServerPolicy(path=str(gate)),
        robot=robot,
        endpoint=endpoint,
        output_path=str(gate.parent / f"{gate.name}_{endpoint.rsplit(':', 1)[1]}.yaml"),
    )
    deployment = policy_server_config(config).path
    log_path = deployment.with_suffix(".log")
    with run_policy_server(deployment, log_path) as server:
        client_log = run([*client, f"--inference.endpoint={endpoint}"], timeout=timeout)
        server.wait_for("Session released", 60)
    return log_path.read_text() + client_log


def rollout(
    gate: Path,
    layers: int,
    seed: int,
    duration: float,
    max_attempts: int,
    remove_at_s: float | None = None,
    inference: str = "local",
) -> dict:
    """One lerobot-rollout of the gate; ``inference="remote"``: ``gate`` is the folder saved for this run's
    wanted count and attempts (a served policy takes no --policy.* flags), served by lerobot-policy-server."""
    want = layers if remove_at_s is None else layers - 1
    cmd = [str(BIN / "lerobot-rollout"), "--strategy.type=base"]
    if inference == "remote":
        cmd += [
            "--inference.type=remote",
            "--inference.deployment=layer_gate",
            "--inference.semantics=densetact_gripper",
        ]
    else:
        cmd += [
            f"--policy.path={gate}",
            f"--policy.want_layers={want}",
            f"--policy.max_attempts={max_attempts}",
            "--device=cpu",
        ]
    cmd += [
        "--robot.type=densetact_gripper",
        "--robot.port=sim",
        f"--robot.sim.layers={layers}",
        f"--robot.sim.seed={seed}",
        *ROBOT,
        "--fps=10",
        f"--duration={duration}",
        "--play_sounds=false",
        "--return_to_initial_position=false",
    ]
    if remove_at_s is not None:
        cmd.append(f"--robot.sim.remove_layer_at_s={remove_at_s:g}")
    start = time.time()
    log = served(gate, cmd, duration + 600) if inference == "remote" else run(cmd, timeout=duration + 600)
    outcomes = re.findall(r"layer_gate: attempt (\d+): (.*)", log)
    ends = [o for o in outcomes if not o[1].startswith("grasp and rub")]
    handed = next((int(a) for a, text in ends if "handing over" in text), None)
    ticks = [int(t) for t, p in re.findall(r"layer_gate: tick (\d+): (\w[\w ]*)", log) if p == "handover"]
    rate = re.search(r"the loop (?:runs at|achieves) ([\d.]+) Hz", log)
    changed = re.search(r"layer_gate: attempt 1: the stack changed mid-rub \(([\d.]+) s into the trial", log)
    return {
        "layers": layers,
        "seed": seed,
        "removed_at_s": remove_at_s,
        "first_attempt_changed_at_s": float(changed.group(1)) if changed else None,
        "handed_over_at_attempt": handed,
        "handover_tick": ticks[0] if ticks else None,
        "gave_up": "gave up after" in log,
        "attempts": max([int(a) for a, _ in outcomes], default=0),
        "outcomes": [f"{a}: {t}" for a, t in ends],
        "inference": inference,
        "rate_said_hz": float(rate.group(1)) if rate else None,
        "seconds": round(time.time() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo_dir", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--work_dir", type=Path, default=None, help="default: <demo_dir>/gate_bench")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--seed_base", type=int, default=60_000)
    parser.add_argument("--max_attempts", type=int, default=3)
    parser.add_argument("--act_steps", type=int, default=20)
    parser.add_argument("--workers", type=int, default=3)
    parser.add_argument("--out", default="gate")
    parser.add_argument(
        "--remove_layer_at_s",
        type=float,
        default=None,
        help="also run each stack of 1-3 sheets with one pulled out this far into the session (its first "
        "attempt's rub), want_layers the count left: does the gate see the change in that attempt?",
    )
    parser.add_argument(
        "--inference",
        choices=("local", "remote", "both"),
        default="local",
        help="remote: served by lerobot-policy-server (densetact policy-server-config), driven by "
        "lerobot-rollout --inference.type=remote over Zenoh on loopback; both: each run both ways",
    )
    args = parser.parse_args()
    from lerobot_densetact.policies.layer_gate import LayerGateConfig, save_layer_gate
    from lerobot_densetact.protocol import PAPER

    t0, load0 = time.time(), os.getloadavg()
    demo = args.demo_dir.resolve()
    work = (args.work_dir or demo / "gate_bench").resolve()
    work.mkdir(parents=True, exist_ok=True)
    detector = demo / "train" / "checkpoints" / "last" / "pretrained_model"
    act = make_act(demo, work, detector, args.act_steps)
    gate = work / "layer_gate"
    save_layer_gate(LayerGateConfig(device="cpu", wrapped_path=str(act), detector_path=str(detector)), gate)
    # A served gate takes no --policy.* flags: a folder for each wanted count, with the attempts in it.
    served_gates = {}
    for want in range(4):
        served_gates[want] = work / "served" / f"want_{want}" / "layer_gate"
        config = LayerGateConfig(
            device="cpu",
            wrapped_path=str(act),
            detector_path=str(detector),
            want_layers=want,
            max_attempts=args.max_attempts,
        )
        save_layer_gate(config, served_gates[want])
    duration = args.max_attempts * PAPER.trial_s + 10
    ways = ("local", "remote") if args.inference == "both" else (args.inference,)
    jobs = [(k, args.seed_base + s, None) for k in range(4) for s in range(args.seeds)]
    if args.remove_layer_at_s is not None:
        jobs += [
            (k, args.seed_base + 1000 + s, args.remove_layer_at_s)
            for k in (1, 2, 3)
            for s in range(args.seeds)
        ]
    jobs = [(*job, way) for job in jobs for way in ways]

    def one(job) -> dict:
        layers, seed, remove_at_s, way = job
        want = layers if remove_at_s is None else layers - 1
        folder = served_gates[want] if way == "remote" else gate
        return rollout(folder, layers, seed, duration, args.max_attempts, remove_at_s, way)

    with ThreadPoolExecutor(args.workers) as pool:
        runs = list(pool.map(one, jobs))
    removals = [r for r in runs if r["removed_at_s"] is not None]
    runs = [r for r in runs if r["removed_at_s"] is None]
    report = {
        "commands": [provenance()],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average_start": [round(v, 2) for v in load0],
        "detector": str(detector),
        "duration_s": duration,
        "runs": runs,
        "removals": removals,
        "seconds": round(time.time() - t0, 1),
    }
    lines = [
        "# The gate under stock lerobot-rollout, live, with the demo's detector"
        + (", beside lerobot-policy-server" if "remote" in ways else ""),
        "",
        *written_by(report["commands"]),
        "",
        f"{report['seconds']:.0f} s on {report['machine']} (load average {load0[0]:.1f} at the start). "
        "`want_layers` = the stack's true "
        f"count, `--policy.max_attempts={args.max_attempts}`, `--fps=10`, frames {SIZE['width']}x{SIZE['height']}, "
        f"the paper's trial ({PAPER.trial_s:g} s an attempt).",
        "",
        "The loop rate is the rate the gate says it is called at: every tick under the local rollout; "
        "under lerobot-policy-server once per round trip (the gate answers 5 actions a call).",
        "",
        "| rollout | true count | handed over | attempts to the handover | handover tick (median) | regrasps: wrong count / changed / unsettled | loop rate |",
        "|---|---|---|---|---|---|---|",
    ]
    for way, k in ((way, k) for way in ways for k in range(4)):
        own = [r for r in runs if r["layers"] == k and r["inference"] == way]
        handed = [r for r in own if r["handed_over_at_attempt"]]
        ends = [o for r in own for o in r["outcomes"] if "handing over" not in o]
        wrong = sum("wanted: releasing" in o for o in ends)
        changed = sum("changed mid-rub" in o for o in ends)
        unsettled = sum("no settled estimate" in o for o in ends)
        attempts = [r["handed_over_at_attempt"] for r in handed]
        ticks = [r["handover_tick"] for r in handed if r["handover_tick"] is not None]
        rates = [r["rate_said_hz"] for r in own if r["rate_said_hz"]]
        lines.append(
            f"| {way} | {k} | {len(handed)}/{len(own)} | {', '.join(map(str, attempts)) or '-'} | "
            f"{int(np.median(ticks)) if ticks else '-'} | {wrong} / {changed} / {unsettled} | "
            f"{', '.join(f'{x:.1f}' for x in rates) if rates else '-'} Hz |"
        )
    lines += ["", "Each run's attempts:", ""]
    lines += [
        f"- {r['inference']}, {r['layers']} layers, seed {r['seed']}: " + "; ".join(r["outcomes"])
        for r in runs
    ]
    if removals:
        seen = [r for r in removals if r["first_attempt_changed_at_s"] is not None]
        lines += [
            "",
            f"## A sheet pulled out {args.remove_layer_at_s:g} s after connecting (the first attempt's rub)",
            "",
            f"The first attempt ended with the change seen in {len(seen)} of {len(removals)} runs "
            "(`want_layers` = the count left). The gate logs the change's time on its own trial clock, which "
            "starts at its first tick after connecting, so it is no measure of the delay (the live and "
            "recorded worlds of `bench_change.py` measure that).",
            "",
        ]
        lines += [
            f"- {r['inference']}, {r['layers']} -> {r['layers'] - 1}, seed {r['seed']}: "
            + (
                f"change seen {r['first_attempt_changed_at_s']:.1f} s into the trial; "
                if r["first_attempt_changed_at_s"] is not None
                else "change not seen in the first attempt; "
            )
            + "; ".join(r["outcomes"])
            for r in removals
        ]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.out}.json").write_text(json.dumps(report, indent=2) + "\n")
    (RESULTS / f"{args.out}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
