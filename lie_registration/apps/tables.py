"""
Results tables: the columns of an estimate, CSV and Parquet files.

``estimate_columns`` is what a table row says about a RegistrationResult
(``ESTIMATE_COLUMNS``), ``csv_row`` one row of ``lie-registration bag``'s
CSV (``BAG_ROW_COLUMNS``).  Batch rows add their own columns
(apps/batch_tasks.py: PAIR_COLUMNS, BAG_COLUMNS); values arrive as numbers
or as the text a CSV holds.  The CSV keeps floats as their shortest exact
text; the Parquet file (where pyarrow is importable) has typed columns
(float64, int64, bool, string; an empty cell is null), so
``pyarrow.parquet.read_table(path)`` or pandas reads numbers, not text.
Both are written atomically (clouds/outputs.py).
"""

import csv
import io
import math
from typing import Any, Dict, List, Optional

import numpy as np

from lie_registration.clouds.outputs import atomic, write_text
from lie_registration.estimation import so3

# What a table row says about an estimate (bag CSV and batch table).
ESTIMATE_COLUMNS = (
    "rotation_qx", "rotation_qy", "rotation_qz", "rotation_qw",
    "rotation_angle_deg", "translation_x", "translation_y", "translation_z",
    "scale", "scale_sd", "rotation_sd_rad", "translation_sd_m",
    "noise_level", "cost", "num_inliers", "inlier_ratio", "iterations",
    "outer_iterations", "converged", "degenerate", "registration_ms")
# A row of ``lie-registration bag``'s CSV: one pair.
BAG_ROW_COLUMNS = (("stamp_ns", "parent_frame", "child_frame", "status")
                   + ESTIMATE_COLUMNS + ("reasons", "error"))

FLOAT_COLUMNS = {"rotation_qx", "rotation_qy", "rotation_qz", "rotation_qw",
                 "rotation_angle_deg", "translation_x", "translation_y",
                 "translation_z", "scale", "scale_sd", "rotation_sd_rad",
                 "translation_sd_m", "noise_level", "cost", "inlier_ratio",
                 "registration_ms", "seconds", "cpu_seconds", "peak_rss_mb"}
INT_COLUMNS = {"row", "num_inliers", "iterations", "outer_iterations",
               "stamp_ns"}
BOOL_COLUMNS = {"converged"}


def csv_row(outcome) -> Dict[str, Any]:
    """
    Return the CSV row of one Outcome of RegistrationSession.process.

    The pose columns are the estimate the output topics carry
    (``outcome.published``: the pair's estimate, or in sequential mode the
    accumulated pose); the statistics are the pair's.  ``status`` is the
    verdict ("ok", "suspect", "failed"; a "failed" pair publishes nothing
    but its row keeps the estimate) or "error" (no estimate at all);
    ``reasons`` says why a pair is not "ok".
    """
    row = dict.fromkeys(BAG_ROW_COLUMNS, "")
    row["stamp_ns"] = outcome.stamp_ns
    result = outcome.result
    if result is None:
        row.update(status="error", error=outcome.error)
        return row
    tf = outcome.messages.get("transform")
    row.update(
        parent_frame=tf.header.frame_id if tf is not None else "",
        child_frame=tf.child_frame_id if tf is not None else "",
        status=result.status, reasons="; ".join(result.reasons),
        error=outcome.error or "")
    row.update(estimate_columns(result, outcome.published))
    return row


def estimate_columns(result, published=None) -> Dict[str, Any]:
    """
    Return the ``ESTIMATE_COLUMNS`` of a RegistrationResult.

    The pose columns are ``published`` (None: the result's estimate), the
    statistics the result's; floats as their shortest exact text.
    """
    est = result.estimate
    published = published or est
    sd = published.standard_deviations
    qx, qy, qz, qw = so3.to_quaternion(published.rotation)
    angle = so3.axis_angle(published.rotation)[1]
    return dict(
        rotation_qx=repr(float(qx)), rotation_qy=repr(float(qy)),
        rotation_qz=repr(float(qz)), rotation_qw=repr(float(qw)),
        rotation_angle_deg=repr(math.degrees(angle)),
        translation_x=repr(float(published.translation[0])),
        translation_y=repr(float(published.translation[1])),
        translation_z=repr(float(published.translation[2])),
        scale=repr(float(published.scale)), scale_sd=repr(float(sd[6])),
        rotation_sd_rad=repr(float(np.linalg.norm(sd[:3]))),
        translation_sd_m=repr(float(np.linalg.norm(sd[3:6]))),
        noise_level=repr(float(est.noise_level)),
        cost=repr(float(est.cost)), num_inliers=int(result.num_inliers),
        inlier_ratio=repr(float(result.inlier_ratio)),
        iterations=int(est.iterations),
        outer_iterations=int(result.outer_iterations),
        converged=bool(result.converged),
        degenerate=est.degeneracy or "no",
        registration_ms=f"{1e3 * result.timing['total']:.3f}")


def write_csv(table: List[dict], columns, path: str) -> str:
    """Write the table as CSV (every column, in order); return the path."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(table)
    with atomic(path) as tmp:
        write_text(tmp, text.getvalue())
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
    with atomic(path) as tmp:
        pq.write_table(pa.Table.from_arrays(arrays, names=list(columns)),
                       str(tmp))
    return path
