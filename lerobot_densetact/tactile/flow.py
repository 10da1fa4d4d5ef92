"""Dense optical flow of DenseTact images, pooled to the paper's (2, 96, 128) magnitude/angle maps.

Plain numpy/OpenCV; nothing here knows about LeRobot.

Conventions (shared by every method, so that datasets made at different resolutions agree):

- Flow is expressed in pixels of the paper's 1024x768 image (:data:`REFERENCE_SIZE`). A method that
  computes at another size scales its vectors by ``1024 / width`` (x) and ``768 / height`` (y).
- Pooling to 128x96 is a block mean (``cv2.resize(..., INTER_AREA)``). Every method but the faithful one
  pools the vectors (dx, dy) and only then converts them to magnitude and angle (:func:`pool_vectors`,
  :func:`vectors_to_polar`): averaging angles is wrong at the 2*pi wrap. The faithful ``farneback`` pools as
  the paper's code does, the block mean of each pixel's magnitude and raw angle (:func:`pool_polar`), so
  that its maps are those the paper's model read; docs/flow.md measures the difference on real frames.
- The angle is ``atan2(dy, dx)`` in radians in ``[0, 2*pi)`` (OpenCV's ``cartToPolar``) in image
  coordinates (x right, y down). Where the pooled magnitude is 0 the angle is 0.
- Frame 0 of a sequence has zero flow (no previous frame).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

REFERENCE_SIZE: tuple[int, int] = (1024, 768)  # (width, height) of the paper's frames; flow units
POOLED_SIZE: tuple[int, int] = (128, 96)  # (width, height) of the pooled maps; 1024x768 pooled by 8
FLOW_UNITS = "pixels of a 1024x768 image per frame"
ANGLE_UNITS = "radians in [0, 2*pi), atan2(dy, dx), x right, y down"

# The paper's Farnebäck parameters: pyr_scale, levels, winsize, iterations, poly_n, poly_sigma, flags.
PAPER_FARNEBACK_PARAMS: dict[str, float | int] = {
    "pyr_scale": 0.5,
    "levels": 2,
    "winsize": 8,
    "iterations": 2,
    "poly_n": 5,
    "poly_sigma": 1.1,
    "flags": 0,
}

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class FlowMethod:
    """One way of computing flow: the algorithm, its parameters and the size it runs at."""

    name: str
    algorithm: str  # "farneback" or "dis"
    compute_size: tuple[int, int]  # (width, height) the gray frames are resized to before the flow
    params: dict = field(default_factory=dict)
    description: str = ""
    # "vector": block mean of (dx, dy), then magnitude and angle; "paper": block mean of each pixel's
    # magnitude and raw angle, as the paper's code pools (see :func:`pool_polar`).
    pooling: str = "vector"

    @property
    def pool_factor(self) -> int:
        return self.compute_size[0] // POOLED_SIZE[0]

    def to_metadata(self) -> dict:
        """What a dataset records about how its flow was made (see ``docs/flow.md``)."""
        data = asdict(self)
        data["compute_size"] = list(self.compute_size)
        data.update(
            method=self.name,
            reference_size=list(REFERENCE_SIZE),
            pooled_size=list(POOLED_SIZE),
            pool_factor=self.pool_factor,
            pooling=POOLING_DESCRIPTIONS[self.pooling],
            units=FLOW_UNITS,
            angle_units=ANGLE_UNITS,
            channels=["magnitude", "angle"],
            first_frame="zero flow",
        )
        return data


POOLING_DESCRIPTIONS = {
    "vector": "block mean of (dx, dy) vectors (cv2.resize INTER_AREA), then magnitude/angle",
    "paper": "block mean of each pixel's magnitude and of its raw angle in [0, 2*pi) (cv2.resize INTER_AREA), "
    "as the paper's code pools (data_processing/FilterData_PoolOpticalFlow.ipynb, cell 6)",
}

FLOW_METHODS: dict[str, FlowMethod] = {
    m.name: m
    for m in (
        FlowMethod(
            "farneback",
            "farneback",
            REFERENCE_SIZE,
            dict(PAPER_FARNEBACK_PARAMS),
            "The paper's pipeline: Farnebäck on 1024x768 gray frames with (0.5, 2, 8, 2, 5, 1.1, 0), "
            "each pixel's magnitude and raw angle pooled by 8, as the paper's code pools. The slowest method "
            "(benchmarks/results/flow.md times each).",
            pooling="paper",
        ),
        FlowMethod(
            "farneback_half",
            "farneback",
            (512, 384),
            {**PAPER_FARNEBACK_PARAMS, "levels": 1},
            "Farnebäck on 512x384 gray frames with the paper's parameters but one pyramid level, so that its "
            "coarsest scale is the paper's; vectors scaled by 2, pooled by 4. Closest fast match to the paper.",
        ),
        FlowMethod(
            "farneback_quarter",
            "farneback",
            (256, 192),
            {**PAPER_FARNEBACK_PARAMS, "levels": 1, "poly_n": 3, "poly_sigma": 0.8},
            "Farnebäck on 256x192 gray frames (one level, poly_n 3, poly_sigma 0.8), vectors scaled by 4, "
            "pooled by 2. For live use on slow CPUs.",
        ),
        FlowMethod(
            "dis_ultrafast",
            "dis",
            (512, 384),
            {"preset": "ultrafast"},
            "OpenCV DIS optical flow, ULTRAFAST preset, on 512x384 gray frames, vectors scaled by 2, pooled by 4. "
            "Fastest; a different estimator (larger range), so it differs most from the paper's flow.",
        ),
    )
}
FAITHFUL_FLOW_METHOD = "farneback"
# Chosen by measurement (benchmarks/bench_flow.py, docs/flow.md): fastest method whose pooled magnitude
# stays close to the faithful method's on real DenseTact frames.
DEFAULT_FLOW_METHOD = "farneback_half"


def get_flow_method(name: str) -> FlowMethod:
    """The method called ``name``; a ValueError lists the allowed names."""
    if isinstance(name, FlowMethod):
        return name
    try:
        return FLOW_METHODS[name]
    except KeyError:
        raise ValueError(
            f"Unknown flow method {name!r}. Allowed methods: {', '.join(FLOW_METHODS)} "
            f"(default {DEFAULT_FLOW_METHOD!r}; {FAITHFUL_FLOW_METHOD!r} is the paper's)."
        ) from None


def native_gray(image: np.ndarray) -> np.ndarray:
    """An RGB (H, W, 3), RGBA, channel-first or gray (H, W) image as a gray uint8 (H, W) image of its own
    size. Float images in [0, 1] are accepted."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and image.size and float(image.max()) <= 1.0:
            image = image * 255.0
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[0] in (1, 3) and image.shape[-1] not in (1, 3, 4):
        image = np.moveaxis(image, 0, -1)  # channel-first tensor layout
    if image.ndim == 3:
        if image.shape[-1] == 1:
            image = image[..., 0]
        elif image.shape[-1] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        elif image.shape[-1] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_RGBA2GRAY)
    if image.ndim != 2:
        raise ValueError(f"Expected an (H, W), (H, W, 3) or (3, H, W) image, got shape {image.shape}.")
    return np.ascontiguousarray(image)


