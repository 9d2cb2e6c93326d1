"""A griffe extension for the docs site: swaap's docstrings in Markdown that mkdocstrings renders.

The docstrings are written with reStructuredText habits that Markdown shows literally; before
mkdocstrings renders a docstring this rewrites, in the text it renders only (the source is left
as it is):

* cross-reference roles, ``:func:`swaap.metrics.delta_d``` → ``swaap.metrics.delta_d`` in code,
  ``:class:`~a.b.Name``` → ``Name`` (the rendered page has no link, so no link can break);
* a literal-block marker, ``text::`` → ``text:`` (the indented block after it stays code);
* simple tables (``====  ====`` borders) → Markdown tables;
* definition lists (a term line with its indented text right under it) → the term in bold, then
  its text.

``mkdocs.yml`` loads it with the python handler's ``extensions`` option.
"""

from __future__ import annotations

import re
import textwrap

from griffe import Extension

ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|attr|data|obj|exc|const):`(~?)([^`]+)`")
BORDER = re.compile(r"^=+( +=+)+ *$")
LIST_ITEM = re.compile(r"^(\d+\.|[*+-]) ")


def _role(match: re.Match) -> str:
    short, target = match.group(1), match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if short else target}`"


def _table(lines: list[str]) -> list[str] | None:
    """An RST simple table (border, header, border, body, border) as Markdown, else None."""
    borders = [i for i, line in enumerate(lines) if BORDER.match(line)]
    if len(borders) != 3 or borders[0] != 0 or borders[2] != len(lines) - 1:
        return None
    spans = [m.span() for m in re.finditer(r"=+", lines[0])]
    starts = [s for s, _ in spans]
    columns = list(zip(starts, [*starts[1:], None], strict=True))  # the last runs to the line's end

    def cells(line: str) -> str:
        return "| " + " | ".join(line[a:b].strip().replace("|", "\\|") for a, b in columns) + " |"

    header = [cells(line) for line in lines[1 : borders[1]] if line.strip()]
    body = [cells(line) for line in lines[borders[1] + 1 : -1] if line.strip()]
    if len(header) != 1:
        return None
    return [header[0], "|" + "---|" * len(spans), *body]


def rst_to_markdown(text: str) -> str:
    """The docstring ``text`` with the rewrites above."""
    lines = ROLE.sub(_role, text).splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if BORDER.match(line):
            end = i + 1
            while end < len(lines) and lines[end].strip():
                end += 1
            table = _table(lines[i:end])
            if table is not None:
                out += table
                i = end
                continue
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        is_term = (
            line.strip()
            and not line.startswith(" ")
            and not LIST_ITEM.match(line)
            and not line.rstrip().endswith("::")
            and (not out or not out[-1].strip())
            and nxt.startswith("    ")
        )
        if is_term:
            end = i + 1
            while end < len(lines) and (not lines[end].strip() or lines[end].startswith("    ")):
                end += 1
            body = textwrap.dedent("\n".join(lines[i + 1 : end]))
            out += [f"**{line.strip()}**", "", *body.split("\n")]
            i = end
            continue
        if line.rstrip().endswith("::"):
            line = line.rstrip()[:-2].rstrip()
            line = f"{line}:" if line else ""
        out.append(line)
        i += 1
    return "\n".join(out)


class RstToMarkdown(Extension):
    """Rewrites each object's docstring as it is loaded (see the module docstring)."""

    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
