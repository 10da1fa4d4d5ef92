"""`densetact demo` checks everything before it deletes or simulates anything (the run itself is checked by
hand in a fresh clone each session: it takes about 18 minutes)."""

import pytest

from lerobot_densetact.cli.demo import MARKER, main


@pytest.fixture
def previous_demo(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / MARKER).touch()
    (out / "model.safetensors").write_text("an earlier demo's model")
    return out


@pytest.mark.parametrize(
    ("flag", "reason"),
    [
        ("--material=wood", "Unknown --material='wood'"),
        ("--flow_method=magic", "Unknown --flow_method='magic'"),
        ("--episodes_per_class=1", "no validation or test trial"),
        ("--steps=0", "--steps must be at least 1"),
    ],
)
def test_bad_arguments_are_refused_before_the_previous_demo_is_touched(previous_demo, capsys, flag, reason):
    with pytest.raises(SystemExit) as info:
        main([f"--output_dir={previous_demo}", "--overwrite=true", flag])
    assert info.value.code == 2
    assert reason in capsys.readouterr().err.strip().splitlines()[-1]
    assert (previous_demo / "model.safetensors").exists()


def test_a_previous_demo_is_kept_unless_overwrite_is_given(previous_demo, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([f"--output_dir={previous_demo}"])
    assert "--overwrite=true" in capsys.readouterr().err
    assert (previous_demo / "model.safetensors").exists()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        main([f"--output_dir={foreign}", "--overwrite=true"])
    assert "was not made by `densetact demo`" in capsys.readouterr().err
    assert (foreign / "notes.txt").exists()
