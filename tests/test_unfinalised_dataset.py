"""A dataset whose recording was killed before LeRobot finalised it: the plugin's commands name that, from
the files on disk, instead of the network error LeRobot gives when it goes to the Hub for the missing
episode index."""

import shutil
from pathlib import Path

import pytest
from fixtures.recorded import make_recorded_dataset

from lerobot_densetact.cli.add_layers import AddLayersConfig, add_layers
from lerobot_densetact.cli.evaluate import EvaluateConfig, PolicyRef, evaluate
from lerobot_densetact.cli.options import DatasetRef
from lerobot_densetact.cli.prepare import PrepareConfig, PreparedDatasetRef, prepare
from lerobot_densetact.data.checks import require_finalised
from lerobot_densetact.errors import DenseTactError

NOT_FINALISED = r"was not finalised \(the recording was killed\)"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("unfinalised") / "rec"
    return make_recorded_dataset(root, labels=[("cloth", 1), ("cloth", 2)], frames=3, video=False)


def killed(recorded: Path, where: Path, footer: bool = False, index: bool = False) -> Path:
    """A copy of ``recorded`` as a SIGKILLed lerobot-record leaves it (LeRobot 0.6.1, measured): no
    ``meta/episodes/`` (unless ``index``) and a data file cut before its footer (unless ``footer``)."""
    shutil.copytree(recorded, where)
    if not index:
        shutil.rmtree(where / "meta" / "episodes")
    if not footer:
        for path in (where / "data").glob("*/*.parquet"):
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return where


def test_the_finished_recording_passes(recorded):
    require_finalised(recorded)


@pytest.mark.parametrize(
    "footer, index, what",
    [
        (False, False, "data/chunk-000/file-000.parquet has no parquet footer"),
        (True, False, "meta/episodes/ is missing"),
        (False, True, "data/chunk-000/file-000.parquet has no parquet footer"),
    ],
)
def test_each_command_names_a_killed_recording(recorded, tmp_path, monkeypatch, footer, index, what):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    root = killed(recorded, tmp_path / "killed", footer=footer, index=index)
    ref = DatasetRef("local/recorded", str(root))
    match = f"{NOT_FINALISED}: {what}.*counts 2 saved episode.*new --dataset.root"
    with pytest.raises(DenseTactError, match=match):
        prepare(PrepareConfig(ref, output=PreparedDatasetRef(root=str(tmp_path / "out"))))
    with pytest.raises(DenseTactError, match=match):
        add_layers(AddLayersConfig(dataset=ref, detector_path=str(tmp_path / "no_detector")))
    with pytest.raises(DenseTactError, match=match):
        evaluate(EvaluateConfig(policy=PolicyRef(str(tmp_path / "no_model")), dataset=ref))
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["killed"]  # nothing written, nothing deleted


def test_the_message_is_the_last_line_of_the_command(recorded, tmp_path, capsys):
    from lerobot_densetact.cli.prepare import main

    root = killed(recorded, tmp_path / "killed")
    with pytest.raises(SystemExit) as info:
        main(["--dataset.repo_id=local/recorded", f"--dataset.root={root}"])
    assert info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"densetact prepare: error: The dataset at {root} was not finalised")