def to_gray(image: np.ndarray, size: tuple[int, int] = REFERENCE_SIZE) -> np.ndarray:
    """An image as :func:`native_gray` takes it, as a gray uint8 image of ``size`` (width, height).

    Downscaling uses INTER_AREA, upscaling INTER_LINEAR.
    """
    image = native_gray(image)
    height, width = image.shape
    if (width, height) != tuple(size):
        shrink = width >= size[0] and height >= size[1]
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.ascontiguousarray(image)


def pool_vectors(flow: np.ndarray, size: tuple[int, int] = POOLED_SIZE) -> np.ndarray:
    """Block-mean pool an (H, W, 2) vector field to ``size`` (width, height): (h, w, 2) float32."""
    flow = np.asarray(flow, dtype=np.float32)
    if flow.shape[1::-1] == tuple(size):
        return flow
    return cv2.resize(flow, tuple(size), interpolation=cv2.INTER_AREA)


def pool_polar(flow: np.ndarray, size: tuple[int, int] = POOLED_SIZE) -> np.ndarray:
    """(H, W, 2) vectors -> (2, h, w) float32: the block mean of each pixel's magnitude and of each pixel's
    raw angle in [0, 2*pi), as the paper's pooling does (the faithful method's, see the module docstring).

    The mean of raw angles is not a direction: a block whose vectors point either side of +x (angles near
    0 and near 2*pi) averages to about pi, the opposite way; and the mean magnitude is at least the
    magnitude of the mean vector. docs/flow.md gives what this changes on the real frames
    (``benchmarks/bench_pooling.py``)."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    magnitude, angle = cv2.cartToPolar(flow[..., 0], flow[..., 1])
    angle[magnitude == 0] = 0.0
    angle[angle >= 2 * math.pi] -= 2 * math.pi
    polar = np.stack([magnitude, angle], axis=-1)
    if polar.shape[1::-1] != tuple(size):
        polar = cv2.resize(polar, tuple(size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(np.moveaxis(polar, -1, 0), dtype=np.float32)


def vectors_to_polar(flow: np.ndarray) -> np.ndarray:
    """(H, W, 2) vectors -> (2, H, W) float32: magnitude, angle in [0, 2*pi) (0 where magnitude is 0)."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    magnitude, angle = cv2.cartToPolar(flow[..., 0], flow[..., 1])
    angle[magnitude == 0] = 0.0
    angle[angle >= 2 * math.pi] -= 2 * math.pi  # float32 rounding can land on 2*pi
    return np.stack([magnitude, angle]).astype(np.float32)


