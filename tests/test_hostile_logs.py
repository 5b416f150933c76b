"""``mamba-hil plot`` and the run-log reader (mamba_hil.run_log.log_reader) on files nobody should hand them: bombs,
FIFOs, records that do not fit their schemas. Memory is the child's peak RSS (os.wait4), under an
address-space limit that keeps the machine safe if the bound fails."""

from __future__ import annotations

import io
import json
import os
import resource
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from mamba_hil import plots
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader
from mamba_vocabulary import ExitCode

GiB = 1 << 30
MCAP_MAGIC = b"\x89MCAP0\r\n"
MISSION = {
    "scenario": "hostile", "robot": "mamba", "waypoints": [[0.0, 0.0], [16.0, 0.0]],
    "obstacles": [{"name": "obstacle", "center": [8.0, 0.0], "r_s": 1.0, "r_m": 2.5}],
    "n_links": 10, "link_length_m": 0.14, "joint_limit_rad": 1.0,
    "rates": {"control_hz": 50.0, "pose_hz": 10.0, "status_hz": 50.0}, "phi0_max_rad": 0.35,
}


def guidance(t: float, **fields) -> dict:
    return {"t": t, "mode": 1, "obstacle": None, "segment": 0, "cross_track": 0.0, "theta_ref_raw": 0.1,
            "theta_ref_smoothed": 0.1, "theta_ref_filtered": 0.1, "theta_ref_rate": 0.0, "switched": False,
            **fields}


def control(t: float) -> dict:
    return {"t": t, "phi0": 0.01, "heading": 0.1, "heading_rate": 0.0, "heading_error": 0.0}


def write_log(path: Path, records: list[tuple[str, bytes]], compression=CompressionType.ZSTD) -> Path:
    """An MCAP with the run log's channels and schemas holding ``records`` as given: no checks."""
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=compression)
        writer.start(profile="", library="hostile")
        ids = {}
        for name, schema in ch.SCHEMAS.items():
            schema_id = writer.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            ids[name] = writer.register_channel(topic=name, message_encoding="json", schema_id=schema_id)
        for k, (topic, data) in enumerate(records):
            writer.add_message(ids[topic], log_time=k, data=data, publish_time=k)
        writer.finish()
    return path


def a_run(*extra: tuple[str, dict]) -> list[tuple[str, bytes]]:
    records = [(ch.MISSION, json.dumps(MISSION).encode())]
    for k in range(50):
        records += [(ch.GUIDANCE, json.dumps(guidance(0.1 * k)).encode()), (ch.CONTROL, json.dumps(control(0.1 * k)).encode())]
    return records + [(topic, json.dumps(m).encode()) for topic, m in extra]


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: str) -> bytes:
    return struct.pack("<I", len(text)) + text.encode()


