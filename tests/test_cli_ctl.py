"""What ``ctl`` prints when the daemon refuses a command: plain words saying why and what works there,
never an enum's repr (``<Command.ARM: 'arm'> is not allowed in state armed``)."""

from __future__ import annotations

import pytest

from drivers.wire_json import CommandRequest
from mamba_hil.commands import ctl
from mamba_hil.zenoh_session import command_answer
from mamba_vocabulary import Command, State

STATES = [*State, "idle"]  # "idle": a --persist daemon between runs


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("command", list(Command))
def test_a_refusal_says_in_plain_words_why(command, state):
    reply = command_answer(CommandRequest(command, id="c1"), lambda: str(state), lambda _: False)
    assert not reply.accepted and reply.id == "c1" and reply.state == str(state)
    reason = reply.reason
    assert reason.startswith(f"cannot {command.value} now: "), reason
    assert "<" not in reason and "Command." not in reason and "State." not in reason and "'" not in reason, reason


def test_the_issue_s_refusal():
    reply = command_answer(CommandRequest(Command.ARM), lambda: "armed", lambda _: False)
    assert reply.reason == "cannot arm now: the daemon is armed already (start begins the run)"
    assert command_answer(CommandRequest(Command.ARM), lambda: "armed", lambda _: True).reason is None


def test_ctl_prints_the_daemon_s_reason_on_one_visible_line(capsys):
    ctl._say("refused by the daemon: cannot arm now\n\x1b[2Kmamba-hil ctl: accepted")  # a hostile daemon's reason
    err = capsys.readouterr().err
    assert err == "mamba-hil ctl: refused by the daemon: cannot arm now\\n\\x1b[2Kmamba-hil ctl: accepted\n"
