"""
The batch's results table: CSV always, Parquet where pyarrow is importable.

Rows are dicts keyed by column name (apps/batch_tasks.py: PAIR_COLUMNS,
BAG_COLUMNS); values arrive as numbers or as the text a CSV holds.  The
CSV keeps floats as their shortest exact text; the Parquet file has typed
columns (float64, int64, bool, string; an empty cell is null), so
``pyarrow.parquet.read_table(path)`` or pandas reads numbers, not text.
Both are written under a temporary name and renamed when complete.
"""

import csv
import os
from typing import List, Optional

FLOAT_COLUMNS = {"rotation_qx", "rotation_qy", "rotation_qz", "rotation_qw",
                 "rotation_angle_deg", "translation_x", "translation_y",
                 "translation_z", "scale", "scale_sd", "rotation_sd_rad",
                 "translation_sd_m", "noise_level", "cost", "inlier_ratio",
                 "registration_ms", "seconds", "cpu_seconds", "peak_rss_mb"}
INT_COLUMNS = {"row", "num_inliers", "iterations", "outer_iterations",
               "stamp_ns"}
BOOL_COLUMNS = {"converged"}


def write_csv(table: List[dict], columns, path: str) -> str:
    """Write the table as CSV (every column, in order); return the path."""
    from lie_registration.rosmsg.bags import AtomicText

    with AtomicText(path, overwrite=True) as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table)
    return path


def _typed(column: str, value):
    if value is None or value == "":
        return None
    if column in BOOL_COLUMNS:
        return value if isinstance(value, bool) else str(value) == "True"
    if column in INT_COLUMNS:
        return int(value)
    if column in FLOAT_COLUMNS:
        return float(value)
    return str(value)


def write_parquet(table: List[dict], columns, path: str) -> Optional[str]:
    """Write the table as Parquet (typed columns); None without pyarrow."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    kinds = {**{c: pa.float64() for c in FLOAT_COLUMNS},
             **{c: pa.int64() for c in INT_COLUMNS},
             **{c: pa.bool_() for c in BOOL_COLUMNS}}
    arrays = [pa.array([_typed(c, row.get(c)) for row in table],
                       type=kinds.get(c, pa.string())) for c in columns]
    pq.write_table(pa.Table.from_arrays(arrays, names=list(columns)),
                   path + ".part")
    os.replace(path + ".part", path)
    return path
