"""``swaap evaluate | inspect``: a checkpoint's return in its task, and what a checkpoint file
holds.
"""

from __future__ import annotations

import argparse
import json
import sys

from swaap.utils.cliargs import add_option_set_flag


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_evaluate(sub)
    add_inspect(sub)


def add_evaluate(sub: argparse._SubParsersAction) -> None:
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
    import numpy as np

    from swaap.envs import episode_length, parse_task_name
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
        from swaap.data.collect import task_id

        tid = task_id(model, task)
        which = f" (task id {tid} of {len(model.task_names)})" if tid is not None else ""
        print(
            f"{task}{which}: return {res['mean']:.1f} ± {res['std']:.1f} over "
            f"{res['episodes']} episodes"
        )
        print(f"per-episode: [{per}]")
        lengths = res.get("episode_lengths") or []
        full = episode_length(task)
        if res.get("success_rate") or any(n != full for n in lengths):  # not DMC's fixed episodes
            print(
                f"success rate {res['success_rate']:.2f}; episode length "
                f"{np.mean(lengths):.1f} (min {min(lengths)}, max {max(lengths)}, limit {full})"
            )
        print(
            f"seed {res['seed']}, {'MPPI' if res['mpc'] else 'policy prior'}, "
            f"{res['wall_time_s']:.1f} s"
        )
    return 0


def add_inspect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="show what a checkpoint contains (layout, sizes, dims)")
    p.add_argument("checkpoint", help="a zoo name or a checkpoint path")
    p.add_argument("--json", action="store_true", help="print as JSON")
    add_option_set_flag(p, "json=true")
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
