"""Reading a dataset's float arrays through numpy, around LeRobot's reader.

LeRobot 0.6.1 reads rows through ``hf_transform_to_torch``, a ``set_transform`` hook: the datasets library
first turns every value into Python lists, then ``torch.tensor`` rebuilds the arrays. For a (2, 96, 128)
flow array that is tens of milliseconds per frame (``benchmarks/bench_flow.py`` measures it). Two ways
round it, one for each kind of reader:

- :class:`EpisodeReader`: whole episodes as numpy arrays, straight from the parquet files with pyarrow, for
  the plugin's own commands (prepare, evaluate, benchmarks);
- :func:`install_fast_reader`: LeRobotDataset items built through numpy (same values, dtypes and shapes as
  LeRobot's), for stock ``lerobot-train``, which the plugin cannot change otherwise. It does not decode
  images, so it is used only for datasets without image features (prepared datasets have none; videos are
  decoded elsewhere and are not affected).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_densetact.constants import FLOW_FEATURES
from lerobot_densetact.errors import DenseTactError


def column_to_numpy(column, dtype: np.dtype | type | None = np.float32) -> np.ndarray:
    """A (nested) list column of fixed-size arrays as one array (rows, *shape), without Python lists.

    ``dtype=None`` keeps the column's own type."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr, pa.ExtensionArray):  # datasets' ArrayND extension types wrap nested lists
        arr = arr.storage
    n_rows = len(arr)
    shape = []
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        n = len(arr)
        arr = arr.flatten()
        shape.append(len(arr) // max(n, 1))
    out = arr.to_numpy(zero_copy_only=False)
    if dtype is not None:
        out = out.astype(dtype)
    return out.reshape(n_rows, *shape)


class EpisodeReader:
    """Whole episodes of a LeRobot dataset as numpy arrays (rows in frame order), read with pyarrow."""

    def __init__(self, root: str | Path, keys: list[str], dtype: np.dtype | type | None = np.float32):
        import pyarrow.dataset as pads

        self.root = Path(root)
        self.keys = list(keys)
        self.dtype = dtype
        self.dataset = pads.dataset(self.root / "data", format="parquet")

    def episode(self, index: int) -> dict[str, np.ndarray]:
        import pyarrow.dataset as pads

        table = self.dataset.to_table(
            columns=["frame_index", *self.keys], filter=pads.field("episode_index") == int(index)
        )
        order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
        return {key: column_to_numpy(table.column(key), self.dtype)[order] for key in self.keys}


# ------------------------------------------------------------------------------ LeRobotDataset items

FAST_FORMAT = "lerobot_densetact_torch"


def _fast_formatter_class():
    import torch
    from datasets.formatting.formatting import Formatter

    def to_torch(value):
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                return torch.from_numpy(np.stack(value))
            return torch.from_numpy(np.array(value))  # a writable copy
        if isinstance(value, (str, np.str_)) or value is None:
            return value
        return torch.tensor(value)

    class ListOfTensorsFormatter(Formatter):
        """Rows as dicts of tensors, columns and batches as lists of tensors (like hf_transform_to_torch)."""

        def __init__(self, features=None, token_per_repo_id=None, registration=None):
            super().__init__(features=features, token_per_repo_id=token_per_repo_id)

        def format_row(self, pa_table):
            row = self.numpy_arrow_extractor().extract_row(pa_table)
            return {k: to_torch(v) for k, v in row.items()}

        def format_column(self, pa_table):
            return [to_torch(v) for v in self.numpy_arrow_extractor().extract_column(pa_table)]

        def format_batch(self, pa_table):
            batch = self.numpy_arrow_extractor().extract_batch(pa_table)
            return {k: [to_torch(v) for v in col] for k, col in batch.items()}

    return ListOfTensorsFormatter


def _register_fast_format() -> None:
    from datasets.formatting import _FORMAT_TYPES, _register_formatter

    if FAST_FORMAT not in _FORMAT_TYPES:
        _register_formatter(_fast_formatter_class(), FAST_FORMAT)


class _FastFormatRegistration:
    """Travels in the dataset's format options. A DataLoader worker started with ``spawn`` (lerobot-train's
    default) unpickles the dataset without importing this plugin; unpickling this object registers the
    format there before the worker's first read."""

    def __reduce__(self):
        return (_registered, ())


def _registered() -> _FastFormatRegistration:
    _register_fast_format()
    return _FastFormatRegistration()


def _set_fast_format(hf_dataset) -> None:
    _register_fast_format()
    hf_dataset.set_format(FAST_FORMAT, registration=_FastFormatRegistration())


def use_fast_reader(dataset) -> None:
    """Make an open LeRobotDataset read its float arrays through numpy instead of Python lists.

    Returns the same items as LeRobot's reader. A DenseTactError for datasets with image features.
    """
    if dataset.meta.image_keys:
        raise DenseTactError(
            f"use_fast_reader() does not decode images and the dataset has image features "
            f"{dataset.meta.image_keys}; use it on prepared (flow) datasets."
        )
    _set_fast_format(dataset.hf_dataset)


def install_fast_reader() -> None:
    """Make every prepared (flow) dataset opened from now on use the fast reader.

    The plugin's discovery module (``lerobot_robot_densetact``, which LeRobot imports) calls this, so that
    stock ``lerobot-train`` benefits. It touches only datasets with ``observation.flow.*`` features and no
    image features. Idempotent. It wraps LeRobot's private ``DatasetReader._load_hf_dataset``.
    """
    from lerobot.datasets.dataset_reader import DatasetReader

    if getattr(DatasetReader._load_hf_dataset, "_densetact_fast", False):
        return
    original = DatasetReader._load_hf_dataset

    def _load_hf_dataset(self):
        hf_dataset = original(self)
        if not self._meta.image_keys and any(key in self._meta.features for key in FLOW_FEATURES.values()):
            _set_fast_format(hf_dataset)
        return hf_dataset

    _load_hf_dataset._densetact_fast = True
    DatasetReader._load_hf_dataset = _load_hf_dataset