def bomb_log(path: Path, expanded: int, claimed: int) -> Path:
    """A header, one zstd chunk of ``expanded`` zero bytes (compressed ~30,000 times) that says it holds
    ``claimed`` bytes, and a footer."""
    compressed = io.BytesIO()
    with zstandard.ZstdCompressor(level=3).stream_writer(compressed, size=expanded, closefd=False) as writer:
        block = bytes(64 << 20)
        for _ in range(expanded // len(block)):
            writer.write(block)
    data = compressed.getvalue()
    chunk = struct.pack("<QQQI", 0, 1, claimed, 0) + _string("zstd") + struct.pack("<Q", len(data)) + data
    path.write_bytes(MCAP_MAGIC + _record(0x01, _string("") + _string("hostile")) + _record(0x06, chunk)
                     + _record(0x02, bytes(20)) + MCAP_MAGIC)
    return path


def plot_in_child(target: Path, out: Path) -> tuple[int, str, float]:
    """``mamba-hil plot target`` in a child limited to 3 GiB of address space: (exit status, stderr,
    peak RSS in MB)."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (3 * GiB, 3 * GiB))

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.Popen([sys.executable, "-m", "mamba_hil.cli", "plot", str(target), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, preexec_fn=limit)
    try:
        err = proc.stderr.read().decode()  # ends with the child (a hang: pytest-timeout)
    finally:
        proc.stderr.close()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, err, usage.ru_maxrss / 1024


def assert_one_line(err: str) -> None:
    assert "Traceback" not in err and err.strip().count("\n") == 0, err[-2000:]


@pytest.mark.timeout(180)
def test_a_chunk_that_says_it_expands_to_gigabytes_is_refused_before_it_is_decompressed(tmp_path):
    path = bomb_log(tmp_path / "run.mcap", 2 * GiB, 2 * GiB)
    assert path.stat().st_size < 200_000
    status, err, peak_mb = plot_in_child(path, tmp_path / "out")
    assert status == ExitCode.USAGE and "chunk that says it expands to 2147483648 bytes" in err, err[-2000:]
    assert_one_line(err)
    assert peak_mb < 1024, peak_mb


@pytest.mark.timeout(180)
def test_a_chunk_that_expands_beyond_what_it_says_is_damaged_data_and_costs_no_memory(tmp_path):
    path = bomb_log(tmp_path / "run.mcap", 2 * GiB, 1 << 20)
    status, err, peak_mb = plot_in_child(path, tmp_path / "out")
    assert peak_mb < 1024, peak_mb
    assert "Traceback" not in err
    assert status == ExitCode.OK and "damaged" in err  # what comes before it (nothing) is plotted


@pytest.mark.timeout(120)
def test_a_fifo_or_a_device_is_refused_at_once(tmp_path):
    os.mkfifo(tmp_path / "run.mcap")
    status, err, _ = plot_in_child(tmp_path, tmp_path / "out")  # the folder: its run.mcap is the FIFO
    assert status == ExitCode.USAGE and "not a regular file (a FIFO)" in err
    assert_one_line(err)
    with pytest.raises(log_reader.UnreadableLog, match="a device"):
        log_reader.load("/dev/zero")


@pytest.mark.parametrize("extra, why", [
    ((ch.GUIDANCE, guidance(5.0, mode=[1])), "/guidance message 51 does not fit the channel's schema: mode is list [1]"),
    ((ch.MISSION, {**MISSION, "waypoints": "0,0 16,0"}), "/mission message 2 does not fit the channel's schema: "
                                                         "waypoints is str"),
    ((ch.MISSION, {**MISSION, "obstacles": [{"name": "o", "center": [1.0], "r_s": 1, "r_m": 2}]}),
     "obstacles[0].center has 1 items"),
])
def test_a_record_that_does_not_fit_its_schema_is_one_line_and_exit_2(tmp_path, capsys, extra, why):
    from mamba_hil.cli import main

    write_log(tmp_path / "run.mcap", a_run(extra))
    assert main(["plot", str(tmp_path)]) == ExitCode.USAGE
    err = capsys.readouterr().err
    assert why in err
    assert_one_line(err)


def test_numbers_beyond_any_lab_are_gaps_in_the_figures(tmp_path, capsys):
    from mamba_hil.cli import main

    write_log(tmp_path / "run.mcap", a_run((ch.GUIDANCE, guidance(5.1, theta_ref_raw=1e308, crab=1.7e308,
                                                                ilos_offset=-1.7e308, current_estimate=[1e308, 0.0])),
                                           (ch.GUIDANCE, guidance(1.7e308, crab=0.01, ilos_offset=0.0,
                                                                  current_estimate=[0.0, 0.0]))))
    assert main(["plot", str(tmp_path)]) == ExitCode.OK
    assert "Traceback" not in capsys.readouterr().err
    assert all((tmp_path / name).stat().st_size > 10_000 for name in plots.FIGURE_NAMES)


def test_a_folder_without_a_log_is_a_usage_error(tmp_path, capsys):
    from mamba_hil.cli import main

    assert main(["plot", str(tmp_path)]) == ExitCode.USAGE
    assert "no run log at" in capsys.readouterr().err


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_the_readers_own_parsing_reads_what_the_mcap_package_reads(tmp_path, compression):
    from mcap.reader import make_reader

    path = write_log(tmp_path / "run.mcap", a_run((ch.STATE, {"t": 1.0, "state": "armed", "previous": "wait",
                                                              "reason": None})), compression)
    theirs: dict[str, list] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            theirs.setdefault(channel.topic, []).append(json.loads(message.data))
    ours = log_reader.load(path)
    assert ours.complete and ours.messages == theirs


# ----- any record on the figures' channels ------------------------------------------------------
_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False, allow_infinity=False)
                     | st.text(max_size=5), lambda inner: st.lists(inner, max_size=3)
                     | st.dictionaries(st.text(max_size=3), inner, max_size=3), max_leaves=6)
_EXTREME = st.sampled_from([0.0, -0.0, 1e-308, 1e308, -1e308, 1.7976931348623157e308, 2**63, 1e9, -1e12])


def _field_value(spec: dict) -> st.SearchStrategy:
    kinds = spec.get("type") if isinstance(spec.get("type"), list) else [spec.get("type")]
    if "number" in kinds:
        return _EXTREME | st.floats(allow_nan=False, allow_infinity=False) | _JSON
    if "array" in kinds:
        return st.lists(_EXTREME, max_size=3) | _JSON
    return _JSON


@st.composite
def hostile_records(draw) -> list[tuple[str, bytes]]:
    records = a_run()
    for _ in range(draw(st.integers(1, 4))):
        topic = draw(st.sampled_from(ch.FIGURE_CHANNELS))
        base = {ch.MISSION: MISSION, ch.GUIDANCE: guidance(2.0), ch.CONTROL: control(2.0),
                ch.CM: {"t": 2.0, "x": 1.0, "y": 0.0, "heading": 0.1},
                ch.TRUTH: {"t": 2.0, "cm_x": 1.0, "cm_y": 0.0, "heading": 0.1}}[topic]
        properties = ch.SCHEMAS[topic]["properties"]
        key = draw(st.sampled_from(sorted(properties)))
        message = {**base, key: draw(_field_value(properties[key]))}
        if draw(st.booleans()):
            message.pop(draw(st.sampled_from(sorted(message))))
        records.insert(draw(st.integers(0, len(records))), (topic, json.dumps(message).encode()))
    return records


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(records=hostile_records())
def test_any_record_is_read_and_drawn_or_refused_in_one_line(tmp_path, records):
    path = write_log(tmp_path / "run.mcap", records)
    try:
        log = log_reader.load(path, ch.FIGURE_CHANNELS)
    except log_reader.UnreadableLog as exc:
        assert "\n" not in str(exc) and "does not fit the channel's schema" in str(exc)
        return
    for draw in (plots.trajectory_figure, plots.heading_figure, plots.phi0_figure):
        draw(log).savefig(io.BytesIO(), format="png", dpi=40)


@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=300), cut=st.integers(0, 4000))
def test_any_bytes_after_a_valid_start_are_read_or_refused_without_a_crash(tmp_path_factory, data, cut):
    """Damage anywhere: the reader stops at it, or refuses in one line; never an exception of its own."""
    folder = tmp_path_factory.mktemp("damaged")
    whole = write_log(folder / "whole.mcap", a_run(), CompressionType.LZ4).read_bytes()
    damaged = folder / "run.mcap"
    damaged.write_bytes(whole[:cut] + data + whole[cut + len(data):])
    try:
        log_reader.load(damaged)
    except log_reader.UnreadableLog as exc:
        assert "\n" not in str(exc)
    except log_reader.McapError:  # not even a header, or not MCAP
        pass

