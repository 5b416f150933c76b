"""The one error type of configuration loading."""

from __future__ import annotations

from pathlib import Path

from mamba_core.visible_text import visible


class ConfigError(ValueError):
    """An invalid configuration: names the file and the field path.

    ``str(err)`` is always one line: ``<file>: <field.path>: <what is wrong>``, with any control
    character of the file's name, a key or the message written as its escape.
    """

    def __init__(self, file: Path | str, field: str, message: str, more: int = 0) -> None:
        self.file = str(file)
        self.field = field
        self.message = " ".join(message.split())
        self.more = more
        text = f"{self.file}: {field or '<top level>'}: {self.message}"
        if more:
            text += f" (and {more} more error{'s' if more > 1 else ''})"
        super().__init__(visible(text))
