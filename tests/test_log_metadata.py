"""The run's MCAP tells what ran on its own: the software that wrote it (a Metadata record) and the run's
resolved configuration (an Attachment), read back with the mcap package's own reader."""

from __future__ import annotations

import subprocess

import pytest
from mcap.reader import make_reader

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil import __version__
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader, log_writer, run_folder
from mamba_hil.run_log.log_writer import LogWriter
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS


@pytest.mark.parametrize("own_process", [True, False], ids=["writer process", "one core: in the run's process"])
def test_the_log_carries_the_software_and_the_runs_configuration(tmp_path, own_process):
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    config = run_folder.write_config(tmp_path, mission)
    with LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=own_process) as writer:
        writer.write(ch.MISSION, ch.mission_message(mission), 0.0)
    with open(tmp_path / "run.mcap", "rb") as stream:
        reader = make_reader(stream)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    software = metadata[log_writer.RUN_METADATA]
    assert software["version"] == __version__ and software["python"] and software["foxglove-sdk"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=CONFIG_DIR).stdout.strip()
    if head:  # a checkout: the commit it ran (with -dirty when the tree had changes)
        assert software["commit"].removesuffix("-dirty") == head
    attached = attachments[run_folder.CONFIG_NAME]
    assert attached.data == config.read_bytes() and attached.media_type == "application/yaml"
    assert attached.log_time == LOCKSTEP_START_EPOCH_NS
    log = log_reader.load(tmp_path / "run.mcap")  # the project's reader: the metadata too, and the messages as before
    assert log.metadata[log_writer.RUN_METADATA] == software and log.count(ch.MISSION) == 1 and log.complete


def test_a_log_outside_a_run_folder_has_the_software_but_no_configuration(tmp_path):
    with LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=False):
        pass
    with open(tmp_path / "run.mcap", "rb") as stream:
        reader = make_reader(stream)
        assert [m.name for m in reader.iter_metadata()] == [log_writer.RUN_METADATA]
        assert list(reader.iter_attachments()) == []
