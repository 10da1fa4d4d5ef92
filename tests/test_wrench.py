"""The image-to-wrench estimator: checkpoints round-trip, outputs stay in the calibrated ranges, and bad
checkpoints are named as such."""

import numpy as np
import pytest
import torch

from lerobot_densetact.tactile.wrench import PAPER_WRENCH_RANGES, WrenchEstimator, WrenchEstimatorConfig

SMALL = WrenchEstimatorConfig(input_size=64)


@pytest.fixture(scope="module")
def estimator():
    torch.manual_seed(0)
    return WrenchEstimator(SMALL)


def frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (96, 128, 3), dtype=np.uint8)


def test_preprocess_masks_outside_the_field_of_view(estimator):
    white = np.full((96, 128, 3), 255, np.uint8)
    x = estimator.preprocess(white)
    assert x.shape == (3, 64, 64)
    corner, centre = x[:, 0, 0], x[:, 32, 32]
    assert torch.all(centre > corner)  # the corner of the crop lies outside the dome: black


def test_estimate_is_in_the_calibrated_ranges(estimator):
    wrench = estimator.estimate(frame(1))
    assert wrench.shape == (6,)
    for value, (low, high) in zip(wrench, PAPER_WRENCH_RANGES, strict=True):
        assert low <= value <= high


def test_checkpoint_round_trip_predicts_the_same(estimator, tmp_path):
    estimator.save(tmp_path / "wrench.pt")
    loaded = WrenchEstimator.from_checkpoint(tmp_path / "wrench.pt")
    assert loaded.config.input_size == 64
    np.testing.assert_allclose(loaded.estimate(frame(2)), estimator.estimate(frame(2)), atol=1e-5)


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="No wrench checkpoint"):
        WrenchEstimator.from_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable wrench checkpoint"):
        WrenchEstimator.from_checkpoint(tmp_path / "garbage.pt")
    torch.save({"state_dict": {"layer.weight": torch.zeros(2)}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a DenseNet-161"):
        WrenchEstimator.from_checkpoint(tmp_path / "other.pt")


def test_wrong_image_is_refused(estimator):
    with pytest.raises(ValueError, match="RGB uint8"):
        estimator.preprocess(np.zeros((96, 128), np.float32))
