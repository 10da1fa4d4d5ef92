"""`densetact find-cameras`: the cameras on this machine, which of them are DenseTacts, and the gripper's flags.

    densetact find-cameras
    densetact find-cameras --output_dir=outputs/my_sensors

LeRobot's ``lerobot-find-cameras`` knows only ``opencv`` and ``realsense`` (LeRobot 0.7.1 names them in its
own script), so it cannot list a plugin's camera type; ``lerobot-find-cameras opencv`` remains the stock
alternative and shows a DenseTact as an OpenCV camera. This command lists the same devices
(:meth:`DenseTactCamera.find_cameras`), reads a frame from each and marks a DenseTact by the dome's circular
field of view found on it, saves that frame per camera as ``lerobot-find-cameras`` does (so that you can
tell the two sensors apart), and prints the ``--robot.tactile_left.index_or_path=...
--robot.tactile_right.index_or_path=...`` flags to pass. Run it with the sensors' LEDs on and nothing
touching the gels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lerobot_densetact.cli.command import run_command
from lerobot_densetact.constants import TACTILE_LEFT, TACTILE_RIGHT

DEFAULT_OUTPUT_DIR = "outputs/captured_images"  # lerobot-find-cameras' default


@dataclass
class FindCamerasConfig:
    # Where to save one frame of each camera (PNG), as lerobot-find-cameras does.
    output_dir: str = DEFAULT_OUTPUT_DIR


@dataclass
class FoundCamera:
    """One camera as the command reports it."""

    id: int | str  # what --robot.<sensor>.index_or_path takes
    name: str
    densetact: bool
    fov: dict[str, float] | None = None  # cx, cy, radius (px), width, height of the frame it was found on
    image: Path | None = None  # the saved frame; None where the device gave no frame


@dataclass
class FindCamerasResult:
    cameras: list[FoundCamera] = field(default_factory=list)
    output_dir: Path = Path(DEFAULT_OUTPUT_DIR)

    @property
    def densetacts(self) -> list[FoundCamera]:
        return [c for c in self.cameras if c.densetact]


def image_name(camera_id: int | str) -> str:
    """The saved frame's file name: ``video0.png`` for ``/dev/video0``, ``camera_0.png`` for index 0."""
    return f"camera_{camera_id}.png" if isinstance(camera_id, int) else f"{Path(str(camera_id)).name}.png"


def save_frame(frame: np.ndarray, path: Path) -> Path:
    """Write an RGB frame as a PNG (lossless, so that it is the frame the field of view was found on)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
        raise OSError(f"Could not write {path}.")
    return path


def find_cameras(cfg: FindCamerasConfig) -> FindCamerasResult:
    """Probe every camera, save its frame, return what was found."""
    from lerobot_densetact.cameras.densetact import DenseTactCamera

    result = FindCamerasResult(output_dir=Path(cfg.output_dir))
    for info in DenseTactCamera.find_cameras(probe=True, frames=True):
        frame = info.get("frame")
        image = None if frame is None else save_frame(frame, result.output_dir / image_name(info["id"]))
        result.cameras.append(
            FoundCamera(
                id=info["id"],
                name=str(info.get("name", info["id"])),
                densetact=bool(info.get("densetact")),
                fov=info.get("fov"),
                image=image,
            )
        )
    return result


def gripper_flags(densetacts: list[FoundCamera]) -> str:
    """The flags that give the gripper its two sensors, in the order found (see :func:`summary`)."""
    sensors = (TACTILE_LEFT, TACTILE_RIGHT)
    return " ".join(f"--robot.{s}.index_or_path={c.id}" for s, c in zip(sensors, densetacts, strict=False))


def describe(camera: FoundCamera) -> str:
    if camera.image is None:
        return "gives no frame (a UVC camera's second node carries metadata; or another program holds it)"
    if not camera.densetact:
        return "no DenseTact dome on its frame"
    fov = camera.fov or {}
    return (
        f"DenseTact: field of view centre ({fov.get('cx')}, {fov.get('cy')}), radius {fov.get('radius')} px "
        f"on a {fov.get('width')}x{fov.get('height')} frame"
    )


def summary(result: FindCamerasResult) -> str:
    """What the user reads: every device, the saved frames, and the flags (or why there are none)."""
    if not result.cameras:
        return (
            "No cameras found. Plug each DenseTact in with its own USB cable (an unpowered hub drops frames), "
            "check that its LEDs are lit, and on Linux that `ls /dev/video*` lists it and your user is in the "
            "`video` group."
        )
    width = max(len(str(c.id)) for c in result.cameras)
    lines = [f"Found {len(result.cameras)} camera(s):"]
    for camera in result.cameras:
        saved = f"  (frame: {camera.image})" if camera.image is not None else ""
        lines.append(f"  {str(camera.id):<{width}}  {describe(camera)}{saved}")
    found = result.densetacts
    lines.append("")
    if not found:
        lines.append(
            "No DenseTact found: none of these frames shows the sensor's lit dome. Check that the sensors' LEDs "
            "are on and nothing touches the gels, look at the saved frames, or pass the devices yourself: "
            "--robot.tactile_left.index_or_path=<id> --robot.tactile_right.index_or_path=<id>."
        )
        return "\n".join(lines)
    lines.append(f"Pass {'them' if len(found) > 1 else 'it'} to the gripper:")
    lines.append(f"  {gripper_flags(found)}")
    if len(found) == 1:
        lines.append(
            f"Only one DenseTact found: plug in the second sensor and run again, or set "
            f"--robot.{TACTILE_RIGHT}.index_or_path yourself."
        )
    else:
        lines.append(
            f"{TACTILE_LEFT} is the calibrated sensor (on motors 1 and 2). To tell the two apart, run this again "
            "while pressing that gel and look at the saved frames; swap the two values if needed."
        )
    if len(found) > 2:
        lines.append(f"{len(found)} DenseTacts found; the gripper uses two: pick them from the list above.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    # WARNING: the command's own output is the listing; OpenCV's and LeRobot's info lines would bury it.
    return run_command(
        "find-cameras", FindCamerasConfig, find_cameras, argv, summary, log_level=logging.WARNING
    )
