#!/usr/bin/env python3
"""Canonical digests of lockstep run logs, and the reference digests the lockstep runs must match.

A digest holds, per channel of ``run.mcap`` and for ``summary.json``, the message count, the SHA-256
of the messages' content (canonical JSON, in the order written) with every finite float replaced by a
placeholder, and per float field three sums over the messages (of x, x² and k·x for message k), with the
fields that are wall-clock measurements left out (``IGNORED``). Two lockstep runs of the same code and
scenario have the same digest; a code change that alters what a run does or logs changes it.

The floats are compared within ``RTOL`` of the sums, not bit for bit: numpy and OpenBLAS pick their
kernels by CPU (AVX-512 on one machine, AVX2 on the next), and a sine or a 3×3 product then differs in
its last bit. Such differences stay below the joint bus's quantisation (the plant's truth is the same
bit for bit), but a hash of the floats would tell the CPU, not the code. Every integer, flag, string,
missing value and the order and number of messages are compared exactly.

The reference (``tests/fixtures/lockstep_digests.json``) was produced by the code of commit d7c7eb4;
a change that alters a lockstep log on purpose updates it, with the reason, in the same commit:

    .venv/bin/python -m mamba_hil.cli demo --scenario config/scenarios/fig7.yaml --out /tmp/runs --quiet
    .venv/bin/python tests/support/log_digest.py update /tmp/runs/<run folder> --reason "why the log changed"

``compare A B`` prints, per channel in which two run folders differ, the fields that differ.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mamba_hil.run_log import log_reader  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lockstep_digests.json"
SUMMARY = "summary.json"

# Wall-clock measurements: they differ between two runs of the same code. Channel -> field names.
IGNORED: dict[str, frozenset[str]] = {
    "/loop_timing": frozenset({"compute"}),
    SUMMARY: frozenset({"wall_time_s", "sim_wall_ratio", "loop_timing.compute_ms_p50", "loop_timing.compute_ms_p99",
                        "loop_timing.pose_to_refs_ms_p50", "loop_timing.pose_to_refs_ms_p99"}),
}


def _strip(message: dict[str, Any], ignored: frozenset[str], prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in message.items():
        name = prefix + key
        if name in ignored:
            continue
        out[key] = _strip(value, ignored, name + ".") if isinstance(value, dict) else value
    return out


def normalised(run_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """The run's messages per channel (and the summary, as the one message of ``summary.json``),
    without the ignored fields."""
    log = log_reader.load(run_dir)
    if not log.complete or log.undecodable:
        raise ValueError(f"{run_dir}: log incomplete or undecodable")
    channels = {name: msgs for name, msgs in log.messages.items()}
    channels[SUMMARY] = [json.loads((Path(run_dir) / SUMMARY).read_text())]
    return {name: [_strip(m, IGNORED.get(name, frozenset())) for m in msgs] for name, msgs in sorted(channels.items())}


RTOL = 1e-9  # of a float field's sums, relative to their magnitudes (Σ|x|, Σx², Σ|k·x|); observed: 3e-16
FLOAT = "<float>"  # what a finite float is in the exact part of the digest


def _split(value: Any, path: str, sums: dict[str, list[float]], k: int) -> Any:
    """``value`` with every finite float replaced by FLOAT, its floats added to ``sums[path]``:
    Σx, Σx², Σk·x, and for the tolerance Σ|x|, Σ|k·x| and the number of values."""
    if isinstance(value, dict):
        return {key: _split(v, f"{path}.{key}" if path else key, sums, k) for key, v in value.items()}
    if isinstance(value, list):
        return [_split(v, path + "[]", sums, k) for v in value]
    if isinstance(value, float) and math.isfinite(value):
        acc = sums.setdefault(path, [0.0, 0.0, 0.0, 0.0, 0.0, 0])
        acc[0] += value
        acc[1] += value * value
        acc[2] += k * value
        acc[3] += abs(value)
        acc[4] += abs(k * value)
        acc[5] += 1
        return FLOAT
    return value


def digest(run_dir: Path) -> dict[str, dict[str, Any]]:
    """Channel -> {count, sha256 (of everything but the finite floats), floats (field -> its sums)}."""
    out = {}
    for name, msgs in normalised(run_dir).items():
        h = hashlib.sha256()
        sums: dict[str, list[float]] = {}
        for k, m in enumerate(msgs):
            h.update(json.dumps(_split(m, "", sums, k), sort_keys=True, separators=(",", ":"),
                                allow_nan=True).encode())
            h.update(b"\n")
        out[name] = {"count": len(msgs), "sha256": h.hexdigest(), "floats": dict(sorted(sums.items()))}
    return out


def _same_floats(a: dict[str, list[float]], b: dict[str, list[float]]) -> bool:
    """Whether every float field has the same number of values and sums within the tolerance."""
    if a.keys() != b.keys():
        return False
    for field, x in a.items():
        y = b[field]
        if x[5] != y[5]:
            return False
        magnitudes = (max(x[3], y[3]), max(x[1], y[1]), max(x[4], y[4]))
        if any(abs(u - v) > RTOL * m for u, v, m in zip(x[:3], y[:3], magnitudes, strict=True)):
            return False
    return True


def _same(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    if a is None or b is None:
        return a is b
    return ((a["count"], a["sha256"]) == (b["count"], b["sha256"])
            and _same_floats(a["floats"], b["floats"]))


def scenario_of(run_dir: Path) -> str:
    return log_reader.load(run_dir, {"/mission"}).mission["scenario"]


def load_fixture() -> dict[str, Any]:
    return json.loads(FIXTURE.read_text())


def differences(expected: dict[str, dict], actual: dict[str, dict]) -> list[str]:
    """Channel names whose digest differs (or that one side lacks)."""
    return sorted(name for name in expected.keys() | actual.keys() if not _same(expected.get(name), actual.get(name)))


def update(run_dirs: list[Path], reason: str, produced_by: str) -> None:
    """Make the runs' digests the reference, recording which channels changed and why."""
    fixture = load_fixture() if FIXTURE.exists() else {"scenarios": {}, "changes": []}
    changes: dict[str, list[str]] = {}
    for run_dir in run_dirs:
        name = scenario_of(run_dir)
        new = digest(run_dir)
        changed = differences(fixture["scenarios"].get(name, {}), new)
        print(f"{name}: {', '.join(changed) or 'unchanged'}")
        if changed:
            fixture["scenarios"][name] = new
            changes[name] = changed
    if changes:
        fixture["changes"].append({"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "channels": changes,
                                   "produced_by": produced_by, "reason": reason})
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps(fixture, indent=1, sort_keys=True) + "\n")


