"""The task-string label: one format, written and parsed in one place."""

import pytest

from lerobot_densetact.constants import MAX_LAYERS
from lerobot_densetact.data.labels import Label, format_task, parse_task


@pytest.mark.parametrize("material", ["cloth", "paper"])
@pytest.mark.parametrize("layers", range(MAX_LAYERS + 1))
def test_format_and_parse_round_trip(material, layers):
    assert parse_task(format_task(material, layers)) == Label(material, layers)


def test_format_reads_as_english():
    assert format_task("cloth", 1) == "1 layer of cloth"
    assert format_task("paper", 3) == "3 layers of paper"


def test_parse_tolerates_case_and_spacing():
    assert parse_task("  2 Layers of Cloth ") == Label("cloth", 2)


@pytest.mark.parametrize("bad", ["pick up the towel", "cloth: 2 layers", "two layers of cloth", ""])
def test_unparseable_task_names_the_format(bad):
    with pytest.raises(ValueError, match="layers of <material>"):
        parse_task(bad)


def test_a_task_that_the_command_line_read_as_yaml_gets_a_hint():
    with pytest.raises(ValueError, match="colon"):
        parse_task({"cloth": "2 layers"})


def test_out_of_range_counts_are_refused_both_ways():
    with pytest.raises(ValueError, match=f"0 to {MAX_LAYERS}"):
        format_task("cloth", MAX_LAYERS + 1)
    with pytest.raises(ValueError, match=f"0 to {MAX_LAYERS}"):
        parse_task(f"{MAX_LAYERS + 1} layers of cloth")
