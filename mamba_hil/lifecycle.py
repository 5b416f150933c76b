"""The daemon's lifecycle: the transitions allowed between the states of :class:`mamba_vocabulary.State`."""

from __future__ import annotations

from dataclasses import dataclass

from mamba_vocabulary import State

_ALLOWED: dict[State, frozenset[State]] = {
    State.CONFIGURE: frozenset({State.WAIT, State.STOPPED, State.ABORTED}),
    State.WAIT: frozenset({State.ARMED, State.STOPPED, State.ABORTED}),
    State.ARMED: frozenset({State.RUNNING, State.WAIT, State.STOPPED, State.ABORTED}),
    State.RUNNING: frozenset({State.STOPPING, State.ABORTED}),
    State.STOPPING: frozenset({State.STOPPED, State.ABORTED}),
    State.STOPPED: frozenset({State.WAIT}),  # re-arm
    State.ABORTED: frozenset({State.WAIT}),
}

# Each state in an operator's words, and what can be done there (the commands the control loop takes
# in it: :meth:`mamba_hil.control_loop.ControlLoop.command`); "idle" is a daemon between runs.
_STATE_WORDS: dict[str, str] = {
    State.CONFIGURE: "the daemon is still configuring",
    State.WAIT: "the daemon is waiting for valid poses and every joint module (it arms itself once they report)",
    State.ARMED: "the daemon is armed already (start begins the run)",
    State.RUNNING: "a run is in progress (stop or abort ends it)",
    State.STOPPING: "the run is winding down to a stop (abort stops it at once)",
    State.STOPPED: "the run has ended (arm prepares the next)",
    State.ABORTED: "the run was aborted (arm prepares the next)",
    "idle": "no run is in progress (arm starts the next one)",
}


def refusal(command: str, state: str) -> str:
    """Why the daemon refused ``command`` in ``state``, in plain words (the reason ``ctl`` prints)."""
    return f"cannot {command} now: {_STATE_WORDS.get(state, f'the daemon is in state {state}')}"


@dataclass(frozen=True)
class Transition:
    t: float
    previous: State
    state: State
    reason: str


class Lifecycle:
    def __init__(self) -> None:
        self.state = State.CONFIGURE
        self.history: list[Transition] = []

    def can(self, new: State) -> bool:
        return new in _ALLOWED[self.state]

    def go(self, new: State, t: float, reason: str) -> Transition | None:
        """Move to ``new`` if allowed; returns the transition, or None when refused."""
        if not self.can(new):
            return None
        tr = Transition(t, self.state, new, reason)
        self.state = new
        self.history.append(tr)
        return tr

    @property
    def active(self) -> bool:
        """Whether the robot is being driven by the gait (running or winding down)."""
        return self.state in (State.RUNNING, State.STOPPING)

    @property
    def finished(self) -> bool:
        return self.state in (State.STOPPED, State.ABORTED)
