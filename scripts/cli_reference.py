"""The docs' CLI reference (``cli.md``), generated from ``swaap``'s own argparse parser.

It is an mkdocs hook (``hooks:`` in ``mkdocs.yml``): every ``mkdocs build`` renders the page
afresh from :func:`swaap.cli.build_parser`, so the reference cannot drift from the code and no
copy of it is kept in ``docs/``. Run on its own, it prints the same Markdown (or writes it with
``--out``), for reading it without building the site:

    python scripts/cli_reference.py [--out cli.md]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = "cli.md"
WIDTH = 100  # usage lines are wrapped at this width, whatever the terminal

INTRO = """\
# CLI reference

Every `swaap` verb with its arguments, generated from the command's own parser each time the site
is built (`scripts/cli_reference.py`), so it always matches the installed code. `swaap VERB --help`
prints the same text. Worked examples of each verb are in [Getting started](getting-started.md)
and [Concepts](concepts.md).
"""


def _parser() -> argparse.ArgumentParser:
    if str(ROOT / "src") not in sys.path:  # a build outside the project's venv still finds swaap
        sys.path.insert(0, str(ROOT / "src"))
    from swaap.cli import build_parser

    return build_parser()


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell (no pipes, no HTML, one line)."""
    text = " ".join(text.split())
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace("|", "\\|")


def _help(action: argparse.Action, prog: str) -> str:
    """The action's help with argparse's ``%(default)s``-style fields filled in."""
    if not action.help or action.help == argparse.SUPPRESS:
        return ""
    params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    params["prog"] = prog
    for key in ("choices", "default"):
        value = params.get(key)
        if isinstance(value, list | tuple | set | dict):
            params[key] = ", ".join(map(str, value))
    try:
        return action.help % params
    except (KeyError, TypeError, ValueError):
        return action.help


def _names(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    metavar = ""
    if action.nargs != 0:
        shown = action.dest.upper()
        if isinstance(action.metavar, str):
            shown = action.metavar
        elif action.metavar is not None:
            shown = " ".join(action.metavar)
        elif action.choices is not None:
            shown = "{" + ",".join(map(str, action.choices)) + "}"
        metavar = f" {shown}" + (" ..." if action.nargs in ("+", "*") else "")
    return ", ".join(f"`{name}{metavar}`" for name in action.option_strings)


def _default(action: argparse.Action) -> str:
    if action.required or not action.option_strings or action.nargs == 0:
        return "required" if action.required else ""
    if action.default in (None, argparse.SUPPRESS, []):
        return ""
    value = action.default
    if isinstance(value, list | tuple):
        value = " ".join(map(str, value))
    return f"`{value}`"


def _usage(parser: argparse.ArgumentParser) -> str:
    formatter = argparse.HelpFormatter(prog=parser.prog, width=WIDTH)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    return formatter.format_help().strip()


def _arguments(parser: argparse.ArgumentParser) -> tuple[list[str], list[tuple]]:
    """The table rows of a parser's own arguments, and its sub-verbs with their help lines."""
    rows, children = [], []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            children += [(sub, helps.get(name)) for name, sub in action.choices.items()]
            continue
        text = _cell(_help(action, parser.prog))
        rows.append(f"| {_names(action)} | {_default(action)} | {text} |")
    if rows:
        rows = ["| argument | default | what it does |", "|---|---|---|", *rows, ""]
    return rows, children


def _section(parser: argparse.ArgumentParser, summary: str | None, level: int) -> list[str]:
    """A verb's heading, description, usage and arguments, then its sub-verbs (``zoo``)."""
    lines = [f"{'#' * level} `{parser.prog}`", ""]
    text = parser.description or summary
    if text:
        lines += [" ".join(text.split()), ""]
    lines += ["```text", _usage(parser), "```", ""]
    rows, children = _arguments(parser)
    lines += rows
    for sub, help_text in children:
        lines += _section(sub, help_text, min(level + 1, 4))
    return lines


def render() -> str:
    """The whole reference page as Markdown."""
    parser = _parser()
    rows, verbs = _arguments(parser)
    names = [sub.prog.split()[-1] for sub, _ in verbs]
    lines = [INTRO, "Verbs: " + ", ".join(f"[`{name}`](#swaap-{name})" for name in names), ""]
    lines += ["## Options before the verb", "", "```text", _usage(parser), "```", "", *rows]
    for sub, help_text in verbs:
        lines += _section(sub, help_text, 2)
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------- the mkdocs hook
def on_files(files, config):
    """Add the generated page to the site (replacing a ``docs/cli.md`` if one was written)."""
    from mkdocs.structure.files import File

    stale = files.get_file_from_path(PAGE)
    if stale is not None:
        files.remove(stale)
    files.append(File.generated(config, PAGE, content=render()))
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the page here (else print it)")
    args = ap.parse_args(argv)
    text = render()
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
