"""``swaap stage1 | poison``: Stage 1 (the target world model ψ̂ by BOME, and Direct Model
Poisoning) and Stage 2 (the poisoned buffer D̃, any registered attack).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from swaap.cli.common import (
    check_victim_data,
    dataset_path,
    fresh_dir,
    load_victim,
    target_checkpoint,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_stage1(sub)
    add_poison(sub)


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
    from swaap.cli.common import load_victim, task_of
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
    from swaap.utils.io import atomic_write_json, check_writable, git_revision, runtime_info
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
            "runtime": runtime_info(args.device),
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