def polar_to_vectors(polar: np.ndarray) -> np.ndarray:
    """(2, H, W) magnitude/angle -> (H, W, 2) vectors (dx, dy)."""
    magnitude, angle = np.asarray(polar, dtype=np.float32)
    return np.stack([magnitude * np.cos(angle), magnitude * np.sin(angle)], axis=-1)


def scale_to_reference(flow: np.ndarray, compute_size: tuple[int, int]) -> np.ndarray:
    """Scale vectors computed on a ``compute_size`` (width, height) image to 1024x768 pixels (in place)."""
    sx = REFERENCE_SIZE[0] / compute_size[0]
    sy = REFERENCE_SIZE[1] / compute_size[1]
    if sx != 1.0:
        flow[..., 0] *= sx
    if sy != 1.0:
        flow[..., 1] *= sy
    return flow


class FlowComputer:
    """Pooled flow between consecutive frames with one method.

    ``computer(frame)`` returns the (2, 96, 128) float32 magnitude/angle map of the flow from the previous
    frame to ``frame`` (zeros for the first frame after construction or :meth:`reset`). Frames may be of
    any size and RGB or gray; they are converted to gray at the method's compute size.
    """

    def __init__(self, method: str | FlowMethod = DEFAULT_FLOW_METHOD):
        self.method = get_flow_method(method)
        if self.method.compute_size[0] % POOLED_SIZE[0] or self.method.compute_size[1] % POOLED_SIZE[1]:
            raise ValueError(f"compute size {self.method.compute_size} is not a multiple of {POOLED_SIZE}.")
        self._dis = None
        if self.method.algorithm == "dis":
            self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.method.params.get("preset", "ultrafast")])
        elif self.method.algorithm != "farneback":
            raise ValueError(f"Unknown flow algorithm {self.method.algorithm!r}: use 'farneback' or 'dis'.")
        if self.method.pooling not in POOLING_DESCRIPTIONS:
            raise ValueError(
                f"Unknown pooling {self.method.pooling!r}: use one of {list(POOLING_DESCRIPTIONS)}."
            )
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def dense(self, prev_gray: np.ndarray, next_gray: np.ndarray) -> np.ndarray:
        """Dense (H, W, 2) flow between two gray frames of the compute size, in compute-size pixels."""
        if self._dis is not None:
            return self._dis.calc(prev_gray, next_gray, None)
        p = self.method.params
        return cv2.calcOpticalFlowFarneback(
            prev_gray,
            next_gray,
            None,
            p["pyr_scale"],
            p["levels"],
            p["winsize"],
            p["iterations"],
            p["poly_n"],
            p["poly_sigma"],
            p["flags"],
        )

    def pair(self, prev_gray: np.ndarray, next_gray: np.ndarray) -> np.ndarray:
        """Pooled (2, 96, 128) flow between two gray frames already at the compute size."""
        flow = self.dense(prev_gray, next_gray)
        if self.method.pooling == "paper":  # magnitudes before pooling: in reference pixels first
            return pool_polar(scale_to_reference(flow, self.method.compute_size))
        # Pooling is a block mean, so the vectors may be scaled after it: on 16 times fewer of them.
        return vectors_to_polar(scale_to_reference(pool_vectors(flow), self.method.compute_size))

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        gray = to_gray(frame, self.method.compute_size)
        prev, self._prev = self._prev, gray
        if prev is None:
            return np.zeros((2, POOLED_SIZE[1], POOLED_SIZE[0]), dtype=np.float32)
        return self.pair(prev, gray)


