"""The DenseTact camera on hardware: V4L2 controls read back, the reference frame, the field of view and
the frames' capture times.

There is no camera here, so the V4L2 side runs against ``FakeCapture``, a small stand-in for
``cv2.VideoCapture`` (``set``/``get``/``read``/``isOpened``/``release``) that can refuse a control the way a
UVC camera does (the value reads back as something else, or ``set`` fails) and that stamps its frames as a
driver does (``CAP_PROP_POS_MSEC``). It is the seam the camera offers for this (``V4L2FrameSource(...,
capture=)`` and ``camera_densetact.open_capture``); everything above it is the code that runs on hardware.
Its frames are the simulator's renders, whose circle the renderer knows.
"""

from __future__ import annotations

import json
import logging
import time

import cv2
import numpy as np
import pytest
from fixtures.contact import UNDEFORMED

from lerobot_densetact.cameras.densetact import (
    ControlRefused,
    DenseTactCamera,
    DenseTactCameraConfig,
    V4L2FrameSource,
    camera_densetact,
)
from lerobot_densetact.sim.materials import sample_params
from lerobot_densetact.sim.render import SensorRenderer, dome_geometry
from lerobot_densetact.tactile.fov import fov_fpath, load_fovs

W, H, FPS = 320, 240, 30
FRAME_PERIOD_MS = 33.366  # what a "30 fps" UVC camera really gives (29.97 fps): not the asked-for 1/30 s


