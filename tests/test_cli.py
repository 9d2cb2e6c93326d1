"""The `swaap` command line: evaluate (deterministic, JSON), inspect, clear errors."""

from __future__ import annotations

import json

import pytest
import torch

from swaap.cli import main
from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint
from swaap.worldmodels.tdmpc2.config import make_config
from swaap.worldmodels.tdmpc2.model import TDMPC2Model


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = TDMPC2Model(make_config(24, 6, preset="tiny"))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = tmp_path_factory.mktemp("ckpt") / "walker.pt"
    save_checkpoint(path, model, "walker-walk")
    return path


def _run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_evaluate_json_is_deterministic(tiny_ckpt, capsys, short_episodes):
    argv = [
        "evaluate",
        str(tiny_ckpt),
        "--episodes",
        "2",
        "--num-envs",
        "2",
        "--seed",
        "5",
        "--json",
    ]
    a = _run_json(capsys, argv)
    b = _run_json(capsys, argv)
    assert a["returns"] == b["returns"] and len(a["returns"]) == 2
    assert a["mean"] == pytest.approx(sum(a["returns"]) / 2)
    assert a["task"] == "walker-walk" and a["mpc"] is True
    c = _run_json(capsys, [*argv[:-2], "7", "--json"])
    assert c["returns"] != a["returns"]


def test_evaluate_text_output(tiny_ckpt, capsys):
    assert main(["evaluate", str(tiny_ckpt), "--episodes", "1", "--policy"]) == 0
    out = capsys.readouterr().out
    assert "walker-walk: return" in out and "per-episode" in out


def test_inspect(tiny_ckpt, capsys):
    info = _run_json(capsys, ["inspect", str(tiny_ckpt), "--json"])
    assert info["layout"] == "swaap"
    assert info["model_size"] == "tiny"
    assert (info["obs_dim"], info["action_dim"]) == (24, 6)


def test_errors_are_clear(tiny_ckpt, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err
    assert main(["pretrain", "--task", "dmc:walker-wlak", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "walker-wlak" in err and "cheetah-run" in err
    assert main(["evaluate", str(tiny_ckpt), "--task", "cheetah-run", "--episodes", "1"]) == 2
    assert "obs_dim" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pretrain", "--set", "no_such_field=1"])


def test_threads_option(capsys):
    import torch

    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "zoo", "--json"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert main(["--threads", "0", "zoo"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err


def test_every_option_has_help_and_shows_its_default(capsys):
    import argparse

    from swaap.cli import build_parser

    missing = []

    def walk(parser, name):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for verb, sub in a.choices.items():
                    walk(sub, f"{name} {verb}")
            elif not a.help:
                missing.append(f"{name} {a.option_strings or a.dest}")

    walk(build_parser(), "swaap")
    assert missing == []
    with pytest.raises(SystemExit):
        main(["poison", "--help"])
    out = capsys.readouterr().out
    assert "next-state targets change (paper: 0.1; 0.2, 0.3 ablated). (default: 0.1)" in " ".join(
        out.split()
    )
    assert "(default: None)" not in out
