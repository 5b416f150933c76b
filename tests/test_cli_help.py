"""Every command says what it does and every option what it means, in --help; --log-level has one
default. Walks the whole argparse tree (``sweep``'s own two parsers included), so a new option
without help text fails here."""

from __future__ import annotations

import argparse

from mamba_hil.cli import build_parser
from mamba_hil.commands import sweep
from mamba_hil.run_log import service_log


def _commands(parser: argparse.ArgumentParser, prefix: str = "mamba-hil"):
    """(name, parser) of every command below ``parser``, nested subcommands included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield f"{prefix} {name}", sub
                yield from _commands(sub, f"{prefix} {name}")


def every_parser() -> dict[str, argparse.ArgumentParser]:
    # `sweep` hands its words to one of its own parsers (`sweep SPEC ...`, `sweep plot DIR ...`):
    # those are what `mamba-hil sweep --help` and `mamba-hil sweep plot --help` show.
    parsers = dict(_commands(build_parser()))
    parsers["mamba-hil sweep"] = sweep._run_parser()
    parsers["mamba-hil sweep plot"] = sweep._plot_parser()
    return parsers


def test_the_tree_holds_every_command():
    assert {"mamba-hil run", "mamba-hil demo", "mamba-hil sweep", "mamba-hil sweep plot", "mamba-hil kinematic"} \
        <= set(every_parser())


def test_every_command_has_a_description_and_every_option_help():
    missing = []
    for name, parser in every_parser().items():
        if not (parser.description or "").strip():
            missing.append(f"{name}: no description")
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not (action.help or "").strip() or action.help == argparse.SUPPRESS:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}: no help")
    assert not missing, missing


def test_log_level_has_one_default_for_every_command():
    defaults = {name: action.default for name, parser in every_parser().items()
                for action in parser._actions if "--log-level" in action.option_strings}
    assert {"mamba-hil run", "mamba-hil sim", "mamba-hil demo", "mamba-hil mocap-bridge"} <= set(defaults)
    assert set(defaults.values()) == {service_log.DEFAULT_LEVEL}, defaults
