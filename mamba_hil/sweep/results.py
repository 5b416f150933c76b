"""DIR/results.parquet: one row per point, rewritten atomically as points finish."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from mamba_hil.sweep.spec import Axis, Point

RESULTS_FILE = "results.parquet"

METRICS = pa.schema([
    ("status", pa.string()),  # ok | failed
    ("error", pa.string()),
    ("r_s_violated", pa.bool_()),
    ("min_clearance_m", pa.list_(pa.float64())),  # per obstacle, in the scenario's order
    ("min_clearance_min_m", pa.float64()),
    ("mode_switches", pa.int64()),
    ("final_cross_track_m", pa.float64()),
    ("final_cross_track_mean_m", pa.float64()),
    ("returned_to_path", pa.bool_()),
    ("stop_reason", pa.string()),
    ("outcome", pa.string()),
    ("exit_code", pa.int64()),
    ("sim_time_s", pa.float64()),
    ("wall_time_s", pa.float64()),  # a batched point: its share of its batch's wall time
    ("batch_size", pa.int64()),  # the points run together on one plant with this one (1: alone)
    ("summary_json", pa.string()),  # the run's whole summary, as the single command prints it with --json
])


def axis_type(axis: Axis) -> pa.DataType:
    scalar = pa.int64() if all(isinstance(v, int) for v in _flat(axis.values)) else pa.float64()
    return scalar if axis.width is None else pa.list_(scalar)


def _flat(values: tuple) -> list:
    return [x for v in values for x in (v if isinstance(v, tuple) else (v,))]


def schema(axes: tuple[Axis, ...]) -> pa.Schema:
    head = [pa.field("point_key", pa.string()), pa.field("point_index", pa.int64())]
    return pa.schema(head + [pa.field(a.path, axis_type(a)) for a in axes] + list(METRICS))


class ResultsTable:
    """The rows finished so far; ``flush`` replaces the file in one rename, so a killed sweep leaves the
    last complete table."""

    def __init__(self, out: Path, axes: tuple[Axis, ...]) -> None:
        self.path = out / RESULTS_FILE
        self.schema = schema(axes)
        self.rows: list[dict[str, Any]] = []

    def load_existing(self) -> None:
        """Keep the ok rows of an earlier run (resume); failed points run again."""
        table = pq.read_table(self.path)
        if not table.schema.equals(self.schema):
            raise ValueError(f"{self.path} has other columns than this spec's: not the same sweep")
        self.rows = [r for r in table.to_pylist() if r["status"] == "ok"]

    def done_keys(self) -> set[str]:
        return {r["point_key"] for r in self.rows}

    def add(self, point: Point, result: dict[str, Any]) -> None:
        row = dict.fromkeys(self.schema.names)
        row.update(point_key=point.key, point_index=point.index, **point.params, **result)
        self.rows.append(row)

    def flush(self) -> None:
        rows = sorted(self.rows, key=lambda r: r["point_index"])
        table = pa.Table.from_pylist(rows, schema=self.schema)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)


def read_results(out: Path) -> pa.Table:
    return pq.read_table(Path(out) / RESULTS_FILE)
