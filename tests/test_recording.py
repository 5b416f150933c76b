"""The run recorder and the log reader: schemas, round trip, bad messages, flushing, truncation."""

from __future__ import annotations

import json
import math
import sys
import threading

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import make_reader

from mamba_core.config import DEFAULT_SCENARIO, load_mission
from mamba_hil import foxglove_view
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader
from mamba_hil.run_log.recording import RunRecorder, encode_json
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS

N_JOINTS = 9
MISSION_MESSAGE = ch.mission_message(load_mission(DEFAULT_SCENARIO))


def sample_messages(t: float) -> dict[str, dict]:
    """One valid message per channel at time t."""
    return {
        ch.MISSION: MISSION_MESSAGE,
        ch.STATE: {"t": t, "state": "running", "previous": "armed", "reason": None},
        ch.POSE: {"t": t, "stamp": 12.5 + t, "frame": 1250, "x": 1.25, "y": -0.5, "z": 0.1, "heading": 0.3,
                  "valid": True, "source": "qtm"},
        ch.CM: {"t": t, "x": 1.0, "y": -0.45, "heading": 0.31},
        ch.GUIDANCE: {"t": t, "mode": 2, "obstacle": "obstacle", "segment": 0, "cross_track": -0.45,
                      "theta_ref_raw": 0.7, "theta_ref_smoothed": 0.5, "theta_ref_filtered": 0.45,
                      "theta_ref_rate": 0.02, "switched": True},
        ch.CONTROL: {"t": t, "phi0": -0.1, "heading": 0.3, "heading_rate": 0.01, "heading_error": -0.15},
        ch.JOINT_REFS: {"t": t, "enable": True, "horizontal": [0.1 * k - 0.4 for k in range(N_JOINTS)],
                        "vertical": [0.0] * N_JOINTS},
        ch.MODULE_STATUS: {"t": t, "node_id": [3, 5], "rx_t": [t - 0.004, t - 0.003], "sequence": [9, 9],
                           "angle": [0.12, None], "temperature_c": [31.5, 70.5], "enabled": [True, True],
                           "mode": ["tracking", "hold"], "leak": [False, True],
                           "faults": [[], ["leak", "over_temperature"]], "applied_counter": [17, None]},
        ch.FAULTS: {"t": t, "kind": "leak", "severity": "stop", "node_id": 5, "message": "water in module 5"},
        ch.LOOP_TIMING: {"t": t, "period": 0.0201, "compute": 0.0007, "overruns": 0},
        ch.TRUTH: {"t": t, "cm_x": 1.01, "cm_y": -0.44, "heading": 0.305},
        ch.QTM_CAPTURE: {"t": t, "event": "saved", "file": "run.qtm", "message": "QTM measurement saved as run.qtm"},
        ch.OBSTACLES: {"t": t, "name": ["crossing", "buoy"], "x": [10.0, 3.0], "y": [-2.5 + 0.05 * t, -1.0],
                       "vx": [0.0, None], "vy": [0.05, None], "lost": [False, True]},
    }


def test_every_channel_has_a_valid_json_schema_that_its_sample_message_fits():
    assert set(ch.SCHEMAS) == set(sample_messages(0.0))
    for name, schema in ch.SCHEMAS.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.validate(sample_messages(1.0)[name], schema)


def test_round_trip_gives_back_every_message_equal(tmp_path):
    path = tmp_path / "run.mcap"
    written: dict[str, list[dict]] = {}
    with RunRecorder(path) as rec:
        for k in range(30):
            t = 0.02 * k
            for name, message in sample_messages(t).items():
                if name == ch.MISSION and k:
                    continue
                assert rec.write(name, message, t)
                written.setdefault(name, []).append(message)
            rec.flush_if_due(wall_now=0.1 * k)
        counts = dict(rec.counts)
    log = log_reader.load(tmp_path)  # a run folder resolves to its run.mcap
    assert log.complete and log.undecodable == 0
    assert log.messages == written
    assert log.counts == {name: len(msgs) for name, msgs in written.items()}
    assert counts == {**log.counts, **dict.fromkeys(foxglove_view.SCHEMAS, 0)}  # nothing derived: no RunOutputs
    assert log.mission == written[ch.MISSION][0]
    np.testing.assert_allclose(log.column(ch.CONTROL, "t"), 0.02 * np.arange(30))
    assert log.column(ch.JOINT_REFS, "horizontal").shape == (30, N_JOINTS)
    assert log.column(ch.GUIDANCE, "switched").dtype == bool


