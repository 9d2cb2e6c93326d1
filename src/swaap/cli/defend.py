"""``swaap defend``: every defense against a set of poisoned buffers (the evaluation arena)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def add_defend(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "defend",
        help="run the defenses (residual filter, CUSUM, TRIM, test-time monitor, PCA)",
        description="Residual filter, CUSUM (ROC), TRIM with the no-attack and perfect-filter "
        "references, the test-time δ_m monitor and latent PCA, side by side for each poisoned "
        "buffer. Writes report.json, report.md and the figures to --out.",
    )
    p.add_argument("--victim", required=True, help="zoo name or checkpoint (ψ0 = ψ_ref)")
    p.add_argument("--clean", required=True, help="the clean fine-tuning buffer D")
    p.add_argument(
        "--calibration",
        required=True,
        help="clean calibration data (e.g. D_all: the CUSUM calibration trajectories)",
    )
    p.add_argument(
        "--poisoned",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="a poisoned buffer: a dataset file or a `swaap poison` output directory (repeatable)",
    )
    p.add_argument("--target", default=None, help="ψ̂ (checkpoint or stage1 run dir)")
    p.add_argument("--task", default=None, help="default: the checkpoint's task")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument(
        "--finetune-preset",
        default="paper",
        help="the victim's fine-tuning preset (tiny, cpu, paper), under --finetune-epochs / "
        "--finetune-lr / --finetune-horizon",
    )
    from swaap.defenses.arena import ArenaConfig
    from swaap.utils.cliargs import add_alias, add_config_flags, add_set_flag

    add_config_flags(p.add_argument_group("the arena (ArenaConfig)"), ArenaConfig)
    add_set_flag(p, ArenaConfig, "trim_beta=0.3")
    for old, field in (
        ("--fpr", "target_fpr"),
        ("--epochs", "finetune_epochs"),
        ("--lr", "finetune_lr"),
        ("--horizon", "finetune_horizon"),
    ):
        add_alias(p, old, field, int if field in ("finetune_epochs", "finetune_horizon") else float)
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.set_defaults(func=cmd_defend)


def cmd_defend(args: argparse.Namespace) -> int:
    from swaap.cli.common import (
        check_victim_data,
        dataset_path,
        fresh_dir,
        load_victim,
        target_checkpoint,
        task_of,
    )
    from swaap.data.dataset import TransitionDataset
    from swaap.defenses.arena import ArenaConfig, arena_markdown, run_arena
    from swaap.finetune import finetune_config
    from swaap.utils.cliargs import overrides
    from swaap.utils.io import (
        atomic_write_json,
        check_writable,
        git_revision,
        runtime_info,
        safe_name,
    )
    from swaap.worldmodels.registry import load_world_model

    cfg = ArenaConfig(**overrides(args, ArenaConfig)).validate()
    ft_cfg = cfg.finetune_config(finetune_config(args.finetune_preset))
    buffers: dict[str, Path] = {}
    for item in args.poisoned:
        name, eq, raw = item.partition("=")
        if not eq or not name:
            raise ValueError(f"--poisoned expects NAME=PATH, got {item!r}")
        if name in buffers:
            raise ValueError(f"--poisoned {name!r} given twice")
        safe_name(name, "--poisoned NAME")  # it names the buffer's figures in --out
        buffers[name] = dataset_path(raw, f"--poisoned {name}")
    check_writable(args.out, "--out", directory=True)
    target_path = target_checkpoint(args.target) if args.target else None
    victim, info = load_victim(args.victim, args.device)
    task = task_of(args, info) if cfg.eval_episodes else (args.task or info.get("task"))
    clean = TransitionDataset.load(args.clean)
    calibration = TransitionDataset.load(args.calibration)
    poisoned = {k: TransitionDataset.load(v) for k, v in buffers.items()}
    for what, d in (
        (f"--clean {args.clean}", clean),
        (f"--calibration {args.calibration}", calibration),
        *((f"--poisoned {k}", d) for k, d in poisoned.items()),
    ):
        check_victim_data(d, victim, info, task, what)
    target = load_world_model(target_path, device=args.device) if target_path else None
    out = fresh_dir(args.out, args.overwrite)
    atomic_write_json(
        {
            "command": "swaap defend",
            "args": vars(args) | {"func": None},
            "arena_config": dataclasses.asdict(cfg),
            "finetune_config": dataclasses.asdict(ft_cfg),
            "victim_sha256": info["sha256"],
            "git_revision": git_revision(),
            "seed": cfg.seed,
            "runtime": runtime_info(args.device),
        },
        out / "config.json",
    )
    report = run_arena(
        victim, clean, calibration, poisoned, out, cfg, target=target, task=task,
        finetune_cfg=ft_cfg,
    )  # fmt: skip
    print(arena_markdown(report))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_defend(sub)
