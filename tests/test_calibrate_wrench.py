"""`densetact calibrate-wrench`: a fit on simulated pairs beats predicting the mean on held-out trials, its
checkpoint is what the DenseTact camera loads (``--robot.tactile_left.wrench_checkpoint``), a recorded
dataset pairs with a reference F/T log by timestamp, and bad input gets one line naming the fix."""

import json

import cv2
import numpy as np
import pytest
import torch
from fixtures.recorded import make_recorded_dataset

from lerobot_densetact.cli.calibrate_wrench import (
    CalibrateWrenchConfig,
    calibrate_wrench,
    dataset_pairs,
    main,
)
from lerobot_densetact.cli.options import DatasetRef
from lerobot_densetact.sim.trial import simulate_trial
from lerobot_densetact.tactile.wrench import Cropper, WrenchEstimator, WrenchEstimatorConfig

SIM_FLAGS = ["--sim.trials=4", "--sim.width=128", "--sim.height=96", "--backbone=tiny_cnn", "--input_size=48"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("wrench") / "wrench.safetensors"
    flags = [*SIM_FLAGS, "--epochs=8", "--lr=3e-3", f"--output_path={out}", "--progress=false"]
    assert main(flags) == 0
    return out


def test_fit_on_simulated_trials_beats_the_mean_on_held_out_trials(fitted):
    report = json.loads(fitted.with_name(fitted.name + ".json").read_text())
    assert report["backbone"] == "tiny_cnn" and report["input_size"] == 48
    assert report["val_episodes"] and not set(report["val_episodes"]) & set(report["train_episodes"])
    errors = {e["axis"]: e for e in report["held_out"]}
    assert errors["fx"]["rmse"] < 0.4 * errors["fx"]["mean_rmse"], errors["fx"]
    assert 0 < errors["fx"]["fraction_of_range"] < 0.15
    assert errors["fz"]["fraction_of_range"] is None  # the simulator's fz is always 0: no range


def test_the_checkpoint_is_what_the_camera_loads(fitted, monkeypatch):
    from lerobot_densetact.cameras.densetact import camera_densetact
    from lerobot_densetact.cameras.densetact.configuration_densetact import DenseTactCameraConfig

    rgb = simulate_trial("cloth", 2, 9, width=128, height=96, render=True).image_left[120]

    class FakeCapture:  # a V4L2 device that gives one simulated frame and takes every setting
        def __init__(self, *args):
            self.props = {cv2.CAP_PROP_FRAME_WIDTH: 128, cv2.CAP_PROP_FRAME_HEIGHT: 96}

        def isOpened(self):
            return True

        def set(self, prop, value):
            self.props[prop] = value
            return True

        def get(self, prop):
            return self.props.get(prop, 0)

        def read(self):
            return True, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)

        def release(self):
            pass

    monkeypatch.setattr(camera_densetact.cv2, "VideoCapture", FakeCapture)
    config = DenseTactCameraConfig(index_or_path=0, width=128, height=96, wrench_checkpoint=fitted)
    camera = camera_densetact.DenseTactCamera(config)
    camera.connect(warmup=False)
    try:
        frame, wrench = camera.async_read_with_wrench(timeout_ms=5000)
    finally:
        camera.disconnect()
    np.testing.assert_array_equal(frame, rgb)
    np.testing.assert_array_equal(wrench, WrenchEstimator.from_checkpoint(fitted).estimate(rgb))
    assert wrench[0] > 0.3  # a rub frame: the gel is pressed


def test_convert_writes_a_checkpoint_that_loads_the_same(fitted, tmp_path, capsys):
    out = tmp_path / "converted.pt"
    assert main([f"--convert={fitted}", f"--output_path={out}"]) == 0
    assert "Converted" in capsys.readouterr().out
    torch.load(out, weights_only=True)
    frame = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    np.testing.assert_array_equal(
        WrenchEstimator.from_checkpoint(out).estimate(frame),
        WrenchEstimator.from_checkpoint(fitted).estimate(frame),
    )


def ft(t: np.ndarray, ep: int) -> np.ndarray:
    """The reference wrench the test's F/T log holds at time t of episode ep."""
    return np.stack([np.sin(t + ep), np.cos(t), t, 0.01 * t, -0.01 * t, 0.001 * ep + 0 * t], axis=1)


def test_a_recorded_dataset_pairs_with_a_reference_log_by_timestamp(tmp_path):
    root = make_recorded_dataset(
        tmp_path / "rec", labels=[("cloth", 0), ("cloth", 1)], frames=20, video=False
    )
    log_t = np.arange(0, 1.9 + 1e-9, 0.005)  # 200 Hz
    rows = []
    for ep, end in ((0, 1.9), (1, 1.0)):  # episode 1's log stops at 1.0 s: its last 9 frames have no pair
        t = log_t[log_t <= end + 1e-9]
        rows += [[ep, ti, *w] for ti, w in zip(t, ft(t, ep), strict=True)]
    log = tmp_path / "ft.csv"
    np.savetxt(
        log, np.asarray(rows), delimiter=",", header="episode_index,timestamp,fx,fy,fz,tx,ty,tz", comments=""
    )
    cfg = CalibrateWrenchConfig(
        dataset=DatasetRef("local/recorded", str(root)),
        reference_log=str(log),
        backbone="tiny_cnn",
        input_size=32,
        epochs=1,
        fov=[512.0, 384.0, 300.0],
        output_path=str(tmp_path / "w.pt"),
        progress=False,
    )
    crops, wrenches, episodes, where = dataset_pairs(cfg, Cropper(WrenchEstimatorConfig(input_size=32)))
    assert where["paired_frames"] == 31 and where["unpaired_frames"] == 9
    frame_t = np.arange(20) / 10.0
    np.testing.assert_allclose(wrenches[:20], ft(frame_t, 0), atol=1e-5)
    np.testing.assert_allclose(wrenches[20:], ft(frame_t[:11], 1), atol=1e-5)
    assert crops.shape == (31, 32, 32, 3) and list(episodes) == [0] * 20 + [1] * 11
    result = calibrate_wrench(cfg)  # the auto source is the dataset
    assert result.report["pairs"]["source"] == "dataset" and result.report["val_frames"] in (20, 11)
    assert WrenchEstimator.from_checkpoint(result.checkpoint).config.fov == (512.0, 384.0, 300.0)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--backbone=vgg99"], "Unknown wrench backbone 'vgg99'"),
        (["--source=dataset"], "needs --dataset.repo_id"),
        (["--dataset.repo_id=x/y", "--dataset.root={tmp}/nothing"], "needs --reference_log"),
        (["--sim.trials=1"], "at least 2"),
        (["--fov=[512,384]"], "--fov must be [cx, cy, radius]"),
        (["--output_path={tmp}/exists.pt"], "exists: pass --overwrite=true"),
        (["--convert={tmp}/exists.pt", "--output_path={tmp}/new.pt"], "is corrupt"),
    ],
)
def test_bad_input_is_one_line_naming_the_fix(flags, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default --output is relative
    (tmp_path / "exists.pt").write_bytes(b"junk")
    with pytest.raises(SystemExit) as exit_info:
        main([f.format(tmp=tmp_path) for f in flags])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("densetact calibrate-wrench: error:") and message in err and "\n" not in err


def test_help_lists_the_flags(capsys):
    with pytest.raises(
        SystemExit
    ) as exit_info:  # argparse expands '%' in the help: a comment's '10%' broke it
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--backbone" in out and "--reference_log" in out and "--sim.trials" in out
