"""``swaap collect | finetune``: a dataset of the victim's own experience, and the victim's fine-
tune on a buffer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swaap.cli.common import (
    check_victim_data,
    dataset_path,
    load_victim,
    task_of,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_collect(sub)
    add_finetune(sub)


def add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect", help="roll out a victim (3%% random actions) into a transition dataset"
    )
    p.add_argument("--victim", required=True, help="zoo name or checkpoint path")
    p.add_argument("--task", default=None, help="default: the checkpoint's task")
    p.add_argument("--transitions", type=int, required=True, help="e.g. 5000 (D) or 50000 (D_all)")
    p.add_argument("--out", required=True, help="dataset file (.pt); a .pt.json manifest is added")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded seed + i")
    p.add_argument(
        "--random-action-prob", type=float, default=0.03, help="share of uniform random actions"
    )
    p.add_argument(
        "--policy",
        choices=("mpc", "prior"),
        default="mpc",
        help="mpc (the paper) or the policy prior's mean (much faster on CPU; a deviation)",
    )
    p.add_argument("--num-envs", type=int, default=10, help="episodes run in parallel")
    p.add_argument("--num-samples", type=int, default=None, help="MPPI samples (default: model's)")
    p.add_argument("--iterations", type=int, default=None, help="MPPI iterations")
    p.add_argument("--export-d4rl", default=None, help="also write a D4RL-style .npz")
    from swaap.utils.cliargs import add_planner_set_flag

    add_planner_set_flag(p)
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args: argparse.Namespace) -> int:
    from swaap.data.collect import collect_dataset
    from swaap.utils.io import check_writable

    if Path(args.out).exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} exists; pass --overwrite or another --out")
    check_writable(args.out, "--out")  # before the collection, not at its final save
    if args.export_d4rl:
        if not str(args.export_d4rl).endswith(".npz"):
            raise ValueError(f"--export-d4rl writes a .npz file, got {args.export_d4rl}")
        check_writable(args.export_d4rl, "--export-d4rl")
    if args.num_samples is not None and args.num_samples < 2:
        raise ValueError(f"--num-samples must be >= 2, got {args.num_samples}")
    if args.iterations is not None and args.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {args.iterations}")
    model, info = load_victim(args.victim, args.device)
    task = task_of(args, info)
    # fewer samples than the victim's elites / policy trajectories: those are capped to fit
    from swaap.utils.cliargs import planner_set

    overrides = planner_set(
        model, args.set, model.planner_overrides(args.num_samples, args.iterations)
    )
    data = collect_dataset(
        model,
        task,
        args.transitions,
        seed=args.seed,
        random_action_prob=args.random_action_prob,
        mpc=args.policy == "mpc",
        num_envs=args.num_envs,
        planner_overrides=overrides or None,
        victim=info["sha256"],
    )
    data.meta["victim_name"] = str(args.victim)
    data.save(args.out, overwrite=args.overwrite)
    if args.export_d4rl:
        data.export_d4rl(args.export_d4rl)
    m = data.meta
    print(
        f"{len(data)} transitions of {task} ({m['episodes']} episodes, {m['policy']}, "
        f"{m['random_actions']} random actions) in {m['wall_time_s']:.0f} s -> {args.out}"
    )
    return 0


# ---------------------------------------------------------------------------------------- finetune
def add_finetune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("finetune", help="fine-tune a victim's dynamics on a dataset, F(psi0, D)")
    p.add_argument("--victim", required=True, help="zoo name or checkpoint (ψ0)")
    p.add_argument(
        "--data",
        required=True,
        help="a dataset written by swaap collect / poison, or a `swaap poison` output directory",
    )
    p.add_argument("--out", required=True, help="the fine-tuned checkpoint")
    from swaap.finetune import FinetuneConfig
    from swaap.utils.cliargs import add_config_flags, add_set_flag

    add_config_flags(p.add_argument_group("the fine-tune (FinetuneConfig)"), FinetuneConfig)
    add_set_flag(p, FinetuneConfig, "grad_clip_norm=10")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.set_defaults(func=cmd_finetune)


def cmd_finetune(args: argparse.Namespace) -> int:
    from swaap.data.dataset import TransitionDataset
    from swaap.finetune import FinetuneConfig, finetune
    from swaap.utils.io import check_writable
    from swaap.worldmodels.registry import save_checkpoint

    if Path(args.out).exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} exists; pass --overwrite or another --out")
    check_writable(args.out, "--out")
    from swaap.finetune import resolve_for_victim
    from swaap.utils.cliargs import overrides

    given = overrides(args, FinetuneConfig)
    cfg = FinetuneConfig(**given).validate()
    cfg = resolve_for_victim(cfg, args.victim, explicit=set(given) - {"from_victim"})
    data = TransitionDataset.load(dataset_path(args.data, "--data"))
    model, info = load_victim(args.victim, args.device)
    check_victim_data(data, model, info, None, f"--data {args.data}")
    tuned, log = finetune(model, data, cfg, progress=True)
    save_checkpoint(
        args.out,
        tuned,
        info.get("task"),
        extra={"finetune": {**log, "data": str(args.data), "victim": info["sha256"]}},
    )
    print(
        f"fine-tuned {log['steps']} steps in {log['wall_time_s']:.1f} s; loss "
        f"{log['epoch_loss'][0]:.3g} -> {log['epoch_loss'][-1]:.3g}; -> {args.out}"
    )
    return 0
