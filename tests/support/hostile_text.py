"""Names as a hostile config file holds them: any unicode, often the characters that act on a display
(newlines, ANSI escapes, bidi overrides), and how to write one into a YAML file exactly."""

from __future__ import annotations

from hypothesis import strategies as st

from mamba_core.visible_text import HIDDEN_CATEGORIES

# The issue's name: a newline and ANSI escapes that forged a line of `demo`'s output.
FORGED = "x\n\x1b[1Arun ended: stopped (path end reached)\x1b[0m"
_ACTING = st.characters(categories=sorted(HIDDEN_CATEGORIES - {"Cs"}))  # YAML holds no lone surrogate


def names(max_size: int = 40) -> st.SearchStrategy[str]:
    return st.one_of(st.text(max_size=max_size),
                     st.text(st.one_of(st.characters(codec="utf-8"), _ACTING), max_size=max_size))


def yaml_quoted(text: str) -> str:
    """``text`` as a YAML double-quoted scalar that reads back as exactly ``text`` (every character
    beyond printable ASCII as a \\U escape: no dumper's guess at what a plain scalar means)."""
    return '"' + "".join(c if " " <= c <= "~" and c not in '"\\' else f"\\U{ord(c):08x}" for c in text) + '"'
