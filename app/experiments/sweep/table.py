"""A sweep's results: one Parquet table, one row per task and budget.

The table (``rows.parquet`` in the sweep's folder) is rewritten whole, atomically (a
temporary file renamed into place), after every task that finishes, so a sweep that is
stopped at any moment leaves every finished task's rows, and the next run of the same
spec skips them. A task that failed has one row, with its ``error`` and no figures; it is
run again next time.

Rows are kept sorted by (scene, profile, plan, seed, row), so the table is the same
whichever order the tasks finished in. ``RESULT_COLUMNS`` depend only on the task;
``TIMING_COLUMNS`` say how long it took and where it ran, which differ from run to run.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from app.bench.outputs import write_atomically

TABLE_NAME = "rows.parquet"

SCHEMA = pa.schema(
    [
        ("task_id", pa.string()),
        ("scene", pa.string()),
        ("class_name", pa.string()),
        ("profile", pa.string()),
        ("seed", pa.int64()),
        ("plan", pa.string()),
        ("plan_kind", pa.string()),
        ("row", pa.int64()),
        ("budget", pa.int64()),
        ("n_spokes", pa.int64()),
        ("probes", pa.int64()),
        ("mean_mm", pa.float64()),
        ("hausdorff_mm", pa.float64()),
        ("symmetric_difference_mm2", pa.float64()),
        ("motion_s", pa.float64()),
        ("roi_area_mm2", pa.float64()),
        ("true_boundary_mm", pa.float64()),
        ("distinct_probes", pa.int64()),
        ("error", pa.string()),
        ("planner_s", pa.float64()),
        ("probe_wall_s", pa.float64()),
        ("task_wall_s", pa.float64()),
        ("node", pa.string()),
    ]
)
"""Units: mm, mm², s. ``budget``: an adaptive plan's probe budget (null for raster and
spokes); ``n_spokes``: spokes only; ``motion_s``: the scan's estimated stage time."""

TIMING_COLUMNS = ("planner_s", "probe_wall_s", "task_wall_s", "node")
RESULT_COLUMNS = tuple(name for name in SCHEMA.names if name not in TIMING_COLUMNS)


class TableError(ValueError):
    """The results table cannot be read (the message says what to do)."""


def _order(row: dict[str, Any]) -> tuple:
    return (row["scene"], row["profile"], row["plan"], row["seed"], row["row"])


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of the table at ``path`` ([] when there is none yet); ``TableError``
    for a file that is not such a table."""
    if not path.exists():
        return []
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as error:
        raise TableError(
            f"{path} is not a readable Parquet table ({error}); move it away to start the "
            "sweep over"
        ) from None
    missing = [name for name in SCHEMA.names if name not in table.column_names]
    if missing:
        raise TableError(
            f"{path} is not a sweep's table (no {', '.join(missing[:3])} column); move it away"
        )
    return table.select(SCHEMA.names).to_pylist()


def write_rows(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    """Replace the table at ``path`` with ``rows`` (sorted), atomically."""
    ordered = sorted(rows, key=_order)
    table = pa.Table.from_pylist(
        [{name: row.get(name) for name in SCHEMA.names} for row in ordered], schema=SCHEMA
    )
    with write_atomically(path) as temporary:
        pq.write_table(table, temporary, compression="zstd")


def finished_tasks(rows: Iterable[dict[str, Any]]) -> set[str]:
    """Task ids with rows and no error."""
    rows = list(rows)
    failed = {r["task_id"] for r in rows if r["error"] is not None}
    return {r["task_id"] for r in rows if r["task_id"] not in failed}


def results_only(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` without their timing columns (what must not depend on the run)."""
    return [{k: r[k] for k in RESULT_COLUMNS} for r in rows]
