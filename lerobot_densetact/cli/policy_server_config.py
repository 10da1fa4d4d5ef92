"""`densetact policy-server-config`: the deployment file that serves the layer gate with `lerobot-policy-server`.

    densetact policy-server-config --policy.path=outputs/layer_gate --robot.port=/dev/ttyACM0 \\
        --output_path=outputs/layer_gate_server.yaml
    lerobot-policy-server --config_path=outputs/layer_gate_server.yaml
    lerobot-rollout --strategy.type=base --inference.type=remote --inference.deployment=layer_gate \\
        --inference.semantics=densetact_gripper --robot.type=densetact_gripper --robot.port=/dev/ttyACM0 --fps=10

LeRobot 0.7's policy server (``lerobot[remote]``) loads a plugin's policy type, but takes nothing from the
checkpoint about what the robot will send: the deployment names every observation feature, its shape and
the order of its entries, and the client refuses a robot that sends anything else. Those follow from the
gripper's configuration (the cameras' sizes, and the state LeRobot's remote client sends: every float the
robot observes, not only the joints' positions that the local ``lerobot-rollout`` gives a policy), so this
writes them from the same ``--robot.*`` flags the rollout will take.

What serving remotely costs the gate (docs/hardware.md, "Remote inference"): the client asks for one chunk
at a time, so the gate, which must see every frame, is called once per round trip rather than once per
tick; each call answers its path over the next 0.5 s, so the robot moves on between calls. The gate says
the rate it is called at; under its trial's 10 Hz the detector bridges the frames it misses. Where the
policy can run beside the robot, the local ``lerobot-rollout`` gives it every frame.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.constants import FPS
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.hub import hub_reference, pretrained_folder
from lerobot_densetact.policies.layer_gate.configuration_layer_gate import LAYER_GATE
from lerobot_densetact.robots.densetact_gripper import DenseTactGripperConfig

# What the deployment and `lerobot-rollout --inference.semantics` must both say.
SEMANTICS = "densetact_gripper"


@dataclass
class PolicyServerPolicy:
    # The layer_gate to serve: its folder (save_layer_gate), or a Hub model repo id owner/name[@revision].
    path: str = ""
    # Where the server runs it.
    device: str = "cpu"


@dataclass
class PolicyServerConfig:
    policy: PolicyServerPolicy = field(default_factory=PolicyServerPolicy)
    # The gripper, with the --robot.* flags lerobot-rollout will be given (--robot.port=... at least): the
    # cameras' sizes set the images' shapes.
    robot: DenseTactGripperConfig | None = None
    # The deployment's name (lerobot-rollout --inference.deployment).
    deployment: str = "layer_gate"
    # Where the server listens (lerobot-rollout --inference.endpoint, whose default this is).
    endpoint: str = "tcp/127.0.0.1:7447"
    # Where to write the deployment (YAML, for lerobot-policy-server --config_path).
    output_path: str = "outputs/layer_gate_server.yaml"


def served_features(robot_config: DenseTactGripperConfig) -> tuple[list[dict], dict]:
    """The observation features LeRobot's remote client sends for this gripper, and its action, as the
    server's ``features`` and ``action_feature`` entries: the state is every float observation in the
    robot's order, each camera an RGB image of its configured size."""
    from lerobot_densetact.robots.densetact_gripper import DenseTactGripper

    robot = DenseTactGripper(robot_config)  # not connected: the features follow from the configuration
    observed = robot.observation_features
    state = [name for name, kind in observed.items() if kind is float]
    features = [
        {"name": f"observation.images.{name}", "shape": list(shape), "dtype": "uint8", "kind": "rgb"}
        for name, shape in observed.items()
        if isinstance(shape, tuple)
    ]
    features.append({"name": "observation.state", "shape": [len(state)], "dtype": "float32", "names": state})
    action = list(robot.action_features)
    action_feature = {"name": "action", "shape": [len(action)], "dtype": "float32", "names": action}
    for feature in (*features, action_feature):
        feature["semantics"] = SEMANTICS
    return features, action_feature


@dataclass
class PolicyServerResult:
    path: Path
    deployment: str
    endpoint: str


