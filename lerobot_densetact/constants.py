"""The project's names, in one place, so that code, datasets and docs agree.

Joint order is the motor ID order on the OpenRB-150 bus (IDs 1..4), which is also the column order of the
paper's ``joint_data`` arrays.
"""

JOINTS: tuple[str, ...] = ("left_proximal", "left_distal", "right_proximal", "right_distal")
MOTOR_IDS: dict[str, int] = {name: i + 1 for i, name in enumerate(JOINTS)}

# Sensor names double as camera keys: ``observation.images.tactile_left`` in a recorded dataset.
TACTILE_LEFT = "tactile_left"  # calibrated: its images also give the wrench
TACTILE_RIGHT = "tactile_right"  # uncalibrated: flow only
TACTILE_SENSORS: tuple[str, ...] = (TACTILE_LEFT, TACTILE_RIGHT)
# Every dataset feature key the plugin writes or reads is built here (the images, the flow, the wrench and
# the frame intervals in ``observation.state``), so that a move to LeRobot's ``observation.tactile.*``, once
# released, is one change (docs/architecture.md, "LeRobot's tactile features").
IMAGE_FEATURES: dict[str, str] = {sensor: f"observation.images.{sensor}" for sensor in TACTILE_SENSORS}

WRENCH_AXES: tuple[str, ...] = ("fx", "fy", "fz", "tx", "ty", "tz")  # fx is the sensor's normal
# The grasp's (normal) force is fx, rising as the fingertip presses: the lab's grasp loop judges its stop by
# force.x, the first of its network's six outputs, and counts it reached as fx rises (docs/wrench.md cites the
# lines). The gripper's force stop reads this entry; the simulator's fx is >= 0 pressing (sim.World.wrench).
NORMAL_FORCE_AXIS = WRENCH_AXES.index("fx")
WRENCH_FEATURES: tuple[str, ...] = tuple(f"{TACTILE_LEFT}.{axis}" for axis in WRENCH_AXES)

POSITION_FEATURES: tuple[str, ...] = tuple(f"{joint}.pos" for joint in JOINTS)
CURRENT_FEATURES: tuple[str, ...] = tuple(f"{joint}.current" for joint in JOINTS)
# The state the classifier may read (joints, currents, wrench), in the order the robot reports it first; the
# paper's data (data/paper_npz.py) has exactly these. A recording by the gripper has FRAME_INTERVAL_FEATURES
# after them (RECORDED_STATE_FEATURES): they describe the cameras, not the grasp, so they stay out of this
# tuple, and every reader finds its entries of ``observation.state`` by name, never by its length.
STATE_FEATURES: tuple[str, ...] = POSITION_FEATURES + CURRENT_FEATURES + WRENCH_FEATURES
# Each sensor's time (s) since its previous frame, on the camera's own clock (the driver's buffer timestamp
# on V4L2, the simulated time in simulation): the true interval of the flow between consecutive frames, which
# `densetact prepare` rescales to the nominal 1/fps (tactile.flow.rescale_to_interval). A dict by sensor,
# as FLOW_FEATURES is, because every user looks a sensor's name up.
FRAME_INTERVAL_FEATURES: dict[str, str] = {sensor: f"{sensor}.frame_interval_s" for sensor in TACTILE_SENSORS}
# The names of ``observation.state`` in a recording by the gripper with a wrench model (without one, the
# wrench is left out).
RECORDED_STATE_FEATURES: tuple[str, ...] = STATE_FEATURES + tuple(FRAME_INTERVAL_FEATURES.values())

FLOW_PREFIX = "observation.flow."
FLOW_FEATURES: dict[str, str] = {sensor: f"{FLOW_PREFIX}{sensor}" for sensor in TACTILE_SENSORS}
FLOW_SHAPE: tuple[int, int, int] = (2, 96, 128)  # magnitude, angle; 768x1024 pooled by 8

NUM_CLASSES = 4  # 0, 1, 2 or 3 layers, as in the paper
# The simulator and the labels go to 5: the paper names 4 and 5 as future work (change detection).
MAX_LAYERS = 5

# The paper's joint targets (rad, in JOINTS order): the open pose every trial starts from, and the pose the
# closing moves towards until the force stop ends it.
OPEN_POSE_RAD: tuple[float, float, float, float] = (-0.9, 1.8, 0.9, -1.8)
CLOSE_TARGET_RAD: tuple[float, float, float, float] = (-0.35, 1.8, 0.35, -1.8)
# How far each joint may be sent (rad, in the calibrated joint frame, so the same on every gripper): the
# proximal joints from 0.1 rad past the open pose to straight (0: beyond it the fingers would cross), the
# distal ones 0.3 rad either side of their 1.8 rad pose, which the paper's 0.12 rad rub stays well inside.
JOINT_LIMITS_RAD: dict[str, tuple[float, float]] = {
    "left_proximal": (-1.0, 0.0),
    "left_distal": (1.5, 2.1),
    "right_proximal": (0.0, 1.0),
    "right_distal": (-2.1, -1.5),
}
FPS = 10  # the paper's data rate

# How our commands open datasets' videos. PyAV ships its own FFmpeg; naming it spares every dataset opened
# without system FFmpeg libraries LeRobot's long "torchcodec cannot be loaded" warning. Our code decodes
# videos itself (data.prepare), so nothing is slower for it.
VIDEO_BACKEND = "pyav"

# The layer classifier's inputs (``--policy.inputs``): each sensor's flow magnitude, the left sensor's flow
# direction, the wrench, the joints. Here rather than beside the config, so that checking the flag imports no
# torch (densetact demo checks it before it starts its steps).
CLASSIFIER_INPUTS: tuple[str, ...] = ("flow_left", "flow_right", "flow_angle_left", "wrench", "joints")