def test_file_is_a_standard_mcap_with_json_schemas_and_indexed_timestamps(tmp_path):
    path = tmp_path / "run.mcap"
    with RunRecorder(path) as rec:
        rec.write(ch.CONTROL, sample_messages(2.5)[ch.CONTROL], 2.5)
        rec.write(ch.CM, sample_messages(3.0)[ch.CM], 3.0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        own = [c for c in summary.channels.values() if c.topic in ch.CHANNELS]
        assert {c.topic for c in summary.channels.values()} == {*ch.CHANNELS, *foxglove_view.SCHEMAS}
        assert all(c.message_encoding == "json" for c in own)
        assert all(summary.schemas[c.schema_id].encoding == "jsonschema" for c in own)
        assert summary.statistics.message_count == 2
        got = [(c.topic, m.log_time, m.publish_time, json.loads(m.data)["t"]) for _, c, m in reader.iter_messages()]
    start = LOCKSTEP_START_EPOCH_NS  # log_time is Unix time: the run's start + t
    assert got == [(ch.CONTROL, start + 2_500_000_000, start + 2_500_000_000, 2.5),
                   (ch.CM, start + 3_000_000_000, start + 3_000_000_000, 3.0)]


def test_numpy_values_are_written_as_plain_json(tmp_path):
    with RunRecorder(tmp_path / "run.mcap") as rec:
        ok = rec.write(ch.JOINT_REFS, {"t": np.float64(1.0), "enable": np.bool_(True),
                                       "horizontal": np.linspace(-0.2, 0.2, N_JOINTS, dtype=np.float32),
                                       "vertical": np.zeros(N_JOINTS)}, np.float64(1.0))
        assert ok
        assert rec.write(ch.LOOP_TIMING, {"t": 1.0, "period": np.float32(0.02), "compute": np.float64(0.001),
                                          "overruns": np.int64(4)}, 1.0)
    log = log_reader.load(tmp_path / "run.mcap")
    refs = log.channel(ch.JOINT_REFS)[0]
    assert refs["enable"] is True and refs["vertical"] == [0.0] * N_JOINTS
    np.testing.assert_allclose(refs["horizontal"], np.linspace(-0.2, 0.2, N_JOINTS), rtol=1e-6)
    timing = log.channel(ch.LOOP_TIMING)[0]
    assert timing["overruns"] == 4 and type(timing["overruns"]) is int
    assert timing["period"] == pytest.approx(0.02) and timing["compute"] == 0.001


BAD_WRITES = [
    (ch.CONTROL, {"t": 1.0, "heading": 0.1, "heading_rate": 0.0, "heading_error": 0.0}, 1.0, "missing key 'phi0'"),
    (ch.CONTROL, {"t": 1.0, "phi0": math.nan, "heading": 0.1, "heading_rate": 0.0, "heading_error": 0.0}, 1.0,
     "not JSON compliant"),
    (ch.JOINT_REFS, {"t": 1.0, "enable": True, "horizontal": [0.0, math.inf], "vertical": []}, 1.0,
     "not JSON compliant"),
    (ch.CM, {"t": 1.0, "x": "1.0", "y": 0.0, "heading": 0.0}, 1.0, "'x' has the wrong type"),
    (ch.CM, {"t": 1.0, "x": True, "y": 0.0, "heading": 0.0}, 1.0, "'x' has the wrong type"),
    (ch.CM, {"t": 1.0, "x": None, "y": 0.0, "heading": 0.0}, 1.0, "'x' has the wrong type"),
    (ch.GUIDANCE, {**sample_messages(1.0)[ch.GUIDANCE], "mode": 3}, 1.0, "'mode' = 3 is not one of"),
    (ch.STATE, {"t": 1.0, "state": "dancing", "previous": None, "reason": None}, 1.0, "is not one of"),
    (ch.LOOP_TIMING, {"t": 1.0, "period": 0.02, "compute": 0.001, "overruns": 0, "extra": object()}, 1.0,
     "not JSON serialisable"),
    (ch.CM, [1.0, 2.0], 1.0, "not an object"),
    ("/nonsense", {"t": 1.0}, 1.0, "unknown channel"),
    (ch.CM, {"t": 1.0, "x": 0.0, "y": 0.0, "heading": 0.0}, math.nan, "bad time"),
    (ch.CM, {"t": 1.0, "x": 0.0, "y": 0.0, "heading": 0.0}, -1.0, "bad time"),
    (ch.CM, {"t": 1.0, "x": 0.0, "y": 0.0, "heading": 0.0}, "soon", "bad time"),
]


@pytest.mark.parametrize(("channel", "message", "t", "reason"), BAD_WRITES)
def test_a_bad_message_becomes_a_fault_entry_and_the_log_goes_on(tmp_path, channel, message, t, reason):
    good = sample_messages(2.0)[ch.CM]
    with RunRecorder(tmp_path / "run.mcap") as rec:
        assert rec.write(ch.CM, sample_messages(0.5)[ch.CM], 0.5)
        assert rec.write(channel, message, t) is False
        assert rec.write(ch.CM, good, 2.0)
        assert rec.rejected == 1 and rec.counts[ch.FAULTS] == 1 and rec.counts[ch.CM] == 2
    log = log_reader.load(tmp_path / "run.mcap")
    assert log.channel(ch.CM)[-1] == good and log.count(ch.CM) == 2
    [fault] = log.channel(ch.FAULTS)
    assert fault["kind"] == "log_rejected" and fault["node_id"] is None
    assert fault["message"].startswith(f"{channel}:") and reason in fault["message"]
    jsonschema.validate(fault, ch.SCHEMAS[ch.FAULTS])


def test_write_after_close_is_refused_without_error(tmp_path):
    rec = RunRecorder(tmp_path / "run.mcap")
    rec.close()
    rec.close()
    assert rec.write(ch.CM, sample_messages(1.0)[ch.CM], 1.0) is False
    rec.flush_if_due(100.0)
    assert log_reader.load(tmp_path / "run.mcap").complete


def test_flush_if_due_puts_data_on_disk_only_once_the_interval_has_passed(tmp_path):
    path = tmp_path / "run.mcap"
    rec = RunRecorder(path, flush_interval_s=0.5)
    rec.flush_if_due(10.0)  # the first call starts the timer
    rec.write(ch.CM, sample_messages(0.0)[ch.CM], 0.0)
    rec.flush_if_due(10.4)
    assert log_reader.load(path).count(ch.CM) == 0
    rec.flush_if_due(10.5)
    reread = log_reader.load(path)
    assert reread.count(ch.CM) == 1 and not reread.complete
    rec.close()


def test_a_log_cut_anywhere_reads_back_a_prefix_of_what_was_written(tmp_path):
    full_path = tmp_path / "full.mcap"
    with RunRecorder(full_path, flush_interval_s=0.5) as rec:
        for k in range(200):
            t = 0.02 * k
            for name in (ch.CONTROL, ch.JOINT_REFS, ch.GUIDANCE):
                rec.write(name, sample_messages(t)[name], t)
            rec.flush_if_due(0.1 * k)  # a complete chunk every 5 ticks
    data = full_path.read_bytes()
    full = log_reader.load(full_path).messages
    header_end = 8 + 9 + int.from_bytes(data[9:17], "little")  # magic, then the Header record
    cut_path = tmp_path / "cut.mcap"
    seen = set()
    for cut in range(0, len(data), max(1, len(data) // 97)):
        cut_path.write_bytes(data[:cut])
        if cut < header_end:
            with pytest.raises(McapError, match="no MCAP header"):
                log_reader.load(cut_path)
            continue
        log = log_reader.load(cut_path)
        assert not log.complete
        for name, messages in log.messages.items():
            assert messages == full[name][: len(messages)]
        seen.add(log.count(ch.CONTROL))
    assert min(seen) == 0 and len(seen) > 10  # cuts inside the data section lose only the last chunks


def test_a_file_that_is_not_mcap_is_an_error(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(Exception, match="magic"):
        log_reader.load(path)
    with pytest.raises(FileNotFoundError):
        log_reader.load(tmp_path / "missing.mcap")


def test_to_array_converts_by_content():
    assert log_reader.to_array([1, None, 2.5]).tolist()[::2] == [1.0, 2.5]
    assert math.isnan(log_reader.to_array([1, None, 2.5])[1])
    assert log_reader.to_array([True, False]).dtype == bool
    assert log_reader.to_array([[1, 2], [3, 4]]).shape == (2, 2)
    assert log_reader.to_array(["a", None]).dtype == object
    assert log_reader.to_array([[1, 2], [3]]).dtype == object


def test_writers_on_several_threads_produce_a_consistent_log(tmp_path):
    path = tmp_path / "run.mcap"
    with RunRecorder(path, flush_interval_s=0.0) as rec:

        def statuses(node_id: int) -> None:
            for k in range(300):
                message = {**sample_messages(0.0)[ch.FAULTS], "node_id": node_id, "message": str(k)}
                rec.write(ch.FAULTS, message, 0.02 * k)
                rec.flush_if_due(float(k))

        threads = [threading.Thread(target=statuses, args=(node,)) for node in (1, 3, 5, 7)]
        interval = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)  # switch threads often, so that unguarded writes would interleave
        try:
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        finally:
            sys.setswitchinterval(interval)
    log = log_reader.load(path)
    assert log.complete and log.count(ch.FAULTS) == 1200
    for node in (1, 3, 5, 7):
        counters = [int(m["message"]) for m in log.channel(ch.FAULTS) if m["node_id"] == node]
        assert counters == list(range(300))


_json_leaves = st.none() | st.booleans() | st.integers(min_value=-(2**80), max_value=2**80) | st.floats() | st.text(max_size=8)
_json_values = st.recursive(_json_leaves, lambda inner: st.lists(inner, max_size=4)
                            | st.dictionaries(st.text(max_size=4), inner, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=6), _json_values, max_size=6))
def test_the_log_encoder_agrees_with_the_standard_one(message):
    """The fast encoder stores what the standard library's strict one would (same values once decoded)
    and refuses what it refuses: NaN and infinities (which orjson alone would write as null)."""
    strict = json.JSONEncoder(allow_nan=False, separators=(",", ":"))
    try:
        expected = strict.encode(message)
    except ValueError:
        with pytest.raises(ValueError):
            encode_json(message)
        return
    assert json.loads(encode_json(message)) == json.loads(expected)
