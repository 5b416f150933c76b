"""The ``mamba-hil`` command: one subcommand per module in :mod:`mamba_hil.commands`."""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import re
import sys

from mamba_core.config import ConfigError
from mamba_core.visible_text import visible
from mamba_hil import __version__
from mamba_hil.startup import StartupError
from mamba_vocabulary import ExitCode

# Each command -> the module that registers it (register(subparsers); its parser sets func(args) -> exit
# status). A command line imports only its command's module: the daemon does not load the simulator's
# compiled plant, nor a preview the daemon's links (tests/test_cli_text.py holds the table to the modules).
COMMANDS: dict[str, str] = {
    "kinematic": "mamba_hil.commands.preview",
    "dynamic": "mamba_hil.commands.preview",
    "plot": "mamba_hil.commands.plot",
    "busload": "mamba_hil.commands.busload",
    "mocap-bridge": "mamba_hil.commands.mocap_bridge",
    "gait": "mamba_hil.commands.gait_study",
    "run": "mamba_hil.commands.run",
    "demo": "mamba_hil.commands.demo",
    "sim": "mamba_hil.commands.sim",
    "ctl": "mamba_hil.commands.ctl",
    "sweep": "mamba_hil.commands.sweep",
}


DESCRIPTION = ("Topside software for an underwater snake robot: the real-time daemon, the plant simulator "
               "and the tools around them. 'mamba-hil COMMAND --help' describes each command.")
_MARKUP = re.compile(r":[a-z]+:`~?([^`]+)`|``([^`]+)``")  # reStructuredText roles and literals


def plain_text(text: str | None) -> str | None:
    """A docstring as --help shows it: ``x`` and :role:`x` become x."""
    return None if text is None else _MARKUP.sub(lambda m: m.group(1) or m.group(2), text)


def command_modules(argv: list[str] | None) -> list[str]:
    """The modules to register for ``argv``: its command's alone; none without a command (``--version``,
    or the error that one is needed); every one for top-level help (``-h`` before any command: argparse
    answers it at the top level, listing the commands) or an unknown command. ``None``: every one."""
    every = list(dict.fromkeys(COMMANDS.values()))
    if argv is None:
        return every
    position = next((k for k, word in enumerate(argv) if not word.startswith("-")), len(argv))
    if {"-h", "--help"} & set(argv[:position]):
        return every
    if position == len(argv):
        return []
    return [COMMANDS[argv[position]]] if argv[position] in COMMANDS else every


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv`` (default: every command's)."""
    parser = argparse.ArgumentParser(prog="mamba-hil", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"mamba-hil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in command_modules(argv):
        importlib.import_module(name).register(sub)
    for command in sub.choices.values():  # the commands' docstrings serve as descriptions: plain words only
        command.description = plain_text(command.description)
        for action in command._actions:
            action.help = plain_text(action.help)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"mamba-hil {args.command}: config error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except StartupError as exc:  # a missing interface, a port in use, an unwritable folder ...
        print(f"mamba-hil {args.command}: {visible(str(exc))}", file=sys.stderr)
        return ExitCode.USAGE
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED
    except BrokenPipeError:  # output piped into e.g. head: not an error of ours
        sys.stderr.close()
        return 0


def entry() -> None:
    """The ``mamba-hil`` console script. Once the command and every exit handler are done, the process
    ends without the interpreter's teardown: freeing numba's compiled plant alone kept every simulated
    run waiting 0.2-0.5 s after its last file was closed (docs/benchmarks.md)."""
    code: list[int] = []
    atexit.register(_end_at_once, code)  # registered before any other: runs after every other exit handler
    code.append(main())
    sys.exit(code[0])


def _end_at_once(code: list[int]) -> None:
    if not code:  # main() raised: the interpreter reports it and ends as usual
        return
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed, or a reader gone
            pass
    os._exit(code[0])


if __name__ == "__main__":
    entry()