def _changed_fields(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> dict[str, tuple[Any, Any]]:
    """Dotted field name -> (value in a, value in b) for the fields that differ (missing: None)."""
    out = {}
    for key in [*a, *(k for k in b if k not in a)]:
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out.update(_changed_fields(x, y, f"{prefix}{key}."))
        elif x != y or (key in a) != (key in b):
            out[prefix + key] = (x, y)
    return out


def compare(a: Path, b: Path) -> int:
    """Per channel that differs: the message counts, the fields that differ in any message (with how
    many messages) and the first differing message's values; 1 if any channel differs."""
    na, nb = normalised(a), normalised(b)
    differ = 0
    for name in sorted(na.keys() | nb.keys()):
        ma, mb = na.get(name, []), nb.get(name, [])
        if ma == mb:
            continue
        differ = 1
        fields: dict[str, int] = {}
        first: dict[str, tuple[Any, Any]] | None = None
        for x, y in zip(ma, mb, strict=False):  # the counts may differ: printed below
            changed = _changed_fields(x, y)
            for key in changed:
                fields[key] = fields.get(key, 0) + 1
            if changed and first is None:
                first = changed
        print(f"{name}: {len(ma)} vs {len(mb)} messages; fields that differ (messages): "
              + ", ".join(f"{k} ({n})" for k, n in fields.items()))
        for key, (x, y) in (first or {}).items():
            print(f"  first: {key}: {x!r} -> {y!r}")
    return differ


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("digest", help="print the digest of run folders")
    d.add_argument("runs", nargs="+", type=Path)
    u = sub.add_parser("update", help="make run folders' digests the reference (an intended change)")
    u.add_argument("runs", nargs="+", type=Path)
    u.add_argument("--reason", required=True, help="why the lockstep log changed")
    u.add_argument("--produced-by", default="this working tree", help="the code that produced the runs")
    c = sub.add_parser("compare", help="the fields that differ, per channel, between two run folders")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    a = p.parse_args()
    if a.cmd == "digest":
        print(json.dumps({scenario_of(r): digest(r) for r in a.runs}, indent=1, sort_keys=True))
    elif a.cmd == "update":
        update(a.runs, a.reason, a.produced_by)
    else:
        return compare(a.a, a.b)
    return 0


if __name__ == "__main__":
    sys.exit(main())
