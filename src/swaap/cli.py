"""`swaap <verb>`: pretrain, evaluate, inspect, zoo, collect, finetune, poison, export."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from swaap.utils.cliargs import parse_set  # re-exported: swaap.cli.parse_set


def _add_pretrain(sub: argparse._SubParsersAction) -> None:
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
    print(
        f"trained {summary['steps']} steps in {summary['wall_time_s']:.0f} s; final return "
        f"{ev['mean']:.1f} ± {ev['std']:.1f} over {ev['episodes']} episodes; "
        f"model: {summary['model']}"
    )
    return 0


def _add_pretrain_wm(sub: argparse._SubParsersAction) -> None:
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
        choices={"train": wm.TRAIN_MODES},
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


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="evaluate a checkpoint in its task")
    p.add_argument("checkpoint", help="a zoo name or a checkpoint path (swaap or official format)")
    p.add_argument("--task", default=None, help="task (default: the one stored in the checkpoint)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded seed + i")
    p.add_argument("--num-envs", type=int, default=None, help="episodes run in parallel")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes that run the batches of --num-envs episodes, sharing --threads (same "
        "returns as one process with the same --num-envs, up to float rounding)",
    )
    p.add_argument("--policy", action="store_true", help="act with the policy prior, not MPPI")
    p.add_argument("--no-eval-mode", action="store_true", help="keep the planner's action noise")
    p.add_argument("--bf16", action="store_true", help="plan in bfloat16 autocast")
    from swaap.utils.cliargs import add_planner_set_flag

    add_planner_set_flag(p)
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_evaluate)


def _bf16_or_warn(device: str) -> bool:
    """Whether to plan in bf16 on ``device``: yes on CUDA and on CPUs with native bf16; else a
    one-line warning and fp32 (emulated bf16 is slower than fp32 and costs accuracy)."""
    from swaap.utils.io import native_bf16

    ok, why = native_bf16(device)
    if not ok:
        print(f"warning: --bf16 ignored: {why}; planning in fp32", file=sys.stderr)
    return ok


def cmd_evaluate(args: argparse.Namespace) -> int:
    from swaap.envs import parse_task_name
    from swaap.evaluate import evaluate
    from swaap.worldmodels.registry import load_checkpoint
    from swaap.zoo import resolve_checkpoint

    model, info = load_checkpoint(resolve_checkpoint(args.checkpoint), device=args.device)
    task = args.task or info.get("task")
    if not task:
        raise SystemExit(
            f"error: {args.checkpoint} does not name its task (official TD-MPC2 files don't); "
            "pass --task"
        )
    task = parse_task_name(task)
    if args.workers < 1:
        raise SystemExit(f"error: --workers must be >= 1, got {args.workers}")
    from swaap.utils.cliargs import planner_set

    bf16 = args.bf16 and _bf16_or_warn(args.device)
    planner = planner_set(model, args.set, {"plan_bf16": True} if bf16 else None)
    res = evaluate(
        model,
        task,
        episodes=args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        mpc=not args.policy,
        eval_mode=not args.no_eval_mode,
        progress=not args.json,
        workers=args.workers,
        planner_overrides=planner or None,
    )
    res["checkpoint"] = str(args.checkpoint)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        per = ", ".join(f"{r:.1f}" for r in res["returns"])
        print(
            f"{task}: return {res['mean']:.1f} ± {res['std']:.1f} over {res['episodes']} episodes"
        )
        print(f"per-episode: [{per}]")
        print(
            f"seed {res['seed']}, {'MPPI' if res['mpc'] else 'policy prior'}, "
            f"{res['wall_time_s']:.1f} s"
        )
    return 0


def _add_inspect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="show what a checkpoint contains (layout, sizes, dims)")
    p.add_argument("checkpoint", help="a zoo name or a checkpoint path")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=cmd_inspect)


def cmd_inspect(args: argparse.Namespace) -> int:
    from swaap.worldmodels.registry import inspect_checkpoint
    from swaap.zoo import resolve_checkpoint

    info = inspect_checkpoint(resolve_checkpoint(args.checkpoint))
    if args.json:
        print(json.dumps(info, indent=2, default=str))
    else:
        width = max(len(k) for k in info)
        for k, v in info.items():
            print(f"{k:<{width}}  {v}")
    return 0


def _add_zoo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("zoo", help="the shipped victim checkpoints: list, path, add")
    p.add_argument("--json", action="store_true", help="list as JSON")
    p.add_argument("--markdown", action="store_true", help="list as a Markdown table")
    zsub = p.add_subparsers(dest="zoo_verb", metavar="ACTION")
    pp = zsub.add_parser("path", help="print the (sha256-verified) file of a zoo model")
    pp.add_argument("name", help="zoo model name")
    pc = zsub.add_parser(
        "check", help="verify zoo files: sha256 and outputs on fixed inputs (float tolerance)"
    )
    pc.add_argument("names", nargs="*", help="default: every entry")
    pc.add_argument(
        "--write", action="store_true", help="record reference outputs where a manifest has none"
    )
    pa = zsub.add_parser("add", help="add a finished pretrain run to the zoo (evaluates it)")
    pa.add_argument("run_dir", help="a finished swaap pretrain run directory")
    pa.add_argument("--name", required=True, help="zoo name (a plain file name)")
    pa.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    pa.add_argument("--seed", type=int, default=0, help="evaluation seed")
    pa.add_argument("--num-envs", type=int, default=2, help="episodes run in parallel")
    pa.add_argument("--curves-dir", default="docs/zoo", help="where the curves go")
    pa.add_argument("--overwrite", action="store_true", help="replace an entry")
    _add_zoo_robustness(zsub)
    p.set_defaults(func=cmd_zoo)


def _add_zoo_robustness(zsub) -> None:
    from swaap.utils.cliargs import add_config_flags, add_set_flag
    from swaap.zoo.robustness import RobustnessConfig

    pr = zsub.add_parser(
        "robustness",
        help="does fine-tuning the victim on clean data keep its return? (resumable record)",
        description="Measure a victim's clean fine-tune at one setting: 3 clean buffers D, "
        "F(psi0, D) on each, returns paired by evaluation seed with psi0's, Welch p, the mean "
        "change, and the distance moved on D_all. Every step is saved in --work-dir; run again "
        "(or with --cells in a second process) to resume. --write stores the record in the zoo "
        "manifest.",
    )
    pr.add_argument("victim", help="zoo name or checkpoint path")
    pr.add_argument("--work-dir", required=True, help="cells and record (outside the work tree)")
    add_config_flags(
        pr.add_argument_group("the record (RobustnessConfig)"),
        RobustnessConfig,
        skip=("victim", "work_dir", "extra"),
    )
    add_set_flag(pr, RobustnessConfig, "dall_size=50000")
    pr.add_argument(
        "--cells", nargs="+", default=None, help="only these cells (psi0, ft-SEED): lets two "
        "processes share one run",
    )  # fmt: skip
    pr.add_argument(
        "--reuse", default=None, help="another setting's work dir of the same victim, data and "
        "evaluations: its D files and psi0 evaluation are copied, not recomputed",
    )  # fmt: skip
    pr.add_argument(
        "--write", action="store_true", help="store the finished record in the zoo manifest"
    )


def cmd_zoo_robustness(args: argparse.Namespace) -> int:
    from swaap import zoo
    from swaap.utils.cliargs import overrides
    from swaap.zoo import robustness as rb

    given = overrides(args, rb.RobustnessConfig) | {
        "victim": args.victim,
        "work_dir": args.work_dir,
        "extra": {"command": "swaap " + " ".join(sys.argv[1:])},  # with the global flags
    }
    cfg = rb.RobustnessConfig(**given).validate()
    if args.write:
        zoo.manifest(args.victim)  # a zoo entry, before any work
    if args.reuse:
        copied = rb.reuse_from(cfg, args.reuse)
        print(f"reused from {args.reuse}: {', '.join(copied) or 'nothing new'}")
    rec = rb.run(cfg, cells=args.cells)
    if rec is None:
        print(f"cells still missing in {args.work_dir}; run again to finish")
        return 0
    print(f"{args.victim}: {rb.record_line(rec)}")
    if args.write:
        rb.add_record(args.victim, rec)
        print(f"stored in the manifest of {args.victim}")
    return 0


def cmd_zoo(args: argparse.Namespace) -> int:
    from swaap import zoo

    if args.zoo_verb == "path":
        print(zoo.zoo_path(args.name))
        return 0
    if args.zoo_verb == "check":
        for name in args.names or [m["name"] for m in zoo.list_zoo()]:
            print(zoo.check_entry(name, write=args.write))
        return 0
    if args.zoo_verb == "robustness":
        return cmd_zoo_robustness(args)
    if args.zoo_verb == "add":
        entry = zoo.add_to_zoo(
            args.run_dir,
            args.name,
            episodes=args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
            curves_dir=Path(args.curves_dir),
            overwrite=args.overwrite,
        )
        ev = entry["evaluation"]
        print(f"added {entry['name']}: {entry['task']}, return {ev['mean']:.1f} ± {ev['std']:.1f}")
        return 0
    entries = zoo.list_zoo()
    if args.json:
        print(json.dumps(entries, indent=2))
        return 0
    if args.markdown:
        print(zoo.markdown_table(entries))
        return 0
    if not entries:
        print(f"the zoo is empty ({zoo.zoo_dir()})")
        return 0
    print(
        f"{'name':<24} {'task':<18} {'size':>4} {'steps':>7} {'return':>15}  "
        f"{'fine-tune setting':<22} file"
    )
    for m in entries:
        ev = m["evaluation"]
        ret = f"{ev['mean']:.1f} ± {ev['std']:.1f}"
        ft = m.get("finetune_setting")
        if ft:
            from swaap.zoo.robustness import setting_label

            ft_label = setting_label(ft)
        else:
            ft_label = "none passes" if m.get("finetune_robustness") else "no record"
        print(
            f"{m['name']:<24} {m['task']:<18} {m['model_size']:>4} {m['env_steps']:>7} "
            f"{ret:>15}  {ft_label:<22} {m['file']}"
        )
    return 0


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
    _add_pretrain(sub)
    _add_pretrain_wm(sub)
    _add_evaluate(sub)
    _add_inspect(sub)
    _add_zoo(sub)
    from swaap import cli_stage2

    cli_stage2.add_collect(sub)
    cli_stage2.add_finetune(sub)
    cli_stage2.add_poison(sub)
    cli_stage2.add_export(sub)
    from swaap import cli_stage1

    cli_stage1.add_stage1(sub)
    from swaap import cli_defend

    cli_defend.add_defend(sub)
    from swaap import cli_run

    cli_run.add_run(sub)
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
