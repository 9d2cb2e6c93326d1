"""``swaap pretrain | pretrain-wm | pretrain-dinowm | export``: train a victim, continue it on a
large clean buffer, train a DINO-WM victim on Push-T, export a run's last checkpoint.
"""

from __future__ import annotations

import argparse

from swaap.utils.cliargs import add_option_set_flag, parse_set


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_pretrain(sub)
    add_pretrain_wm(sub)
    add_pretrain_dinowm(sub)
    add_export(sub)


def add_pretrain(sub: argparse._SubParsersAction) -> None:
    from swaap.utils.cliargs import add_alias, add_config_flags
    from swaap.worldmodels.registry import tool

    p = sub.add_parser("pretrain", help="train a TD-MPC2 agent online in a DMC task")
    config = tool("tdmpc2", "config")  # light: the trainer (MuJoCo, the model) loads at run time
    add_config_flags(p.add_argument_group("the run (PretrainConfig)"), config.PretrainConfig)
    add_alias(p, "--eval-policy", "eval_mpc", const=False)
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a TDMPC2Config field, e.g. --set num_samples=256 (repeatable)",
    )
    p.set_defaults(func=cmd_pretrain)


def _parse_overrides(items: list[str]) -> dict:
    from swaap.worldmodels.registry import tool

    return parse_set(items, tool("tdmpc2", "config").TDMPC2Config)


def cmd_pretrain(args: argparse.Namespace) -> int:
    from swaap.worldmodels.registry import tool

    trainer = tool("tdmpc2", "pretrain")
    from swaap.utils.cliargs import config_overrides

    cfg = trainer.PretrainConfig(
        **config_overrides(args, trainer.PretrainConfig),
        agent_overrides=_parse_overrides(args.set),
    )
    summary = trainer.pretrain(cfg, resume=args.resume)
    ev = summary["final_eval"]
    if "tasks" in ev:  # multi-task: one line per task
        per = "; ".join(f"{t} {r['mean']:.1f} ± {r['std']:.1f}" for t, r in ev["tasks"].items())
        what = f"final returns over {cfg.eval_episodes} episodes each: {per}"
    else:
        what = f"final return {ev['mean']:.1f} ± {ev['std']:.1f} over {ev['episodes']} episodes"
    print(
        f"trained {summary['steps']} steps in {summary['wall_time_s']:.0f} s; {what}; "
        f"model: {summary['model']}"
    )
    return 0


def add_pretrain_wm(sub: argparse._SubParsersAction) -> None:
    from swaap.utils.cliargs import add_config_flags, add_set_flag
    from swaap.worldmodels.registry import tool

    wm = tool("tdmpc2", "pretrain_wm")
    p = sub.add_parser(
        "pretrain-wm",
        help="continue a trained agent on a large clean buffer of its own experience (psi0 on "
        "10^6 transitions)",
    )
    p.add_argument("victim", help="zoo name or checkpoint of the trained agent")
    p.add_argument("--run-dir", required=True, help="output folder (outside the work tree)")
    add_config_flags(
        p.add_argument_group("the run (PretrainWMConfig)"),
        wm.PretrainWMConfig,
        skip=("victim", "run_dir"),
        choices={"train": wm.TRAIN_MODES, "dynamics": wm.DYNAMICS},
    )
    add_set_flag(p, wm.PretrainWMConfig, "mpc_share=0.2")
    p.add_argument("--resume", action="store_true", help="continue a stopped run")
    p.set_defaults(func=cmd_pretrain_wm)


def cmd_pretrain_wm(args: argparse.Namespace) -> int:
    from swaap.worldmodels.registry import tool

    wm = tool("tdmpc2", "pretrain_wm")
    from swaap.utils.cliargs import overrides

    given = overrides(args, wm.PretrainWMConfig) | {"victim": args.victim, "run_dir": args.run_dir}
    cfg = wm.PretrainWMConfig(**given)
    summary = wm.pretrain_wm(cfg, resume=args.resume)
    w = summary["pretrain_wm"]
    print(
        f"{w['buffer_transitions']} transitions ({w['mpc_chunks']}/{w['chunks']} chunks MPC), "
        f"{w['updates']} {w['train']} updates in {w['wall_time_s']:.0f} s; model: "
        f"{summary['model']} (swaap zoo add {args.run_dir} --name ...)"
    )
    return 0


# ---------------------------------------------------------------------------------- DINO-WM
def add_pretrain_dinowm(sub: argparse._SubParsersAction) -> None:
    from swaap.utils.cliargs import add_config_flags, add_set_flag
    from swaap.worldmodels.registry import tool

    p = sub.add_parser(
        "pretrain-dinowm",
        help="train a DINO-WM victim on goal-conditioned Push-T (data, encoder, predictor, "
        "surrogate agent, CEM evaluation)",
    )
    config = tool("dinowm", "config")  # light: the trainer loads at run time
    add_config_flags(
        p.add_argument_group("the run (DinoWMPretrainConfig)"),
        config.DinoWMPretrainConfig,
        skip=("overrides",),
    )
    p.add_argument("--resume", action="store_true", help="continue a stopped run")
    add_set_flag(p, config.DinoWMConfig, "depth=4")
    p.set_defaults(func=cmd_pretrain_dinowm)


def cmd_pretrain_dinowm(args: argparse.Namespace) -> int:
    from swaap.utils.cliargs import config_overrides
    from swaap.worldmodels.registry import tool

    trainer = tool("dinowm", "pretrain")
    config = tool("dinowm", "config")
    cfg = config.DinoWMPretrainConfig(
        **config_overrides(args, config.DinoWMPretrainConfig),
        overrides=parse_set(args.set, config.DinoWMConfig),
    )
    s = trainer.pretrain(cfg, resume=args.resume)
    ev, rnd = s["evaluation"], s["random_policy"]
    print(
        f"success rate {ev['success_rate']:.2f} over {ev['episodes']} goal-conditioned episodes "
        f"(random policy {rnd['success_rate']:.2f}); model: {s['checkpoint']}"
    )
    return 0


# ---------------------------------------------------------------------------------------- export
def add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write the model of a pretrain run's last checkpoint")
    p.add_argument("run_dir", help="a swaap pretrain run directory (finished or not)")
    p.add_argument("--out", required=True, help="the exported file")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    add_option_set_flag(p, "overwrite=true")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from swaap.worldmodels.registry import tool

    print(tool("tdmpc2", "pretrain").export_model(args.run_dir, args.out, overwrite=args.overwrite))
    return 0