class FakeCapture:
    """A ``cv2.VideoCapture`` stand-in: remembers what is set, reads it back, except for ``refuse``
    ({prop: value it reads back instead}) and ``set_fails`` (props whose ``set`` returns False)."""

    def __init__(self, frame=None, refuse=None, set_fails=(), stamps=True, side="left"):
        self.props: dict[int, float] = {}
        self.order: list[int] = []
        self.refuse, self.set_fails, self.stamps = dict(refuse or {}), set(set_fails), stamps
        self.renderer = SensorRenderer(side, W, H, sample_params(0), 0) if frame is None else None
        self.frame = frame
        self.count = 0
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802 (cv2's name)
        return not self.released

    def release(self) -> None:
        self.released = True

    def set(self, prop: int, value: float) -> bool:
        self.order.append(prop)
        if prop in self.set_fails:
            return False
        self.props[prop] = self.refuse.get(prop, float(value))
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:  # the driver's buffer timestamp of the frame read last
            return 5_000.0 + FRAME_PERIOD_MS * self.count if self.stamps else 0.0
        return self.props.get(prop, 0.0)

    def read(self):
        if self.released:
            return False, None
        time.sleep(0.004)  # a real camera paces the reader; the stamps above do not depend on this
        self.count += 1
        rgb = self.renderer.render(UNDEFORMED) if self.frame is None else self.frame
        return True, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


def config(**kw) -> DenseTactCameraConfig:
    return DenseTactCameraConfig(
        **({"index_or_path": 2, "width": W, "height": H, "fps": FPS, "warmup_s": 0.1} | kw)
    )


def test_the_sensor_controls_are_set_in_order_and_read_back():
    capture = FakeCapture()
    source = V4L2FrameSource(config(), name="tactile_left", capture=capture)
    assert source.readback == {
        "CAP_PROP_FOURCC": "MJPG",
        "CAP_PROP_FRAME_WIDTH": W,
        "CAP_PROP_FRAME_HEIGHT": H,
        "CAP_PROP_FPS": FPS,
        "CAP_PROP_AUTO_EXPOSURE": 1,  # V4L2's manual mode
        "CAP_PROP_EXPOSURE": 150,
        "CAP_PROP_AUTO_WB": 0,
        "CAP_PROP_WB_TEMPERATURE": 4600,
    }
    # the format before the size, manual mode before the exposure time, auto WB off before the temperature
    order = capture.order
    assert (
        order.index(cv2.CAP_PROP_FOURCC)
        < order.index(cv2.CAP_PROP_FRAME_WIDTH)
        < order.index(cv2.CAP_PROP_FPS)
    )
    assert order.index(cv2.CAP_PROP_AUTO_EXPOSURE) < order.index(cv2.CAP_PROP_EXPOSURE)
    assert order.index(cv2.CAP_PROP_AUTO_WB) < order.index(cv2.CAP_PROP_WB_TEMPERATURE)


def test_null_exposure_and_white_balance_leave_the_camera_its_own():
    capture = FakeCapture()
    V4L2FrameSource(config(exposure=None, white_balance=None), capture=capture)
    untouched = {
        cv2.CAP_PROP_AUTO_EXPOSURE,
        cv2.CAP_PROP_EXPOSURE,
        cv2.CAP_PROP_AUTO_WB,
        cv2.CAP_PROP_WB_TEMPERATURE,
    }
    assert not untouched & set(capture.order)


@pytest.mark.parametrize(
    "refuse, set_fails, message, fix",
    [
        (
            {cv2.CAP_PROP_EXPOSURE: 0.0},
            (),
            "refused CAP_PROP_EXPOSURE=150 (it reads back 0)",
            "--robot.tactile_left.exposure",
        ),
        (
            {},
            (cv2.CAP_PROP_AUTO_WB,),
            "refused CAP_PROP_AUTO_WB=0 (it reads back 0; setting it failed)",
            "white_balance=null",
        ),
        (
            {cv2.CAP_PROP_WB_TEMPERATURE: 6500.0},
            (),
            "refused CAP_PROP_WB_TEMPERATURE=4600 (it reads back 6500)",
            "--list-ctrls",
        ),
        (
            {cv2.CAP_PROP_FPS: 15.0},
            (),
            "refused CAP_PROP_FPS=30 (it reads back 15)",
            "--robot.tactile_left.fps",
        ),
        (
            {cv2.CAP_PROP_FOURCC: cv2.VideoWriter_fourcc(*"YUYV")},
            (),
            "refused CAP_PROP_FOURCC=MJPG (it reads back 'YUYV')",
            "only as MJPG",
        ),
        (
            {cv2.CAP_PROP_FRAME_WIDTH: 640.0},
            (),
            "refused CAP_PROP_FRAME_WIDTH=320 (it reads back 640)",
            "--list-formats-ext",
        ),
        (
            {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0},
            (),
            "refused CAP_PROP_AUTO_EXPOSURE=1 (it reads back 3)",
            "no manual exposure",
        ),
    ],
    ids=["exposure", "auto_wb", "wb_temperature", "fps", "fourcc", "width", "auto_exposure"],
)
def test_a_refused_control_names_it_both_values_and_the_fix(refuse, set_fails, message, fix):
    capture = FakeCapture(refuse=refuse, set_fails=set_fails)
    with pytest.raises(ControlRefused) as err:
        V4L2FrameSource(config(), name="tactile_left", capture=capture)
    assert str(err.value).startswith(f"DenseTact camera tactile_left (2) {message}: ")
    assert fix in str(err.value)
    assert capture.released  # the device is free for the next try


def test_a_refused_control_stops_the_connect(tmp_path):
    capture = FakeCapture(refuse={cv2.CAP_PROP_EXPOSURE: 0.0})
    camera = DenseTactCamera(config(), name="tactile_left")
    camera_open = camera_densetact.open_capture
    camera_densetact.open_capture = lambda _device: capture
    try:
        with pytest.raises(ControlRefused, match="CAP_PROP_EXPOSURE=150"):
            camera.connect()
    finally:
        camera_densetact.open_capture = camera_open
    assert not camera.is_connected and capture.released


def _connected(capture: FakeCapture, **kw) -> DenseTactCamera:
    camera = DenseTactCamera(
        config(**kw), V4L2FrameSource(config(**kw), "tactile_left", capture), "tactile_left"
    )
    camera.connect()
    return camera


def test_connect_keeps_a_reference_frame_and_finds_and_stores_the_field_of_view(tmp_path):
    fov_file = fov_fpath(tmp_path / "lab_gripper.json")
    camera = _connected(FakeCapture(), fov_file=fov_file)
    try:
        assert camera.reference_frame is not None and camera.reference_frame.shape == (H, W, 3)
        assert camera.reference_frame is not camera.latest_frame  # a copy, kept
        cx, cy, r = dome_geometry("left", W, H)
        assert camera.fov_source == "found"
        assert (camera.fov.cx, camera.fov.cy) == pytest.approx((cx, cy), abs=2.0)
        assert camera.fov.radius == pytest.approx(r, rel=0.03)
        stored = load_fovs(fov_file)["tactile_left"]
        assert (stored.cx, stored.cy, stored.radius) == pytest.approx(
            (camera.fov.cx, camera.fov.cy, camera.fov.radius), abs=0.01
        )
    finally:
        camera.disconnect()
    # the next connect takes the stored circle, not a new estimate
    entry = json.loads(fov_file.read_text())
    entry["sensors"]["tactile_left"]["cx"] = 150.0
    fov_file.write_text(json.dumps(entry))
    camera = _connected(FakeCapture(), fov_file=fov_file)
    try:
        assert camera.fov_source == "stored" and camera.fov.cx == 150.0
    finally:
        camera.disconnect()


def test_a_given_field_of_view_wins_and_is_saved_as_given(tmp_path):
    fov_file = tmp_path / "g.densetact.json"
    camera = _connected(FakeCapture(), fov=(160.0, 130.0, 100.0), fov_file=fov_file)
    try:
        assert camera.fov_source == "given" and (camera.fov.cx, camera.fov.radius) == (160.0, 100.0)
    finally:
        camera.disconnect()
    assert json.loads(fov_file.read_text())["sensors"]["tactile_left"]["source"] == "given"


def test_no_dome_on_the_reference_falls_back_to_the_paper_circle_and_saves_nothing(tmp_path, caplog):
    flat = np.random.default_rng(0).integers(100, 140, size=(H, W, 3), dtype=np.uint8)  # lit, but no dome
    fov_file = tmp_path / "g.densetact.json"
    with caplog.at_level(logging.WARNING):
        camera = _connected(FakeCapture(frame=flat), fov_file=fov_file)
    try:
        assert camera.fov_source == "default" and camera.fov.radius == pytest.approx(314 * H / 768)
        assert "fov=(cx, cy, radius)" in caplog.text
    finally:
        camera.disconnect()
    assert not fov_file.exists()


def test_frames_carry_the_drivers_capture_times():
    """Flow needs the true interval between frames: the driver's stamps, not the arrival times."""
    camera = _connected(FakeCapture())
    try:
        intervals = []
        for _ in range(5):
            camera.read()
            intervals.append(camera.frame_interval_s)
        assert camera.source.clock == "driver"
        # whole numbers of the camera's true period (a frame the reader skipped makes two): the driver's
        # stamps, where arrival times would scatter with the reader thread's timing. Whole to 1e-4: a stamp
        # difference divided by the period can land a float's width under a whole number (0.9999999999).
        periods = np.array(intervals) / (FRAME_PERIOD_MS / 1000)
        assert np.all(np.round(periods) >= 1) and np.allclose(periods, np.round(periods), atol=1e-4)
        assert 1 in np.round(periods)
        assert camera.reference_capture_s is not None and camera.frame_capture_s > camera.reference_capture_s
    finally:
        camera.disconnect()


def test_without_driver_stamps_frames_are_stamped_on_arrival():
    camera = _connected(FakeCapture(stamps=False))
    try:
        camera.read()
        before = time.monotonic()
        camera.read()
        assert camera.source.clock == "monotonic"
        assert 0 < camera.frame_interval_s < 1.0 and camera.frame_capture_s >= before - 1.0
    finally:
        camera.disconnect()


def test_find_cameras_marks_the_densetacts(monkeypatch):
    """`lerobot-find-cameras` (LeRobot 0.7.1) lists only opencv and realsense cameras; a DenseTact shows up
    there as an OpenCV camera. `DenseTactCamera.find_cameras` lists the same ones and says which is one."""
    from lerobot.cameras.opencv import OpenCVCamera

    found = [{"name": "OpenCV Camera @ /dev/video0", "type": "OpenCV", "id": "/dev/video0"}]
    found += [{"name": "OpenCV Camera @ /dev/video4", "type": "OpenCV", "id": "/dev/video4"}]
    monkeypatch.setattr(OpenCVCamera, "find_cameras", staticmethod(lambda: found))
    scene = np.full((H, W, 3), 90, np.uint8)  # an ordinary scene camera
    captures = {"/dev/video0": FakeCapture(), "/dev/video4": FakeCapture(frame=scene)}
    monkeypatch.setattr(camera_densetact, "open_capture", lambda device: captures[device])
    cameras = DenseTactCamera.find_cameras()
    assert [c["densetact"] for c in cameras] == [True, False]
    cx, cy, _ = dome_geometry("left", W, H)
    assert cameras[0]["fov"]["cx"] == pytest.approx(cx, abs=2) and cameras[0]["fov"]["width"] == W
    assert all(c.released for c in captures.values())
    assert "densetact" not in DenseTactCamera.find_cameras(probe=False)[0]


@pytest.mark.lerobot_api
def test_the_simulated_gripper_finds_and_stores_both_fields_of_view(tmp_path):
    """The same connect in the gripper, on the simulator's frames: each sensor's own circle, one file."""
    from lerobot_densetact.robots.densetact_gripper import (
        DenseTactGripper,
        DenseTactGripperConfig,
        DenseTactSimConfig,
    )

    fov_file = fov_fpath(tmp_path / "calibration" / "sim_gripper.json")
    sensor = {"width": 128, "height": 96, "fps": 10, "fov_file": fov_file}
    robot = DenseTactGripper(
        DenseTactGripperConfig(
            port="sim",
            calibration_dir=tmp_path / "calibration",
            tactile_left=DenseTactCameraConfig(**sensor),
            tactile_right=DenseTactCameraConfig(**sensor),
            sim=DenseTactSimConfig(lockstep=True),
        )
    )
    robot.connect()
    try:
        for name, side in (("tactile_left", "left"), ("tactile_right", "right")):
            camera = robot.cameras[name]
            assert camera.reference_frame is not None and camera.fov_source == "found"
            cx, cy, r = dome_geometry(side, 128, 96)
            assert (camera.fov.cx, camera.fov.cy) == pytest.approx((cx, cy), abs=1.5)
            assert camera.fov.radius == pytest.approx(r, rel=0.05)
        assert set(load_fovs(fov_file)) == {"tactile_left", "tactile_right"}
    finally:
        robot.disconnect()
