"""How a prepared dataset's data files are stored on disk."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lerobot_densetact.errors import DenseTactError

# zstd: rewrite LeRobot's snappy files, smaller (benchmarks/bench_flow.py measures by how much).
PARQUET_COMPRESSIONS = ("zstd", "snappy")


def check_compression(compression: str) -> None:
    if compression not in PARQUET_COMPRESSIONS:
        raise DenseTactError(
            f"Unknown parquet compression {compression!r}; use one of {PARQUET_COMPRESSIONS}."
        )


def recompress_data_files(root: str | Path, compression: str = "zstd", level: int = 3) -> None:
    """Rewrite the data parquet files of a dataset with another compression, one row group per episode
    (as LeRobot writes them), keeping the schema and its metadata. ``snappy`` leaves the files alone."""
    import pyarrow.parquet as pq

    check_compression(compression)
    if compression == "snappy":
        return
    for path in sorted((Path(root) / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        episodes = table.column("episode_index").to_numpy()
        starts = np.concatenate(([0], np.flatnonzero(np.diff(episodes)) + 1, [len(episodes)]))
        tmp = path.with_suffix(".parquet.tmp")
        with pq.ParquetWriter(
            str(tmp), table.schema, compression=compression, compression_level=level
        ) as writer:
            for a, b in zip(starts[:-1], starts[1:], strict=True):
                writer.write_table(table.slice(a, b - a))
        os.replace(tmp, path)
