"""``swaap run`` (the staged experiment pipeline, optionally a Ray sweep) and ``swaap report``."""

from __future__ import annotations

import argparse
import json

from swaap.utils.cliargs import add_option_set_flag


def add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run an experiment config end to end (resumable; --sweep for the grid on Ray)",
        description="collect D and D_all -> Stage 1 -> Stage 2 -> fine-tune -> evaluate every "
        "method -> defenses. Stages are cached under --root by the hash of their config.",
    )
    p.add_argument("config", nargs="?", default=None, help="YAML config (configs/*.yaml)")
    p.add_argument("--preset", default=None, help="base preset without a file: tiny, cpu, paper")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any field, e.g. --set stage2.poison_steps=500 (repeatable)",
    )
    p.add_argument("--root", default="runs/exp", help="where stages and results.sqlite live")
    p.add_argument("--sweep", action="store_true", help="run the config's sweep grid on Ray")
    p.add_argument("--address", default=None, help="join an existing Ray cluster")
    p.add_argument("--num-cpus", type=int, default=None, help="local Ray CPUs")
    p.add_argument(
        "--device",
        default="cpu",
        help="torch device of every stage (cpu, cuda, cuda:1); a sweep trial on cuda takes a GPU",
    )
    p.add_argument("--print-config", action="store_true", help="print the resolved config, exit")
    p.set_defaults(func=cmd_run)

    r = sub.add_parser("report", help="tables and figures from saved results")
    r.add_argument("roots", nargs="+", help="run roots (results.sqlite) or rows.csv files")
    r.add_argument("--out", required=True, help="report folder")
    r.add_argument(
        "--name",
        action="append",
        default=None,
        help="only this experiment (a config's `name`; repeatable). Default: all, one table each",
    )
    r.add_argument(
        "--paper-figures", default=None, metavar="DIR", help="also write the paper's figures "
        "and ablations, each with its claim and our verdict, into DIR (issue 22)",
    )  # fmt: skip
    r.add_argument(
        "--config", default=None, metavar="CFG", help="the config that was run: coverage.md "
        "then lists its sweep's trials that have no rows yet (a grid stopped part-way)",
    )  # fmt: skip
    add_option_set_flag(r, "name=main")
    r.set_defaults(func=cmd_report)

    c = sub.add_parser(
        "claims",
        help="the paper's claims, each with the paper's number beside ours (from saved results)",
    )
    c.add_argument("roots", nargs="+", help="run roots (results.sqlite) or reports' rows.csv files")
    c.add_argument("--out", required=True, help="the Markdown file to write (claims.md)")
    add_option_set_flag(c, "out=claims.md")
    c.set_defaults(func=cmd_claims)


def _config(args):
    import sys

    from swaap.runner.config import experiment_config, load_config

    if args.config:
        if args.preset:
            raise ValueError("give a config file or --preset, not both (a file names its preset)")
        return load_config(args.config, args.set)
    if not args.preset:  # say what a bare `swaap run` is about to do: the paper takes hours
        print(
            "no config given: using the 'paper' preset (the paper's full protocol: many hours on "
            "a CPU; try --preset cpu, --preset tiny for a smoke test, or configs/demo.yaml)",
            file=sys.stderr,
        )
    return experiment_config(args.preset or "paper", None, args.set)


def _check_device(name: str) -> str:
    """``--device`` as torch spells it; a clear error before any work if it cannot be used."""
    import torch

    try:
        dev = torch.device(name)
    except RuntimeError as e:
        msg = f"--device: {name!r} is not a torch device (cpu, cuda, cuda:1): {e}"
        raise ValueError(msg) from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine (use cpu)")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {name}: only cpu and cuda devices are supported")
    return str(dev)


def cmd_run(args: argparse.Namespace) -> int:
    import dataclasses

    cfg = _config(args)
    device = _check_device(args.device)
    if args.print_config:
        print(json.dumps(dataclasses.asdict(cfg), indent=1))
        return 0
    from swaap.utils.io import check_writable

    check_writable(args.root, "--root", directory=True)
    if args.sweep:
        from swaap.runner.sweep import run_sweep

        res = run_sweep(cfg, args.root, address=args.address, num_cpus=args.num_cpus, device=device)
        print(json.dumps({k: v for k, v in res.items() if k != "failed"}, indent=1))
        for f in res["failed"]:
            print(f"FAILED trial {f['trial']} (seed {f['seed']}, {f['victim']}): {f['error']}")
        return 0 if not res["failed"] else 1
    from swaap.runner.pipeline import run_experiment
    from swaap.runner.report import main_table

    rows = run_experiment(cfg, args.root, device=device)
    md, _ = main_table(rows)
    print(md)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from swaap.runner.report import build_report
    from swaap.utils.io import check_writable

    check_writable(args.out, "--out", directory=True)
    if args.paper_figures:
        check_writable(args.paper_figures, "--paper-figures", directory=True)
    grid = None
    if args.config:
        from swaap.runner.config import load_config
        from swaap.runner.sweep import trials

        grid = trials(load_config(args.config))
    res = build_report(
        args.roots, args.out, names=args.name, paper_figures=args.paper_figures, grid=grid
    )
    print(f"report: {res['rows']} rows, figures {res['figures']} -> {res['out']}/index.md")
    if args.paper_figures:
        status = res["paper_figures"]
        counts = {s: sum(v == s for v in status.values()) for s in sorted(set(status.values()))}
        print(f"paper figures: {counts} -> {args.paper_figures}/index.md")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    from swaap.runner.claims import claims_table
    from swaap.runner.report import load_rows
    from swaap.utils.io import atomic_write_text, check_writable

    check_writable(args.out, "--out")
    sources = "\n".join(f"- `{r}`" for r in args.roots)
    md = claims_table(load_rows(args.roots))
    head = f"# The paper's claims, ours beside them\n\nFrom:\n{sources}\n\n"
    atomic_write_text(head + md, args.out)
    print(md)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's verbs to ``sub``."""
    add_run(sub)
