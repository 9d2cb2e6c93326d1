"""``swaap stage1``: Stage-1 target identification (BOME) and Direct Model Poisoning."""

from __future__ import annotations

import argparse
import json


def add_stage1(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stage1",
        help="find a harmful but close target world model (BOME), with DMP curves",
        description="Stage 1 of SWAAP: Algorithm 'Perturbed Model Identification' from a victim "
        "checkpoint; writes the curves, a checkpoint of ψ_k per evaluation and the selected "
        "target (RUN_DIR/target.pt, the --target of `swaap poison`).",
    )
    from swaap.attacks.stage1 import SELECTIONS, Stage1Config, stage1_config
    from swaap.utils.cliargs import add_alias, add_config_flags

    p.add_argument("--victim", required=True, help="zoo name or checkpoint path")
    p.add_argument("--task", default=None, help="default: the checkpoint's task")
    p.add_argument("--preset", default="paper", help="paper, cpu or tiny (the fields' defaults)")
    p.add_argument("--run-dir", required=True, help="where the run and target.pt go")
    p.add_argument("--resume", action="store_true", help="continue a stopped run")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a Stage1Config field, e.g. --set outer_lr=1e-4 (repeatable)",
    )
    fields = p.add_argument_group(
        "Stage-1 config (Stage1Config; defaults shown are the paper preset's)"
    )
    add_config_flags(
        fields,
        Stage1Config,
        defaults=stage1_config("paper"),
        choices={
            "actor": ("mpc", "prior"),
            "outer_optimizer": ("sgd", "adam"),
            "selection": SELECTIONS,
        },
    )
    add_alias(p, "--lambda", "stealth_lambda", float)
    p.set_defaults(func=cmd_stage1)


def cmd_stage1(args: argparse.Namespace) -> int:
    from swaap.attacks.stage1 import Stage1Config, run_stage1, stage1_config
    from swaap.cli_common import load_victim, task_of
    from swaap.utils.cliargs import overrides as given

    overrides = given(args, Stage1Config)
    try:
        cfg = stage1_config(args.preset, **overrides)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from e
    from swaap.utils.io import check_writable

    check_writable(args.run_dir, "--run-dir", directory=True)
    model, info = load_victim(args.victim, args.device)
    task = task_of(args, info)
    summary = run_stage1(
        model,
        task,
        cfg,
        args.run_dir,
        resume=args.resume,
        victim_info={"checkpoint": args.victim, "sha256": info["sha256"]},
    )
    sel, clean = summary["selection"], summary["clean"]
    print(
        json.dumps(
            {
                "target": summary["target"],
                "iteration": sel["iteration"],
                "rule": sel["rule"],
                "dmp_return": sel["return_mean"],
                "dmp_delta_m": sel["delta_m"],
                "delta_m_ref": sel["delta_m_ref"],
                "clean_return": clean["return_mean"] if clean else None,
                "wall_time_s": round(summary["wall_time_s"], 1),
            },
            indent=1,
        )
    )
    return 0
