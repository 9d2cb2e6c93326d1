"""Command-line flags generated from config dataclasses.

Each field of a config becomes one flag named like it (``poison_steps`` → ``--poison-steps``),
typed by its annotation, with the field's docstring as its help text and the config's default
shown beside it. Only the flags a user gives reach the namespace
(``argparse.SUPPRESS``), so :func:`config_overrides` returns exactly what was set on the command
line, to be applied over a preset. Fields of other types (dicts, nested configs) are left to
``--set FIELD=VALUE``, which every verb built this way also accepts.

An old flag name that recorded commands still use is kept as a hidden alias
(:func:`add_alias`): it sets the same field and prints a one-line deprecation note.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import sys
import textwrap
import types
import typing
from typing import Any


def check_fields(cls: type, d: dict[str, Any], what: str) -> None:
    """``ValueError`` naming the keys of ``d`` that are not fields of the dataclass ``cls``
    (``what`` names the config in the message), with the known ones."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {what} fields {unknown}; known: {sorted(names)}")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}``: the string literal after each annotated field of ``cls`` (and of
    its dataclass bases), whitespace collapsed."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def flag_name(field: str, prefix: str = "") -> str:
    """``--PREFIXfield-name``."""
    return "--" + prefix + field.replace("_", "-")


def _unwrap(kind: Any) -> tuple[Any, bool]:
    """(the type, whether None is allowed) of an annotation ``X`` or ``X | None``."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else kind), True
    return kind, False


def _scalar(base: type, optional: bool):
    def parse(text: str):
        if optional and text.lower() in ("none", "null"):
            return None
        return base(text)

    parse.__name__ = base.__name__  # argparse names the type in its errors
    return parse


def add_config_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    prefix: str = "",
    skip: tuple[str, ...] = (),
    choices: dict[str, tuple[str, ...]] | None = None,
    defaults: Any = None,
) -> list[str]:
    """Add one flag per field of the dataclass ``cls`` (not those in ``skip``) and return the
    fields that got one. ``choices`` restricts string fields; ``defaults`` (an instance) gives
    the defaults shown in the help (the class's when None). Flags are stored under
    ``PREFIX_field`` with ``-`` of the prefix as ``_``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    shown = defaults if defaults is not None else None
    added = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        base, optional = _unwrap(hints[f.name])
        kw: dict[str, Any] = {"dest": _dest(f.name, prefix), "default": argparse.SUPPRESS}
        if base is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif base in (int, float, str):
            kw["type"] = _scalar(base, optional)
            kw["metavar"] = base.__name__.upper()
        elif typing.get_origin(base) in (list, tuple) and typing.get_args(base):
            item = typing.get_args(base)[0]
            if item not in (int, float, str):
                continue
            kw.update(type=item, nargs="+", metavar=item.__name__.upper())
        else:
            continue  # dicts, nested configs: --set
        if choices and f.name in choices:
            kw["choices"] = choices[f.name]
        default = getattr(shown, f.name) if shown is not None else _default(f)
        doc = docs.get(f.name, "")
        shown_default = "" if default is None else f" (default: {default})"  # None: see the doc
        kw["help"] = (doc + shown_default).replace("%", "%%").strip() or f.name
        parser.add_argument(flag_name(f.name, prefix), **kw)
        added.append(f.name)
    return added


def _dest(field: str, prefix: str) -> str:
    return prefix.replace("-", "_") + field


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def add_alias(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    old: str,
    field: str,
    type: Any = None,
    prefix: str = "",
    const: Any = None,
) -> None:
    """A hidden old flag ``old`` that sets ``field`` (to its value, or to ``const`` for a
    switch such as ``--no-pca``), with a one-line deprecation note when used."""
    new = flag_name(field, prefix)
    dest = _dest(field, prefix)

    class Deprecated(argparse.Action):
        def __call__(self, p, namespace, values, option_string=None):
            print(f"note: {old} is now {new}", file=sys.stderr)
            setattr(namespace, dest, const if const is not None else values)

    kw: dict[str, Any] = {"dest": dest, "default": argparse.SUPPRESS, "help": argparse.SUPPRESS}
    if const is not None:
        kw["nargs"] = 0
    else:
        kw["type"] = type
    parser.add_argument(old, action=Deprecated, **kw)


def config_overrides(args: argparse.Namespace, cls: type, prefix: str = "") -> dict[str, Any]:
    """The fields of ``cls`` set on the command line (by their flag or an alias)."""
    out = {}
    for f in dataclasses.fields(cls):
        dest = _dest(f.name, prefix)
        if hasattr(args, dest):
            out[f.name] = getattr(args, dest)
    return out


def parse_set(items: list[str], cls: type) -> dict:
    """``--set FIELD=VALUE`` items for the dataclass ``cls``: the value is read as JSON (numbers,
    true/false, null, lists) or else kept as a string, then checked against the field's type (a
    ConfigError such as ``--set num_elites: expected an integer, got 'abc'``); an unknown field
    is an error."""
    from swaap.runner.config import ConfigError, _check_type

    fields = {f.name for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"error: --set expects FIELD=VALUE, got {item!r}")
        if name not in fields:
            raise SystemExit(
                f"error: --set {name}: unknown {cls.__name__} field; known: {sorted(fields)}"
            )
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        try:
            out[name] = _check_type(f"--set {name}", value, hints[name])
        except ConfigError as first:
            try:  # a string field given text that JSON reads otherwise (model_size=5) keeps it
                out[name] = _check_type(f"--set {name}", raw, hints[name])
            except ConfigError:
                raise first from None
    return out


def add_set_flag(parser: argparse.ArgumentParser, cls: type, example: str) -> None:
    """``--set FIELD=VALUE`` (repeatable) for any field of ``cls``, e.g. ``example``."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help=f"override any {cls.__name__} field, e.g. --set {example} (repeatable; JSON values)",
    )


def overrides(args: argparse.Namespace, cls: type, prefix: str = "") -> dict[str, Any]:
    """``--set`` items, then the generated flags (which win), for ``cls``."""
    return parse_set(getattr(args, "set", []) or [], cls) | config_overrides(args, cls, prefix)


PLANNER_SET_HELP = (
    "override a field of the victim's planner, e.g. --set num_samples=256 --set horizon=5 "
    "(repeatable; JSON values; num_samples also caps the elites and policy trajectories)"
)


def add_planner_set_flag(parser: argparse.ArgumentParser) -> None:
    """``--set FIELD=VALUE`` for the planner's settings (verbs whose model is loaded, not
    configured: evaluate, collect)."""
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help=PLANNER_SET_HELP
    )


def planner_set(model: Any, items: list[str], base: dict[str, Any] | None = None) -> dict:
    """Planner overrides from ``--set`` items over ``base``: ``num_samples`` / ``iterations`` /
    ``horizon`` through the model's :meth:`planner_overrides` (which keeps the others
    consistent), any other field as given. The planner is built once here, so a field it does
    not know fails before any work."""
    raw: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"error: --set expects FIELD=VALUE, got {item!r}")
        try:
            raw[name] = json.loads(text)
        except json.JSONDecodeError:
            raw[name] = text
    budget = {k: raw.pop(k) for k in ("num_samples", "iterations", "horizon") if k in raw}
    out = dict(base or {})
    if budget:
        out |= model.planner_overrides(**budget)
    out |= raw
    if out:
        try:
            model.make_planner(out)
        except (TypeError, ValueError) as e:
            raise ValueError(f"--set: {e}") from None
    return out


# ------------------------------------------------------------ --set for verbs without a config
_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def add_option_set_flag(parser: argparse.ArgumentParser, example: str | None) -> None:
    """``--set OPTION=VALUE`` (repeatable) for a verb whose options are not a config dataclass
    (inspect, export, report, zoo ...): any of its own options by name, read as its flag reads
    it; :func:`apply_option_set` applies it after parsing. ``example`` None: the verb has no
    options (every ``--set`` is an error that says so; the flag is there so that every verb
    takes it)."""
    text = (
        f"set any option of this verb by its name, as its flag would, e.g. --set {example} "
        "(repeatable; a flag given with another value than its default wins)"
        if example
        else "this verb has no options to set (accepted by every verb; any item is an error)"
    )
    parser.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help=text)
    parser.set_defaults(_option_set_parser=parser)


def _option_value(action: argparse.Action, text: str, item: str) -> Any:
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)) or (
        isinstance(action, argparse.BooleanOptionalAction)
    ):
        low = text.strip().lower()
        if low not in _TRUE | _FALSE:
            raise SystemExit(f"error: --set {item}: expected true or false, got {text!r}")
        on = low in _TRUE
        return on if not isinstance(action, argparse._StoreFalseAction) else not on
    if isinstance(action, argparse._StoreConstAction):
        raise SystemExit(f"error: --set {item}: {'/'.join(action.option_strings)} takes no value")
    convert = action.type or str
    many = action.nargs in ("+", "*") or isinstance(action.nargs, int)
    texts = [text]
    if many:
        try:
            parsed = json.loads(text)
        except json.JSONDecodeError:
            parsed = None
        texts = [str(v) for v in parsed] if isinstance(parsed, list) else text.split(",")
    try:
        values = [convert(t) for t in texts]
    except (TypeError, ValueError) as e:
        raise SystemExit(f"error: --set {item}: {e}") from None
    if action.choices is not None:
        bad = [v for v in values if v not in action.choices]
        if bad:
            choices = ", ".join(map(str, action.choices))
            raise SystemExit(f"error: --set {item}: {bad[0]!r} is not one of {choices}")
    return values if many else values[0]


def apply_option_set(args: argparse.Namespace) -> argparse.Namespace:
    """Apply ``--set OPTION=VALUE`` of a verb built with :func:`add_option_set_flag` to
    ``args`` (an unknown option, or a value its flag would refuse, is a one-line error)."""
    parser = getattr(args, "_option_set_parser", None)
    items = getattr(args, "set", None) or []
    if parser is None:
        return args
    options = {
        a.dest: a
        for a in parser._actions
        if a.option_strings and a.dest not in ("help", "set", argparse.SUPPRESS)
    }
    for item in items:
        name, sep, text = item.partition("=")
        key = name.strip().lstrip("-").replace("-", "_")
        if not sep or not key:
            raise SystemExit(f"error: --set expects OPTION=VALUE, got {item!r}")
        action = options.get(key)
        if action is None:
            known = ", ".join(sorted(options)) or "none"
            raise SystemExit(
                f"error: --set {key}: {parser.prog} has no such option; its options: {known}"
            )
        value = _option_value(action, text, item)
        if isinstance(action, argparse._AppendAction):
            setattr(
                args,
                key,
                [*(getattr(args, key) or []), *([value] if not isinstance(value, list) else value)],
            )
        elif getattr(args, key, None) == action.default:
            setattr(args, key, value)
    return args