def policy_server_config(cfg: PolicyServerConfig) -> PolicyServerResult:
    import yaml

    if not cfg.policy.path:
        raise DenseTactError(
            "--policy.path is required: the layer_gate to serve (its folder, or a Hub model repo id)."
        )
    # Found here, as the server will find it (a folder, or the Hub repo, from the cache or downloaded): a
    # typo fails now, not when the server starts on another machine.
    folder = pretrained_folder(cfg.policy.path, "layer_gate")
    kind = (
        json.loads((folder / "config.json").read_text()).get("type")
        if (folder / "config.json").is_file()
        else None
    )
    if kind != LAYER_GATE:
        raise DenseTactError(
            f"{cfg.policy.path} holds {'no config.json' if kind is None else f'a {kind!r} policy'}, not a "
            f"layer_gate: save one with save_layer_gate (a layer_classifier itself cannot be served: "
            "docs/hardware.md, Remote inference)."
        )
    hub = hub_reference(cfg.policy.path)
    model = (
        {"repo_or_path": str(folder.resolve())}
        if hub is None
        else {"repo_or_path": hub[0], "revision": hub[1]}
    )
    if cfg.robot is None:
        raise DenseTactError(
            "Give the gripper as lerobot-rollout will take it: --robot.port=... (sim for the simulator) and "
            "the same --robot.* flags, which set the images' sizes."
        )
    features, action_feature = served_features(cfg.robot)
    deployment = {
        "deployment": cfg.deployment,
        "semantics": SEMANTICS,
        "robot_type": "densetact_gripper",
        "model": {**model, "device": cfg.policy.device},
        "execution": {"action_fps": FPS},  # the trial's rate, at which the gate's chunks are spaced
        "zenoh": {"listen_endpoints": [cfg.endpoint]},
        "features": features,
        "action_feature": action_feature,
    }
    out = Path(cfg.output_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(deployment, sort_keys=False))
    return PolicyServerResult(out, cfg.deployment, cfg.endpoint)


def summary(result: PolicyServerResult) -> str:
    return (
        f"wrote {result.path}; serve it with\n  lerobot-policy-server --config_path={result.path}\n"
        "and roll out against it, with the same --robot.* flags, with\n"
        "  lerobot-rollout --strategy.type=base --inference.type=remote "
        f"--inference.deployment={result.deployment} --inference.endpoint={result.endpoint} "
        f"--inference.semantics={SEMANTICS} --robot.type=densetact_gripper --robot.port=<port> --fps=10"
    )


# What lerobot-policy-server logs once it listens.
READY = "Policy server ready"


@dataclass
class RunningPolicyServer:
    """A ``lerobot-policy-server`` started by :func:`run_policy_server`: what it logged since it was ready."""

    process: subprocess.Popen
    log_path: Path
    ready_at: int

    def log(self) -> str:
        return self.log_path.read_text()[self.ready_at :]

    def wait_for(self, text: str, timeout_s: float) -> bool:
        """Whether the server logs ``text`` within ``timeout_s``: a session's end ("Session released") comes
        a moment after its client exits."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log():
            if self.process.poll() is not None or time.monotonic() > deadline:
                return False
            time.sleep(0.5)
        return True


@contextmanager
def run_policy_server(
    config_path: Path, log_path: Path, ready_timeout_s: float = 300
) -> Iterator[RunningPolicyServer]:
    """``lerobot-policy-server --config_path=config_path`` running for the block, its output in ``log_path``:
    to try a deployment on one machine before a robot joins it. It loads the gate and imports LeRobot before
    it listens, a minute on a loaded 2-core machine, so this waits for its ready line."""
    server_bin = Path(sys.executable).parent / "lerobot-policy-server"
    with Path(log_path).open("w") as log:
        process = subprocess.Popen([str(server_bin), f"--config_path={config_path}"], stdout=log, stderr=log)
    server = RunningPolicyServer(process, Path(log_path), ready_at=0)
    try:
        if not server.wait_for(READY, ready_timeout_s):
            code = process.poll()
            why = (
                f"exited with code {code}"
                if code is not None
                else f"was not ready in {ready_timeout_s:.0f} s"
            )
            raise DenseTactError(
                f"lerobot-policy-server --config_path={config_path} {why}; its log, {log_path}, ends:\n"
                f"{server.log()[-4000:]}"
            )
        server.ready_at = server.log().index(READY) + len(READY)
        yield server
    finally:
        process.terminate()
        process.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    return run_command("policy-server-config", PolicyServerConfig, policy_server_config, argv, summary)
