"""Text from users and files, shown in the viewer's markdown panels as text.

viser renders markdown with its raw HTML (unsanitised), so a title such as
``<img src=x onerror=...>`` or a frame file named so would run in every browser that shows it.
:func:`md_text` makes any string literal text inside markdown.
"""

from __future__ import annotations

import html
import re

#: CommonMark's backslash-escapable ASCII punctuation (``<``, ``>``, ``&`` are HTML-escaped instead).
_MARKDOWN = re.compile(r"([\\`*_{}\[\]()#+\-.!|~^=:\"'])")


def md_text(value: object) -> str:
    """``str(value)`` as markdown that renders exactly that text on one line: HTML's ``& < >``
    as entities, markdown's punctuation backslash-escaped, line breaks as spaces."""
    text = " ".join(str(value).split("\n"))
    return _MARKDOWN.sub(r"\\\1", html.escape(text, quote=False))
