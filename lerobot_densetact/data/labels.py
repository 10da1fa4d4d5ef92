"""The episode label: its task string, e.g. ``2 layers of cloth``.

The label travels as LeRobot's task string, never as an observation, so that no model can read it. This
module is the only place that writes or parses it. The format has no colon: LeRobot's command line reads
``--dataset.single_task="cloth: 2 layers"`` as YAML, i.e. as a dict, not as text.
"""

import re
from dataclasses import dataclass

from lerobot_densetact.constants import MAX_LAYERS

_TASK_RE = re.compile(r"^\s*(\d+)\s+layers?\s+of\s+([a-z][a-z0-9_\-]*)\s*$")


@dataclass(frozen=True)
class Label:
    material: str
    layers: int


def format_task(material: str, layers: int) -> str:
    """The task string for ``layers`` layers of ``material``: ``1 layer of cloth``, ``3 layers of paper``."""
    label = Label(material, layers)
    _validate(label, text=f"{material!r}, {layers!r}")
    return f"{layers} layer{'' if layers == 1 else 's'} of {material}"


def parse_task(task: str) -> Label:
    """Parse a task string written by :func:`format_task`; raise a ValueError that shows the format."""
    match = _TASK_RE.match(task.lower()) if isinstance(task, str) else None
    if match is None:
        hint = " (a colon makes LeRobot's command line read it as a dict)" if isinstance(task, dict) else ""
        raise ValueError(
            f"Cannot read a layer label from the task {task!r}{hint}. Expected '<n> layers of <material>', "
            f"for example '2 layers of cloth' or '1 layer of paper' (n from 0 to {MAX_LAYERS})."
        )
    label = Label(match.group(2), int(match.group(1)))
    _validate(label, text=repr(task))
    return label


def _validate(label: Label, text: str) -> None:
    if not re.fullmatch(r"[a-z][a-z0-9_\-]*", str(label.material)):
        raise ValueError(f"Invalid material in {text}: use a lower-case word such as 'cloth' or 'paper'.")
    if not isinstance(label.layers, int) or not 0 <= label.layers <= MAX_LAYERS:
        raise ValueError(f"Invalid layer count in {text}: it must be an integer from 0 to {MAX_LAYERS}.")
