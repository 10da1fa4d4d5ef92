"""Training with the stock ``lerobot-train`` and learning on held-out trials."""

import json
import subprocess

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from prepared_factory import (
    FixtureSpec,
    cached_dataset,
    lerobot_train_command,
    load_windows,
    trained_checkpoint,
)
from safetensors.torch import load_file

from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig, LayerClassifierPolicy
from lerobot_densetact.policies.layer_classifier.model_card import make_model_card
from lerobot_densetact.policies.layer_classifier.modeling_layer_classifier import labels_from_tasks


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return cached_dataset(tmp_path_factory, "small", FixtureSpec(episodes_per_class=3, frames=20))


def test_lerobot_train_saves_a_checkpoint_that_loads_and_predicts(root, tmp_path_factory):
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    model_dir = trained_checkpoint(tmp_path_factory, root)
    log = (model_dir.parents[2] / "train_log.txt").read_text()
    assert "step:6" in log and "n_samples" in log
    policy = LayerClassifierPolicy.from_pretrained(model_dir)
    cfg = policy.config
    split = json.loads((root / "meta" / "split.json").read_text())
    assert cfg.train_episodes == split["train"] and cfg.holdout_episodes == split["test"]
    assert cfg.n_frames == 8 and cfg.dataset_repo_id == "local/small"
    # All saved weights were loaded.
    saved = load_file(model_dir / "model.safetensors")
    state = policy.state_dict()
    assert saved.keys() == state.keys()
    assert all(torch.equal(saved[k], state[k]) for k in saved)
    # The lerobot loading path (make_policy with pretrained_path + saved processors) predicts the same.
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(model_dir))
    batch = pre(load_windows(root, 8, episodes=split["test"]))
    probs = policy.predict_layers(batch)
    cfg2 = LayerClassifierConfig.from_pretrained(model_dir)
    cfg2.pretrained_path = model_dir
    meta = LeRobotDatasetMetadata("local/small", root=root)
    policy2 = make_policy(cfg2, ds_meta=meta).eval()
    assert torch.allclose(policy2.predict_layers(batch), probs, atol=1e-6)
    fresh = LayerClassifierPolicy(LayerClassifierConfig.from_pretrained(model_dir)).eval()
    assert not torch.allclose(fresh.predict_layers(batch), probs, atol=1e-4)
    # The model card beside the weights names the data, inputs and flow method.
    card = (model_dir / "README.md").read_text()
    assert "local/small" in card and "flow_left" in card and "synthetic-fixture" in card
    assert "Not evaluated yet" in card


def test_push_to_hub_flags_parse_and_card_is_generated(root, tmp_path):
    """--policy.push_to_hub/--policy.repo_id behave as in lerobot-train (no push here: no network)."""
    cmd = lerobot_train_command(root, tmp_path / "o", "--steps=0", "--policy.push_to_hub=true")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "'repo_id' argument missing" in proc.stderr + proc.stdout
    assert LayerClassifierConfig(device="cpu").push_to_hub is False  # the default
    cfg = LayerClassifierConfig(
        device="cpu",
        n_frames=4,
        inputs=["wrench"],
        push_to_hub=True,
        repo_id="me/layers",
        flow_info='{"method": "dis_ultrafast"}',
        input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,))},
    )
    policy = LayerClassifierPolicy(cfg)
    # push_model_to_hub saves the card that generate_model_card returns (called with LeRobot's arguments).
    card = str(policy.generate_model_card("me/cloth", "layer_classifier", None, ["x"], cfg=None))
    assert "datasets:\n- me/cloth" in card and "dis_ultrafast" in card and "`wrench`" in card
    results = {"accuracy": 0.5, "n_correct": 1, "n_episodes": 2}
    assert "Test accuracy: **0.5000**" in str(make_model_card(cfg, results=results))


def test_small_model_beats_chance_on_held_out_trials(tmp_path_factory):
    """A small model (fewer CNN channels) trained for 40 steps on 16 trials classifies 16 unseen trials."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    split = {"train": list(range(16)), "test": list(range(16, 32))}  # classes interleaved: 4 + 4 per class
    spec = FixtureSpec(
        episodes_per_class=8, frames=12, close_frames=3, open_frames=1, seed=3, separation=2.0, split=split
    )
    root = cached_dataset(tmp_path_factory, "learn", spec)
    meta = LeRobotDatasetMetadata("local/learn", root=root)
    cfg = LayerClassifierConfig(
        device="cpu",
        n_frames=10,
        flow_channels=[8, 16, 16, 16],
        flow_hidden_dim=32,
        dim_feedforward=64,
        dropout=0.0,
    )
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    assert cfg.holdout_episodes == split["test"]
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    train = [pre(load_windows(root, 10, episodes=split["train"], start=s)) for s in range(3)]
    test = pre(load_windows(root, 10, episodes=split["test"], start=0))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    policy.train()
    g = torch.Generator().manual_seed(0)
    for step in range(40):
        b = train[step % len(train)]
        idx = torch.randperm(16, generator=g)[:8]
        batch = {
            k: v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx]
            for k, v in b.items()
            if isinstance(v, (torch.Tensor, list))
        }
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.7
    policy.eval()
    acc = (policy.predict_layers(test).argmax(-1) == labels_from_tasks(test["task"])).float().mean().item()
    assert acc >= 0.5, acc  # chance is 0.25 on 16 held-out trials (P(>= 8 correct by chance) < 3%)
