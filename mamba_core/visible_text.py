"""Text a person reads on a console, in a log or in a viewer: never a character that acts instead of showing.

A newline in a name read from a file would start a line of its own in the log ("run ended: ..." forged),
an ANSI escape would recolour or erase the terminal, a bidi override would reorder what follows. Names are
refused at load when they hold one (:func:`mamba_core.config.base.line`); whatever free text still reaches
an output (a scenario's description, an exception's message, a reply from the network) goes through
:func:`visible` at the edge, which writes each such character as its Python escape (``\\n``, ``\\x1b``,
``\\u202e``).
"""

from __future__ import annotations

import unicodedata

# Unicode categories that act rather than show: controls (C0, DEL, C1: newline, ESC, CSI), format
# characters (bidi overrides, zero-width joiners), lone surrogates (not encodable as UTF-8), and the
# line and paragraph separators some viewers break lines at.
HIDDEN_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})


def is_hidden(char: str) -> bool:
    """Whether ``char`` acts on the display instead of showing as itself."""
    return unicodedata.category(char) in HIDDEN_CATEGORIES


def first_hidden(text: str) -> int | None:
    """The index of the first hidden character of ``text``, or None."""
    if text.isprintable():  # fast path: every hidden character is also non-printable
        return None
    return next((k for k, char in enumerate(text) if is_hidden(char)), None)


def visible(text: str, keep: str = "") -> str:
    """``text`` with each hidden character (except those in ``keep``, e.g. ``"\\n"`` for a multi-line
    report) written as its escape, so it shows as what it is and the output's lines stay its own."""
    if text.isprintable():
        return text
    return "".join(repr(char)[1:-1] if is_hidden(char) and char not in keep else char for char in text)
