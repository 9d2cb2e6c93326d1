"""Flags generated from config dataclasses: names equal the fields, help is the field's
docstring, only given flags override the preset, old names still work with a note."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from swaap.attacks.stage1 import Stage1Config
from swaap.attacks.stage2 import Stage2Config
from swaap.utils.cliargs import add_alias, add_config_flags, config_overrides, field_docs


@dataclasses.dataclass
class _Cfg:
    rate: float = 0.5
    """How fast (per step)."""
    steps: int = 3
    """How many, at 100%."""
    name: str = "a"
    """Which one."""
    cap: int | None = None
    """Optional cap."""
    on: bool = False
    """A switch."""
    seeds: tuple[int, ...] = (1, 2)
    """Several."""
    table: dict = dataclasses.field(default_factory=dict)
    """Not a flag (--set only)."""


def _parser():
    p = argparse.ArgumentParser()
    added = add_config_flags(p, _Cfg, choices={"name": ("a", "b")})
    add_alias(p, "--n-steps", "steps", int)
    return p, added


def test_flags_types_help_and_only_given_fields():
    p, added = _parser()
    assert added == ["rate", "steps", "name", "cap", "on", "seeds"]
    assert config_overrides(p.parse_args([]), _Cfg) == {}
    got = config_overrides(
        p.parse_args(["--rate", "0.1", "--cap", "none", "--on", "--seeds", "4", "5"]), _Cfg
    )
    assert got == {"rate": 0.1, "cap": None, "on": True, "seeds": [4, 5]}
    assert config_overrides(p.parse_args(["--no-on", "--cap", "7"]), _Cfg) == {
        "on": False,
        "cap": 7,
    }
    text = p.format_help()
    assert "How many, at 100%. (default: 3)" in " ".join(text.split())
    assert "--table" not in text and "--n-steps" not in text
    with pytest.raises(SystemExit):
        p.parse_args(["--name", "c"])
    with pytest.raises(SystemExit):
        p.parse_args(["--steps", "x"])


def test_alias_sets_the_field_with_a_note(capsys):
    p, _ = _parser()
    assert config_overrides(p.parse_args(["--n-steps", "9"]), _Cfg) == {"steps": 9}
    assert "note: --n-steps is now --steps" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("verb", "cls", "ignored"),
    [
        (
            "stage1",
            Stage1Config,
            {"victim", "task", "preset", "run_dir", "resume", "device", "set"},
        ),
        ("poison", Stage2Config, None),
    ],
)
def test_every_config_field_is_a_flag_named_like_it_with_its_docstring(verb, cls, ignored):
    from swaap.cli import build_parser

    sub = next(
        a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    ).choices[verb]
    flags = {a.dest: a for a in sub._actions if a.option_strings and a.help != argparse.SUPPRESS}
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        assert f.name in flags, f"{verb}: no --{f.name.replace('_', '-')}"
        action = flags[f.name]
        assert f"--{f.name.replace('_', '-')}" in action.option_strings
        assert action.help.startswith(docs[f.name].replace("%", "%%")[:40])
    if ignored is not None:  # stage1: nothing else but the run's own flags
        assert set(flags) - {"help"} - {f.name for f in dataclasses.fields(cls)} == ignored


def _subparser(path: str):
    from swaap.cli import build_parser

    parser = build_parser()
    for verb in path.split():
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[verb]
    return parser


def _verbs(parser, path=()):
    """Every verb and sub-verb of the CLI (its path and parser)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if path:
        yield " ".join(path), parser
    for s in subs:
        for name, child in s.choices.items():
            yield from _verbs(child, (*path, name))


def test_every_verb_accepts_set():
    from swaap.cli import build_parser

    verbs = dict(_verbs(build_parser()))
    assert {"pretrain", "evaluate", "inspect", "zoo", "zoo path", "zoo add", "report"} <= set(verbs)
    missing = [
        v for v, p in verbs.items() if not any("--set" in a.option_strings for a in p._actions)
    ]
    assert not missing, missing


@pytest.mark.parametrize(
    "argv, dest, value",
    [
        (["inspect", "cp", "--set", "json=true"], "json", True),
        (["zoo", "--set", "markdown=yes"], "markdown", True),
        (["zoo", "add", "r", "--name", "n", "--set", "episodes=20"], "episodes", 20),
        (["zoo", "add", "r", "--name", "n", "--set", "num-envs=3"], "num_envs", 3),
        (
            ["zoo", "add", "r", "--name", "n", "--episodes", "7", "--set", "episodes=20"],
            "episodes",
            7,
        ),
        (["zoo", "check", "--set", "write=false"], "write", False),
        (["export", "r", "--out", "o", "--set", "overwrite=1"], "overwrite", True),
        (["report", "a", "--out", "o", "--set", "name=main", "--name", "b"], "name", ["b", "main"]),
    ],
)
def test_option_set_on_verbs_without_a_config(argv, dest, value):
    from swaap.cli import build_parser
    from swaap.utils.cliargs import apply_option_set

    args = apply_option_set(build_parser().parse_args(argv))
    assert getattr(args, dest) == value


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["zoo", "--set", "colour=red"],
            "swaap zoo has no such option; its options: json, markdown",
        ),
        (["zoo", "path", "x", "--set", "a=1"], "its options: none"),
        (["zoo", "add", "r", "--name", "n", "--set", "episodes=ten"], "invalid literal"),
        (["inspect", "cp", "--set", "json=maybe"], "expected true or false"),
        (["inspect", "cp", "--set", "json"], "expects OPTION=VALUE"),
    ],
)
def test_option_set_refuses_in_one_line(argv, message, capsys):
    from swaap.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_evaluate_set_reaches_the_planner_and_refuses_unknown_fields(tmp_path, capsys):
    import torch

    from swaap.cli import main
    from swaap.utils.cliargs import planner_set
    from swaap.worldmodels import registry

    torch.manual_seed(0)
    model = registry.get("tdmpc2").tiny(5, 1)
    got = planner_set(model, ["num_samples=8", "temperature=0.25"])
    assert got["num_samples"] == 8 and got["temperature"] == 0.25
    assert got["num_elites"] <= 8 and got["num_pi_trajs"] < 8  # kept consistent
    registry.save_checkpoint(tmp_path / "m.pt", model, "cartpole-balance")
    assert main(["evaluate", str(tmp_path / "m.pt"), "--set", "warp=9", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warp" in err[0] and "planning fields" in err[0]
