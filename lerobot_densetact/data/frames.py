"""A recorded dataset's tactile frames, one episode at a time, without LeRobot's per-frame reader.

LeRobot decodes a video frame by frame with a seek each; prepare wants every frame of a segment in order,
so it decodes sequentially. Image features (PNG bytes in the data parquet) are decoded with OpenCV.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_densetact.errors import DenseTactError


@dataclass
class FrameSource:
    """Where one sensor's frames of one episode are: a video segment or images in a parquet file."""

    kind: str  # "video" or "image"
    path: str
    from_timestamp: float = 0.0  # video only
    key: str = ""  # image only: the parquet column

    def frames(self, episode_index: int, length: int, fps: int) -> Iterator[np.ndarray]:
        if self.kind == "video":
            return iter_video_frames(self.path, self.from_timestamp, length, fps)
        return iter_image_frames(self.path, self.key, episode_index)


def iter_video_frames(path: str | Path, from_timestamp: float, length: int, fps: int) -> Iterator[np.ndarray]:
    """The ``length`` RGB (H, W, 3) uint8 frames of a video segment starting at ``from_timestamp``.

    Sequential PyAV decoding (seek to the keyframe before the segment, then decode forward); frame ``i``
    is the decoded frame whose timestamp is closest to ``from_timestamp + i / fps``.
    """
    import av

    expected = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(0, round(from_timestamp / stream.time_base) - 1), backward=True, stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            index = round((float(frame.pts * stream.time_base) - from_timestamp) * fps)
            if index < expected:
                continue
            if index > expected:
                raise DenseTactError(
                    f"{path}: frame {expected} of the episode starting at {from_timestamp:.3f} s is missing "
                    f"(next decoded frame is {index}). The video does not match the dataset's metadata."
                )
            yield frame.to_ndarray(format="rgb24")
            expected += 1
            if expected == length:
                return
    if expected < length:
        raise DenseTactError(
            f"{path}: only {expected} of {length} frames of the episode starting at {from_timestamp:.3f} s "
            f"could be decoded. The video is truncated or does not match the dataset's metadata."
        )


def iter_image_frames(path: str | Path, key: str, episode_index: int) -> Iterator[np.ndarray]:
    """RGB frames of an image feature (PNG bytes in the data parquet) for one episode."""
    import cv2
    import pyarrow.dataset as pa_ds

    table = pa_ds.dataset(str(path), format="parquet").to_table(
        columns=[key, "frame_index"], filter=pa_ds.field("episode_index") == episode_index
    )
    order = np.argsort(table.column("frame_index").to_numpy())
    images = table.column(key).to_pylist()
    for i in order:
        data = images[i]["bytes"]
        if data is None:
            raise DenseTactError(f"{path}: image {key} of episode {episode_index} has no embedded bytes.")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
