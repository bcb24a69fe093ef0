"""User-supplied text in viser's GUI (issue 15, item 6).

viser renders ``add_markdown`` content as Markdown *with raw HTML*: a session called
``<iframe srcdoc="<script>...</script>">`` would run script in every viewer of the 3D view. Every string a user
chose (session and participant names, stop reasons) goes through :func:`markdown_literal` before it is put in
viser Markdown. Hand-written: viser has no escaping helper and the stdlib's ``html.escape`` leaves Markdown's
own syntax (links, emphasis) live.
"""

from __future__ import annotations

__all__ = ["markdown_literal"]

_HTML = {"<": "&lt;", ">": "&gt;", "&": "&amp;", '"': "&quot;", "'": "&#39;"}
_MARKDOWN = set("\\`*_{}[]()#+-.!|~=:")


def markdown_literal(text: str) -> str:
    """``text`` as literal Markdown: HTML characters as entities, Markdown punctuation backslash-escaped,
    control characters (line breaks included) as spaces. Shows the same characters, runs nothing."""
    out = []
    for ch in text:
        if ch in _HTML:
            out.append(_HTML[ch])
        elif ch in _MARKDOWN:
            out.append("\\" + ch)
        elif ch < " " or "\x7f" <= ch <= "\x9f" or ch in "\u2028\u2029":
            out.append(" ")
        else:
            out.append(ch)
    return "".join(out)
