"""The layer gate under LeRobot 0.7's `lerobot-policy-server`, as a user runs it: `densetact
policy-server-config` writes the deployment, the stock server serves it, and the stock `lerobot-rollout
--inference.type=remote` drives the simulated gripper against it over Zenoh on loopback. And what cannot be
served, with LeRobot's reason: the layer classifier itself, and a policy whose preprocessor holds the step."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import LAYER_SIZE, LAYER_TRIAL, free_port, layer_frame_batch

from lerobot_densetact.cli.policy_server_config import run_policy_server
from lerobot_densetact.constants import TACTILE_SENSORS
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.policies.layer_gate import LayerGateConfig, LayerGatePolicy, save_layer_gate
from lerobot_densetact.policies.layer_gate.modeling_layer_gate import SERVED_STEPS
from lerobot_densetact.robots.densetact_gripper import DenseTactGripperConfig
from lerobot_densetact.teleoperators.densetact_rub import DenseTactRubConfig

remote = pytest.importorskip("lerobot.remote_inference", reason="lerobot-policy-server is LeRobot 0.7's")
pytest.importorskip("zenoh", reason="lerobot[remote]'s transport")

ROBOT_FLAGS = [f"--robot.{s}.{k}={v}" for s in TACTILE_SENSORS for k, v in LAYER_SIZE.items()]


@pytest.fixture(scope="module")
def gate_folder(layer_act, layer_detector, tmp_path_factory) -> Path:
    config = LayerGateConfig(
        device="cpu",
        wrapped_path=str(layer_act),
        detector_path=str(layer_detector),
        want_layers=1,
        trial=DenseTactRubConfig(**LAYER_TRIAL),
    )
    return save_layer_gate(config, tmp_path_factory.mktemp("served") / "layer_gate")


def deployment(
    gate_folder: Path, out: Path, endpoint: str = "tcp/127.0.0.1:7447", robot_flags: list[str] = ROBOT_FLAGS
) -> Path:
    """The deployment file, written by the command as a user types it."""
    cmd = [
        str(Path(sys.executable).with_name("densetact")),
        "policy-server-config",
        f"--policy.path={gate_folder}",
        "--robot.port=sim",
        *robot_flags,
        f"--endpoint={endpoint}",
        f"--output_path={out}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"lerobot-policy-server --config_path={out}" in proc.stdout
    return out


def test_a_wrong_policy_path_is_named_before_any_deployment_is_written(layer_detector, tmp_path):
    """A typo, and the classifier's own folder (which cannot be served), each one line and exit status 2."""
    import os

    out = tmp_path / "server.yaml"
    for given, said in (
        (tmp_path / "typo" / "layer_gate", "No layer_gate at"),
        (layer_detector, "holds a 'layer_classifier' policy, not a layer_gate"),
    ):
        proc = subprocess.run(
            [
                str(Path(sys.executable).with_name("densetact")),
                "policy-server-config",
                f"--policy.path={given}",
            ]
            + ["--robot.port=sim", f"--output_path={out}"],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
        )
        assert proc.returncode == 2 and said in proc.stderr, proc.stderr[-2000:]
        assert not out.exists()


def server_config(path: Path):
    import draccus

    return draccus.parse(config_class=remote.ServerConfig, config_path=str(path), args=[])


@pytest.mark.slow
def test_the_deployment_declares_what_lerobots_remote_client_sends(gate_folder, tmp_path):
    """The client refuses a deployment whose features differ from what it would send; what it sends is
    built in LeRobot's rollout from the robot's observation features (every float, every camera)."""
    cfg = server_config(deployment(gate_folder, tmp_path / "server.yaml"))
    from lerobot_densetact.robots.densetact_gripper import DenseTactGripper

    robot_config = DenseTactGripperConfig(port="sim")
    for sensor in TACTILE_SENSORS:
        for key, value in LAYER_SIZE.items():
            setattr(getattr(robot_config, sensor), key, value)
    robot = DenseTactGripper(robot_config)
    floats = [k for k, v in robot.observation_features.items() if v is float]
    by_name = {f.name: f for f in cfg.features}
    assert list(by_name["observation.state"].names) == floats and len(floats) > 4
    for sensor in TACTILE_SENSORS:
        image = by_name[f"observation.images.{sensor}"]
        assert image.kind == "rgb" and image.shape == (LAYER_SIZE["height"], LAYER_SIZE["width"], 3)
    assert list(cfg.action_feature.names) == list(robot.action_features)
    assert Path(cfg.model.repo_or_path) == gate_folder.resolve()


