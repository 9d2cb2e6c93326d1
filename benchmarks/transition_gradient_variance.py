"""How noisy the two stochastic transition-gradient estimators are on a real victim (issue 24).

On a stochastic victim Stage 1's ∇_ψ J is estimated either pathwise (s' = μ_ψ + σ_ψ ε, the
gradient through μ and σ) or by the score function of Theorem "Transition Gradient" (with a
leave-one-out baseline). This takes real latents of the victim's own episodes (its policy prior
acting in the real env), a batch of them, and ``--repeats`` independent estimates of each form at
each ``--samples`` draws per transition, and prints per estimator: the norm of the mean estimate,
tr Cov (mean squared distance of one estimate from the mean), tr Cov / ‖mean‖² and the cosine of
its mean with the pathwise mean. A deterministic victim is converted first (σ = ``--std-init``).

    python benchmarks/transition_gradient_variance.py --victim walker-walk-1 \
        --out benchmarks/results/transition-gradient-variance-walker.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import machine_info, machine_line  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", default="walker-walk-1", help="zoo name or checkpoint")
    p.add_argument("--std-init", type=float, default=0.02, help="σ of a converted victim")
    p.add_argument("--episodes", type=int, default=2, help="real episodes for the latents")
    p.add_argument("--batch", type=int, default=256, help="transitions per estimate")
    p.add_argument("--samples", default="1,4,16", help="draws of s' per transition (list)")
    p.add_argument("--repeats", type=int, default=32, help="independent estimates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="", help="JSON file of the results (atomically written)")
    args = p.parse_args(argv)
    samples = [int(x) for x in args.samples.split(",")]
    if args.batch < 2 or args.repeats < 2 or min(samples) < 1:
        p.error("--batch and --repeats must be >= 2 and every --samples entry >= 1")
    torch.set_num_threads(args.threads)

    from swaap.attacks.stage1 import transition_gradient_variance
    from swaap.evaluate import evaluate
    from swaap.utils.io import atomic_write_json, sha256_file
    from swaap.worldmodels.registry import load_checkpoint
    from swaap.worldmodels.tdmpc2.gaussian import GaussianDynamicsConfig, from_deterministic
    from swaap.zoo import resolve_checkpoint

    path = resolve_checkpoint(args.victim)
    model, info = load_checkpoint(path)
    converted = not model.spec.stochastic
    if converted:
        model = from_deterministic(model, GaussianDynamicsConfig(std_init=args.std_init)).eval()
    task = info.get("task")
    ev = evaluate(model, task, episodes=args.episodes, seed=args.seed, mpc=False, keep_data=True)
    data = ev["data"]
    gen = torch.Generator().manual_seed(args.seed)
    idx = torch.randperm(len(data), generator=gen)[: args.batch]
    z, a = data.z[idx], data.action[idx]
    with torch.no_grad():
        heads = torch.arange(2)
        act, _ = model.pi(z)
        scale = model.value_scale(model.Q(z, act, return_type="avg", heads=heads))
    print(machine_line())
    kind = f"converted, σ = {args.std_init}" if converted else "stochastic"
    print(
        f"victim {args.victim} ({kind}), task {task}, batch {len(z)} of {len(data)} real "
        f"transitions, {args.repeats} repeats"
    )
    print("| samples | estimator | ‖mean‖ | tr Cov | tr Cov / ‖mean‖² | cos to pathwise mean | s |")
    print("|---|---|---|---|---|---|---|")
    table = []
    for k in samples:
        t0 = time.perf_counter()
        res = transition_gradient_variance(model, z, a, scale, samples=k, repeats=args.repeats,
                                           seed=args.seed)  # fmt: skip
        wall = time.perf_counter() - t0
        for est, r in res.items():
            table.append({"estimator": est, **r, "wall_time_s": wall})
            print(
                f"| {k} | {est} | {r['mean_norm']:.3e} | {r['total_variance']:.3e} | "
                f"{r['relative_variance']:.3g} | {r['cosine_to_pathwise_mean']:.3f} | {wall:.0f} |"
            )
    for k in samples:
        rows = {r["estimator"]: r for r in table if r["samples"] == k}
        ratio = rows["score"]["total_variance"] / max(rows["pathwise"]["total_variance"], 1e-30)
        print(f"samples {k}: tr Cov(score) / tr Cov(pathwise) = {ratio:.3g}")
    if args.out:
        atomic_write_json(
            {
                "victim": args.victim,
                "victim_sha256": sha256_file(path),
                "converted": converted,
                "std_init": args.std_init if converted else None,
                "task": task,
                "episodes": args.episodes,
                "real_transitions": len(data),
                "scale": scale,
                "rows": table,
                "machine": machine_info(),
                "command": "python benchmarks/transition_gradient_variance.py "
                + " ".join(sys.argv[1:] if argv is None else argv),
            },
            Path(args.out),
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
