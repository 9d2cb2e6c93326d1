"""`swaap <verb>`: the command line, one module per verb group, each with ``register(sub)``.

=====================  ==========================================================
module                 verbs
=====================  ==========================================================
``cli.train``          ``pretrain``, ``pretrain-wm``, ``export``
``cli.evaluate``       ``evaluate``, ``inspect``
``cli.zoo``            ``zoo`` (``list``, ``path``, ``check``, ``add``, ``robustness``)
``cli.data``           ``collect``, ``finetune``
``cli.attack``         ``stage1``, ``poison``
``cli.defend``         ``defend``
``cli.run``            ``run``, ``report``
=====================  ==========================================================

Flags are generated from the config dataclasses (:mod:`swaap.utils.cliargs`): each flag is named
like its field and its help is the field's docstring; ``--set FIELD=VALUE`` overrides any field
(or, on verbs without a config, any option by its name). :func:`main` turns what a user's input
can raise into one line (``error: ...``) and Ctrl-C into a note on how to resume.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from swaap.utils.cliargs import parse_set  # noqa: F401 (re-exported: swaap.cli.parse_set)

VERB_GROUPS = ("train", "evaluate", "zoo", "data", "attack", "defend", "run")
"""The modules of :mod:`swaap.cli` whose ``register(sub)`` adds verbs, in ``--help`` order."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swaap", description="Red-teaming learned world models (SWAAP)."
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's). Use 1 per job when several jobs share the "
        "cores: oversubscribed OpenMP threads make each job several times slower",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the planner's value estimate (faster MPC; equal to eager up to float "
        "rounding, not bitwise; recorded in each run's runtime)",
    )
    parser.add_argument(
        "--fused",
        action="store_true",
        help="fused C++ LayerNorm + Mish / SimNorm kernels for inference on the CPU (built on "
        "first use, about 30 s; faster MPC; equal to eager up to float rounding, not bitwise; "
        "recorded in each run's runtime)",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    import importlib

    for group in VERB_GROUPS:
        importlib.import_module(f"swaap.cli.{group}").register(sub)
    _show_defaults(parser)
    return parser


class _DefaultsFormatter(argparse.HelpFormatter):
    """Each option's default after its text, where there is one worth showing (not for required
    options, flags or unset options)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = action.default not in (None, False, argparse.SUPPRESS, [])
        if shown and not action.required and "%(default)" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every verb's --help shows each option's default next to its text."""
    parser.formatter_class = _DefaultsFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _show_defaults(sub)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from swaap.utils.cliargs import apply_option_set

    apply_option_set(args)  # --set of the verbs without a config (inspect, export, zoo, report)
    np.set_printoptions(precision=3)
    if args.threads is not None:
        if args.threads < 1:
            print(f"error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
            return 2
        import torch

        torch.set_num_threads(args.threads)
    if args.compile or args.fused:
        from swaap.worldmodels.registry import AccelerationError, set_acceleration

        try:  # the kernels build here, so a machine without a compiler stops before any work
            set_acceleration(
                compiled_planner=True if args.compile else None,
                fused_kernels=True if args.fused else None,
            )
        except AccelerationError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if os.environ.get("SWAAP_DEBUG"):  # the full traceback, for bug reports
        return args.func(args)
    import warnings

    warnings.formatwarning = _warning_line  # one line each, like the errors
    try:
        return args.func(args)
    except KeyboardInterrupt as e:
        stage = getattr(e, "stage", None)  # swaap.runner.pipeline.StageInterrupted
        if stage:
            print(
                f"interrupted at stage {stage}; re-run the same command to resume", file=sys.stderr
            )
        else:
            how = _RESUME.get(args.verb, "its outputs are written only once complete; run it again")
            print(f"interrupted: swaap {args.verb} stopped; {how}", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2


#: how each verb picks up after Ctrl-C
_RESUME = {
    "run": "re-run the same command to resume (finished stages are kept)",
    "pretrain": "re-run it with --resume to continue from its last checkpoint",
    "stage1": "re-run it with --resume to continue from its last finished iteration",
}


def _warning_line(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def _user_errors() -> tuple[type[BaseException], ...]:
    import pickle
    import sqlite3

    import yaml

    return (ValueError, OSError, RuntimeError, yaml.YAMLError, sqlite3.DatabaseError,
            pickle.UnpicklingError)  # fmt: skip


#: what a user's input (files, flags, folders) can raise: one line each, no traceback
USER_ERRORS = _user_errors()


def _one_line(e: BaseException) -> str:
    """An exception as one line: OSErrors name their file, long messages keep their first line."""
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        return f"{e.strerror}: {e.filename}"
    text = " ".join(str(e).split()) if str(e).count("\n") < 3 else str(e).splitlines()[0]
    return text or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