@pytest.mark.slow
def test_the_server_loads_the_gate_and_answers_its_path_ahead_a_call(gate_folder, tmp_path):
    """LeRobot's own deployment loader (what lerobot-policy-server runs before it listens), and a call as
    the server makes it: the next 0.5 s of actions, the open pose in degrees while the trial idles."""
    from lerobot.inference import ObservationSnapshot

    cfg = server_config(deployment(gate_folder, tmp_path / "server.yaml"))
    runner, _ = remote.load_deployment(cfg)
    assert runner.capabilities.prediction_steps == runner.capabilities.execution_steps == SERVED_STEPS
    gate = runner.policy
    assert gate.config.state_names == list(
        next(f for f in cfg.features if f.name == "observation.state").names
    )
    observation = ObservationSnapshot(
        {f.name: np.zeros(f.shape, dtype=f.dtype) for f in cfg.features}, 0.0, "", observation_id="0"
    )
    chunk = runner.predict(observation)
    open_deg = np.degrees(gate.protocol.open_pose)  # the trial idles for its first 0.5 s
    assert chunk.canonical_actions.shape == (SERVED_STEPS, len(open_deg))
    np.testing.assert_allclose(
        chunk.canonical_actions.numpy(), np.tile(open_deg, (SERVED_STEPS, 1)), atol=1e-4
    )


def test_each_chunk_is_the_path_the_next_ticks_then_command(gate_folder):
    """Through the idle and the closing, a chunk's action i is what the tick i ticks later commands (nothing
    changed in between), and each tick feeds the detector once."""
    gate = LayerGatePolicy.from_pretrained(gate_folder)
    now = [0.0]
    gate.clock = lambda: now[0]
    gate.reset()
    chunks, phases = [], []
    for tick in range(30):  # 3 s: idle 0.5 s, closing 2 s, the rub's first 0.5 s
        now[0] = tick / 10
        chunks.append(gate.predict_action_chunk(layer_frame_batch(tick))[0])
        phases.append(gate.phase)
    assert all(c.shape == (SERVED_STEPS, 4) for c in chunks)
    # The tiny detector settles at the rub's first frame: the gate hands over to ACT there.
    handover = phases.index("handover")
    assert phases[:handover] == ["idle"] * 5 + ["closing"] * (handover - 5)
    for tick in range(handover - 1):
        for i in range(1, min(SERVED_STEPS, handover - tick)):
            torch.testing.assert_close(chunks[tick][i], chunks[tick + i][0], atol=1e-4, rtol=0)
    assert len({tuple(c[0].tolist()) for c in chunks[:handover]}) > 15  # the fingers closed, tick by tick
    assert gate.ticks == 30 and gate.estimate.frames == 30


@pytest.mark.slow
def test_frames_of_another_size_than_the_detectors_are_refused_as_the_server_loads(gate_folder, tmp_path):
    small = [f"--robot.{s}.{k}={v // 2}" for s in TACTILE_SENSORS for k, v in LAYER_SIZE.items()]
    cfg = server_config(deployment(gate_folder, tmp_path / "server.yaml", robot_flags=small))
    flags = (
        f"--robot.tactile_left.width={LAYER_SIZE['width']} --robot.tactile_left.height={LAYER_SIZE['height']}"
    )
    with pytest.raises(DenseTactError, match=flags):
        remote.load_deployment(cfg)


