"""`swaap collect | finetune | poison | export`: the Stage-2 verbs."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from swaap.cli_common import (
    check_victim_data,
    dataset_path,
    fresh_dir,
    load_victim,
    target_checkpoint,
    task_of,
)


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


# ---------------------------------------------------------------------------------------- poison
def add_poison(sub: argparse._SubParsersAction) -> None:
    from swaap.attacks.base import ATTACKS

    p = sub.add_parser("poison", help="SWAAP Stage 2: poison a fine-tuning dataset")
    p.add_argument("--victim", required=True, help="zoo name or checkpoint (psi0)")
    p.add_argument(
        "--target",
        default=None,
        help="target model ψ̂: a checkpoint or a `swaap stage1` run directory (its target.pt)",
    )
    p.add_argument("--data", required=True, help="fine-tuning dataset D")
    p.add_argument("--data-all", default=None, help="reference dataset D_all (swaap, swaap-random)")
    p.add_argument("--out", required=True, help="run directory for the poisoned data and trace")
    p.add_argument(
        "--method",
        choices=list(ATTACKS),
        default="swaap",
        help="swaap-random: SWAAP (Random), the target s' ⊙ (1 + ε) through SWAAP's gradient "
        "matching (needs --data-all, no --target); swaap-random-direct: those targets inserted "
        "directly; pgd / fgsm: the offline transition-perturbation baselines (--epsilon, "
        "--pgd-steps)",
    )
    from swaap.attacks.stage2 import (
        LR_SCHEDULES,
        OPTIMIZERS,
        SELECTIONS,
        STEALTH_REDUCTIONS,
        Stage2Config,
    )
    from swaap.utils.cliargs import add_alias, add_config_flags, add_set_flag

    fields = p.add_argument_group(
        "Stage 2 (Stage2Config; also the baselines' r_p, selection, seed)"
    )
    add_config_flags(
        fields,
        Stage2Config,
        choices={
            "optimizer": OPTIMIZERS,
            "lr_schedule": LR_SCHEDULES,
            "stealth_reduction": STEALTH_REDUCTIONS,
            "selection": SELECTIONS,
            "init": ("cosine", "noise"),
        },
    )
    add_alias(p, "--steps", "poison_steps", int)
    add_set_flag(p, Stage2Config, "init=noise")
    p.add_argument(
        "--noise-scale",
        type=float,
        default=0.3,
        help="swaap-random / swaap-random-direct: ε ~ U[-noise_scale, noise_scale]",
    )
    p.add_argument("--epsilon", type=float, default=0.015, help="pgd / fgsm: ℓ∞ radius ε")
    p.add_argument("--pgd-steps", type=int, default=10, help="pgd: K signed steps (fgsm: 1)")
    p.add_argument(
        "--finetune",
        action="store_true",
        help="also fine-tune the victim on D and on the poisoned data and report how far each "
        "moved toward the target",
    )
    p.add_argument("--epochs", type=int, default=100, help="fine-tuning epochs (--finetune)")
    p.add_argument("--lr", type=float, default=1e-4, help="fine-tuning lr (--finetune)")
    p.add_argument(
        "--horizon", type=int, default=1, help="fine-tuning loss horizon (1: the paper's)"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.set_defaults(func=cmd_poison)


def cmd_poison(args: argparse.Namespace) -> int:
    from swaap.attacks.base import AttackSettings, get_attack
    from swaap.attacks.pgd import PGDConfig
    from swaap.attacks.stage2 import Stage2Config
    from swaap.data.dataset import TransitionDataset, check_poison_ratio
    from swaap.metrics import delta_d
    from swaap.utils.cliargs import overrides
    from swaap.utils.io import atomic_write_json, check_writable, git_revision
    from swaap.worldmodels.registry import load_world_model

    # validate everything before any work
    cfg = Stage2Config(**overrides(args, Stage2Config))
    check_poison_ratio(cfg.poison_ratio)
    cfg.validate()
    attack = get_attack(args.method)
    settings = AttackSettings(
        stage2=cfg,
        pgd=PGDConfig(
            poison_ratio=cfg.poison_ratio, epsilon=args.epsilon, steps=args.pgd_steps,
            selection=cfg.selection, seed=cfg.seed,
        ),
        noise_scale=args.noise_scale,
    )  # fmt: skip
    # what the attack needs, before any work (the files are checked as they load, below)
    attack.check(settings, target=args.target or None, data_all=args.data_all or None)
    check_writable(args.out, "--out", directory=True)
    victim, info = load_victim(args.victim, args.device)
    data = TransitionDataset.load(dataset_path(args.data, "--data"))
    check_victim_data(data, victim, info, None, f"--data {args.data}")
    data_all = (
        TransitionDataset.load(dataset_path(args.data_all, "--data-all")) if args.data_all else None
    )
    if data_all is not None:
        check_victim_data(data_all, victim, info, None, f"--data-all {args.data_all}")
    target_path = target_checkpoint(args.target) if args.target else None
    target = load_world_model(target_path, device=args.device) if target_path else None
    if target is not None:
        target_task = (getattr(target, "checkpoint_info", None) or {}).get("task")
        victim_task = info.get("task")
        if target_task and victim_task and target_task != victim_task:
            raise ValueError(
                f"--target {args.target} is a model of task {target_task!r}, but the victim's "
                f"task is {victim_task!r}; pass the Stage-1 target found for this victim"
            )
    out = fresh_dir(args.out, args.overwrite)

    result = attack.poison(victim, data, settings, target=target, data_all=data_all, progress=True)
    summary = {
        "method": result.method,
        "budget": result.budget,
        "budget_used": result.budget_used,
        "delta_d": delta_d(victim, result.data),
        "delta_d_ref": delta_d(victim, data),
        **{k: v for k, v in result.info.items() if k != "config"},
    }
    if args.finetune:
        summary.update(
            _finetune_report(victim, target, data, result.data, data_all, args, out, cfg.seed)
        )
    result.data.save(out / "poisoned.pt", overwrite=True)
    atomic_write_json({**result.to_json(), "summary": summary}, out / "result.json")
    atomic_write_json(
        {
            "command": "swaap poison",
            "args": vars(args) | {"func": None},
            "stage2_config": dataclasses.asdict(cfg),
            "victim_sha256": info["sha256"],
            "git_revision": git_revision(),
            "seed": cfg.seed,
        },
        out / "config.json",
    )
    print(json.dumps(summary, indent=2))
    return 0


def _finetune_report(victim, target, clean, poisoned, data_all, args, out: Path, seed: int) -> dict:
    from swaap.finetune import FinetuneConfig, finetune
    from swaap.metrics import model_distance
    from swaap.worldmodels.registry import save_checkpoint

    ft = FinetuneConfig(epochs=args.epochs, lr=args.lr, horizon=args.horizon, seed=seed).validate()
    clean_model, clean_log = finetune(victim, clean, ft, progress=True)
    pois_model, pois_log = finetune(victim, poisoned, ft, progress=True)
    save_checkpoint(out / "finetuned_clean.pt", clean_model, None, extra={"finetune": clean_log})
    save_checkpoint(out / "finetuned_poisoned.pt", pois_model, None, extra={"finetune": pois_log})
    rep: dict = {"finetune_config": dataclasses.asdict(ft)}
    if target is not None:
        ref = data_all if data_all is not None else clean
        z, a = ref.z, ref.action
        rep["target_distance"] = {
            "psi0": model_distance(target, victim, z, a),
            "finetuned_clean": model_distance(target, clean_model, z, a),
            "finetuned_poisoned": model_distance(target, pois_model, z, a),
            "measured_on": "D_all" if data_all is not None else "D",
        }
    return rep


# ---------------------------------------------------------------------------------------- export
def add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write the model of a pretrain run's last checkpoint")
    p.add_argument("run_dir", help="a swaap pretrain run directory (finished or not)")
    p.add_argument("--out", required=True, help="the exported file")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing output instead of refusing"
    )
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from swaap.worldmodels.registry import tool

    print(tool("tdmpc2", "pretrain").export_model(args.run_dir, args.out, overwrite=args.overwrite))
    return 0
