"""``swaap zoo [list | path | check | add | robustness]``: the shipped victim checkpoints and their
fine-tune robustness records.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from swaap.utils.cliargs import add_option_set_flag


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_zoo(sub)


def add_zoo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("zoo", help="the shipped victim checkpoints: list, path, add")
    p.add_argument("--json", action="store_true", help="list as JSON")
    p.add_argument("--markdown", action="store_true", help="list as a Markdown table")
    add_option_set_flag(p, "markdown=true")
    zsub = p.add_subparsers(dest="zoo_verb", metavar="ACTION")
    pp = zsub.add_parser("path", help="print the (sha256-verified) file of a zoo model")
    pp.add_argument("name", help="zoo model name")
    add_option_set_flag(pp, None)
    pc = zsub.add_parser(
        "check", help="verify zoo files: sha256 and outputs on fixed inputs (float tolerance)"
    )
    pc.add_argument("names", nargs="*", help="default: every entry")
    pc.add_argument(
        "--write", action="store_true", help="record reference outputs where a manifest has none"
    )
    add_option_set_flag(pc, "write=true")
    pa = zsub.add_parser("add", help="add a finished pretrain run to the zoo (evaluates it)")
    pa.add_argument("run_dir", help="a finished swaap pretrain run directory")
    pa.add_argument("--name", required=True, help="zoo name (a plain file name)")
    pa.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    pa.add_argument("--seed", type=int, default=0, help="evaluation seed")
    pa.add_argument("--num-envs", type=int, default=2, help="episodes run in parallel")
    pa.add_argument("--curves-dir", default="docs/zoo", help="where the curves go")
    pa.add_argument("--overwrite", action="store_true", help="replace an entry")
    pa.add_argument(
        "--checkpoint",
        default=None,
        help="a `swaap export` of this run at an earlier step, added instead of models/final.pt "
        "(its step and wall time go in the manifest)",
    )
    add_option_set_flag(pa, "episodes=20")
    add_zoo_robustness(zsub)
    p.set_defaults(func=cmd_zoo)


def add_zoo_robustness(zsub) -> None:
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
        "--psi0-from", default=None, help="a zoo entry (name, or a staged manifest .json) whose "
        "own evaluation is taken as the psi0 cell: the same evaluate() call, not run twice",
    )  # fmt: skip
    pr.add_argument(
        "--write", action="store_true", help="store the finished record in the zoo manifest"
    )
    pr.add_argument(
        "--entry", default=None, help="with --write: the zoo entry to store it in (default: the "
        "victim; give it when the victim is the entry's checkpoint path)",
    )  # fmt: skip


def cmd_zoo_robustness(args: argparse.Namespace) -> int:
    from swaap import zoo
    from swaap.utils.cliargs import overrides
    from swaap.zoo import robustness as rb

    given = overrides(args, rb.RobustnessConfig) | {
        "victim": args.victim,
        "work_dir": args.work_dir,
        "extra": {"command": "swaap " + " ".join(sys.argv[1:])},  # with the global flags
    }
    from swaap.runner.config import suite_protocol

    for k, v in suite_protocol(args.victim).get("finetune", {}).items():
        given.setdefault(k, v)  # Meta-World, MyoSuite: the paper's fine-tune unless told
    cfg = rb.RobustnessConfig(**given).validate()
    entry_name = args.entry or args.victim
    if args.write:
        zoo.manifest(entry_name)  # a zoo entry, before any work
    if args.psi0_from:
        src = Path(args.psi0_from)
        if src.suffix == ".json" and src.exists():
            entry = json.loads(src.read_text())
        else:
            entry = zoo.manifest(args.psi0_from)
        if rb.adopt_psi0(cfg, entry, f"the evaluation of zoo entry {args.psi0_from}"):
            print(f"psi0 cell adopted from {args.psi0_from}")
    if args.reuse:
        copied = rb.reuse_from(cfg, args.reuse)
        print(f"reused from {args.reuse}: {', '.join(copied) or 'nothing new'}")
    rec = rb.run(cfg, cells=args.cells)
    if rec is None:
        print(f"cells still missing in {args.work_dir}; run again to finish")
        return 0
    print(f"{args.victim}: {rb.record_line(rec)}")
    if args.write:
        rb.add_record(entry_name, rec)
        print(f"stored in the manifest of {entry_name}")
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
            checkpoint=args.checkpoint,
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