def iter_flow(
    frames: Iterable[np.ndarray], method: str | FlowMethod = DEFAULT_FLOW_METHOD
) -> Iterator[np.ndarray]:
    """Pooled flow for each frame of a sequence (the first one zero), one (2, 96, 128) array at a time."""
    computer = FlowComputer(method)
    for frame in frames:
        yield computer(frame)


def flow_sequence(frames: Iterable[np.ndarray], method: str | FlowMethod = DEFAULT_FLOW_METHOD) -> np.ndarray:
    """Pooled flow of a whole sequence: (T, 2, 96, 128) float32, frame 0 zero."""
    out = list(iter_flow(frames, method))
    if not out:
        return np.zeros((0, 2, POOLED_SIZE[1], POOLED_SIZE[0]), dtype=np.float32)
    return np.stack(out)


def pooled_flow(
    prev: np.ndarray, nxt: np.ndarray, method: str | FlowMethod = DEFAULT_FLOW_METHOD
) -> np.ndarray:
    """Pooled (2, 96, 128) flow from image ``prev`` to image ``nxt`` (any size, RGB or gray)."""
    computer = FlowComputer(method)
    size = computer.method.compute_size
    return computer.pair(to_gray(prev, size), to_gray(nxt, size))


# How far the flow of one frame pair may be rescaled to the nominal interval (nominal / true interval). A
# DenseTact camera gives 30 fps, so two distinct frames are at least 1/30 s apart, a third of the paper's
# 0.1 s: a shorter interval is a stamp glitch (a repeated or reordered buffer time), and dividing by it
# would blow the flow up, hence at most 4. A gap of up to 4 nominal intervals (0.4 s at 10 Hz, a tenth of
# the 4 s rub period, over which the rub's displacement still grows nearly in proportion to time) is
# rescaled in full; a longer stall is not a proportionally larger displacement, so it is held at 1/4.
INTERVAL_RATIO_LIMITS: tuple[float, float] = (0.25, 4.0)


def interval_ratio(
    interval_s: float | np.ndarray,
    nominal_s: float,
    limits: tuple[float, float] = INTERVAL_RATIO_LIMITS,
) -> np.ndarray:
    """``nominal_s / interval_s``, clipped to ``limits`` (:data:`INTERVAL_RATIO_LIMITS` says why), as float32.

    An interval that is not a positive finite number says nothing about the pair: its ratio is 1."""
    interval = np.asarray(interval_s, dtype=np.float64)
    valid = np.isfinite(interval) & (interval > 0)
    ratio = np.ones_like(interval)
    np.divide(nominal_s, interval, out=ratio, where=valid)
    return np.clip(ratio, *limits).astype(np.float32)


def rescale_to_interval(
    flow: np.ndarray,
    interval_s: float | np.ndarray,
    nominal_s: float,
    limits: tuple[float, float] = INTERVAL_RATIO_LIMITS,
) -> np.ndarray:
    """Pooled flow of frame pairs ``interval_s`` apart as if they were ``nominal_s`` apart: a new array.

    Flow is a displacement per frame pair, so a dropped or late frame (an interval of twice the nominal one)
    doubles it and would look like a rub twice as fast; scaling the magnitude by ``nominal_s / interval_s``
    makes it a velocity in pixels per nominal interval. The angle (the direction) is unchanged. ``flow`` is
    one (2, H, W) map with a scalar ``interval_s``, or (T, 2, H, W) with a (T,) ``interval_s``; the ratio is
    clipped to ``limits`` (:func:`interval_ratio`)."""
    flow = np.array(flow, dtype=np.float32, copy=True)
    ratio = interval_ratio(interval_s, nominal_s, limits)
    if ratio.shape != flow.shape[:-3]:
        raise ValueError(f"{ratio.shape} intervals for flow of shape {flow.shape}: one interval per map.")
    flow[..., 0, :, :] *= ratio[..., None, None]
    return flow
