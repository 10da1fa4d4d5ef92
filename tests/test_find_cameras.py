"""`densetact find-cameras`: no camera is a message, not a crash; with devices it marks the DenseTacts on the
frames they give, saves each frame and prints the gripper's flags.

There is no camera on a CI machine, so the device list and the captures are replaced at the two seams
``DenseTactCamera.find_cameras`` reads through (OpenCV's device listing and ``open_capture``): what runs is
the real probing, field-of-view finding, saving and printing, on frames the simulator renders.
"""

from __future__ import annotations

import glob
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from fixtures.contact import UNDEFORMED

from lerobot_densetact.cameras.densetact import camera_densetact
from lerobot_densetact.cli.find_cameras import main
from lerobot_densetact.cli.main import COMMANDS, usage
from lerobot_densetact.sim.materials import sample_params
from lerobot_densetact.sim.render import SensorRenderer, dome_geometry

W, H = 64, 48


class StillCapture:
    """A ``cv2.VideoCapture`` stand-in giving one RGB frame again and again (None: it opens, gives nothing)."""

    def __init__(self, rgb: np.ndarray | None):
        self.rgb, self.released = rgb, False

    def isOpened(self) -> bool:  # noqa: N802 (cv2's name)
        return not self.released

    def read(self):
        if self.rgb is None:
            return False, None
        return True, cv2.cvtColor(self.rgb, cv2.COLOR_RGB2BGR)

    def release(self) -> None:
        self.released = True


def _devices(monkeypatch, frames: dict[str, np.ndarray | None]) -> dict[str, StillCapture]:
    from lerobot.cameras.opencv import OpenCVCamera

    found = [{"name": f"OpenCV Camera @ {dev}", "type": "OpenCV", "id": dev} for dev in frames]
    monkeypatch.setattr(OpenCVCamera, "find_cameras", staticmethod(lambda: found))
    captures = {dev: StillCapture(rgb) for dev, rgb in frames.items()}
    monkeypatch.setattr(camera_densetact, "open_capture", lambda device: captures[device])
    return captures


def test_no_camera_is_a_clear_message(tmp_path, capsys, monkeypatch):
    if glob.glob("/dev/video*"):  # the machine itself, where it has no camera; else the listing says none
        from lerobot.cameras.opencv import OpenCVCamera

        monkeypatch.setattr(OpenCVCamera, "find_cameras", staticmethod(lambda: []))
    assert main([f"--output_dir={tmp_path / 'images'}"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("No cameras found.") and "/dev/video" in out and "--robot." not in out
    assert not (tmp_path / "images").exists()


@pytest.mark.skipif(bool(glob.glob("/dev/video*")), reason="this machine has video devices to list")
def test_the_densetact_command_exits_0_when_it_finds_no_camera(tmp_path):
    """As typed, through the ``densetact`` console script: finding nothing is an answer, not a failure, so
    a script that runs it goes on."""
    command = [str(Path(sys.executable).with_name("densetact")), "find-cameras", f"--output_dir={tmp_path}"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("No cameras found.")


def test_densetacts_are_marked_their_frames_saved_and_their_flags_printed(tmp_path, capsys, monkeypatch):
    left = SensorRenderer("left", W, H, sample_params(0), 0).render(UNDEFORMED)
    right = SensorRenderer("right", W, H, sample_params(1), 1).render(UNDEFORMED)
    scene = np.full((H, W, 3), 90, np.uint8)  # an ordinary camera: lit, but no dome
    captures = _devices(
        monkeypatch, {"/dev/video0": left, "/dev/video1": None, "/dev/video2": scene, "/dev/video4": right}
    )
    out_dir = tmp_path / "images"
    assert main([f"--output_dir={out_dir}"]) == 0
    out = capsys.readouterr().out
    assert "Found 4 camera(s)" in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  /dev/")}
    assert "DenseTact: field of view" in lines["/dev/video0"] and "DenseTact" in lines["/dev/video4"]
    assert "gives no frame" in lines["/dev/video1"] and "no DenseTact dome" in lines["/dev/video2"]
    centre = re.search(r"centre \(([\d.]+), ([\d.]+)\)", lines["/dev/video0"])
    cx, cy, _ = dome_geometry("left", W, H)
    assert (float(centre[1]), float(centre[2])) == pytest.approx((cx, cy), abs=2)
    flags = "--robot.tactile_left.index_or_path=/dev/video0 --robot.tactile_right.index_or_path=/dev/video4"
    assert f"  {flags}\n" in out
    # one frame per camera that gave one, the very frame the field of view was found on
    assert sorted(p.name for p in out_dir.iterdir()) == ["video0.png", "video2.png", "video4.png"]
    saved = cv2.cvtColor(cv2.imread(str(out_dir / "video0.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(saved, left)
    assert all(c.released for c in captures.values())


def test_only_scene_cameras_say_no_densetact_and_give_no_flags(tmp_path, capsys, monkeypatch):
    _devices(monkeypatch, {"/dev/video0": np.full((H, W, 3), 90, np.uint8)})
    assert main([f"--output_dir={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "No DenseTact found" in out and "index_or_path=/dev/" not in out


def test_usage_lines_up_every_description():
    """The longest name (calibrate-wrench) used to push its description out of the column."""
    rows = [line for line in usage().splitlines() if line.startswith("  ") and line.split()[0] in COMMANDS]
    starts = {len(line) - len(line[2:].split(maxsplit=1)[1]) for line in rows}
    assert len(starts) == 1 and [line.split()[0] for line in rows] == list(COMMANDS)