def test_a_served_state_without_what_the_gate_reads_is_refused_by_name(gate_folder):
    gate = LayerGatePolicy.from_pretrained(gate_folder)
    with pytest.raises(DenseTactError, match="left_proximal.pos"):
        gate.use_state_names(["left_distal.pos", "right_proximal.pos", "right_distal.pos", "tactile_left.fz"])
    # Every joint there, but more .pos/.vel entries than the wrapped ACT's 4-entry state: it names both.
    names = [
        f"{j}.{q}"
        for j in ("left_proximal", "left_distal", "right_proximal", "right_distal")
        for q in ("pos", "vel")
    ]
    with pytest.raises(DenseTactError, match="state of 4 entries"):
        gate.use_state_names(names)


def test_the_classifier_itself_cannot_be_served(layer_detector, tmp_path):
    """It reads a window of prepared flow (observation delta indices), and LeRobot's chunk runner serves
    only policies of the current observation: the detector, inside the gate, is its live form."""
    from lerobot.inference import FeatureSpec

    cfg = remote.ServerConfig(
        deployment="classifier",
        semantics="densetact_gripper",
        model=remote.configs.ModelConfig(repo_or_path=str(layer_detector), device="cpu"),
        features=[FeatureSpec("observation.state", (16,), "float32", semantics="densetact_gripper")],
        action_feature=FeatureSpec("action", (4,), "float32", semantics="densetact_gripper"),
        zenoh=remote.configs.ZenohConfig(listen_endpoints=["tcp/127.0.0.1:7447"]),
    )
    with pytest.raises(ValueError, match="temporal history"):
        remote.load_deployment(cfg)


@pytest.mark.slow
def test_a_policy_with_the_layer_step_cannot_be_served(layer_act, layer_detector, gate_folder, tmp_path):
    """The server holds a policy to the features it declares, exactly, and the client declares only what the
    robot sends: a policy whose preprocessor makes ``observation.environment_state`` from the images reads
    a feature the robot does not send. The gate gives it to its wrapped policy instead."""
    import shutil

    from lerobot_densetact.processor import add_layer_step

    policy = tmp_path / "act_with_step"
    shutil.copytree(layer_act, policy)
    add_layer_step(policy, layer_detector)
    cfg = server_config(deployment(gate_folder, tmp_path / "server.yaml"))
    cfg.model.repo_or_path = str(policy)
    with pytest.raises(ValueError, match="feature names must exactly match policy input_features"):
        remote.load_deployment(cfg)


@pytest.mark.slow
def test_lerobot_rollout_remote_runs_the_gate_served_by_lerobot_policy_server(gate_folder, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = deployment(gate_folder, tmp_path / "server.yaml", endpoint)
    bin_dir = Path(sys.executable).parent
    with run_policy_server(path, tmp_path / "server.log", ready_timeout_s=180) as server:
        client = subprocess.run(
            [
                str(bin_dir / "lerobot-rollout"),
                "--strategy.type=base",
                "--inference.type=remote",
                "--inference.deployment=layer_gate",
                f"--inference.endpoint={endpoint}",
                "--inference.semantics=densetact_gripper",
                "--robot.type=densetact_gripper",
                "--robot.port=sim",
                "--robot.sim.layers=1",
                *ROBOT_FLAGS,
                "--fps=10",
                "--duration=8",
                "--play_sounds=false",
                "--return_to_initial_position=false",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        client_log = client.stdout + client.stderr
        assert client.returncode == 0, client_log[-6000:]
        assert server.wait_for("Session released", 30), server.log()[-4000:]
        served = server.log()
    assert "Remote rollout admitted" in client_log and "Duration limit reached" in client_log
    phases = [
        p for p in re.findall(r"layer_gate: tick \d+: (\w[\w ]*)", served) if not p.startswith("attempt")
    ]
    assert phases == ["idle", "closing", "rub", "handover"], served[-4000:]
    assert re.search(r"attempt 1: 1 layers \(p [\d.]+, \d+ frames\), as wanted: handing over", served)
    # The wrapped ACT acted on the state the server was sent (16 entries, 4 of them its own): no call failed.
    progress = re.findall(r"Policy progress: .* errors=(\d+)", served)
    assert progress and all(e == "0" for e in progress), served[-4000:]
    rate = re.search(r"the loop (?:runs at|achieves) ([\d.]+) Hz", served)
    print(f"gate called at {rate.group(1) if rate else '?'} Hz under lerobot-policy-server")
