"""Would torch.compile (inductor, CPU) speed up the planner? One MPPI value estimate of a zoo
victim on a chunk of rows (the planner's unit of work), eager next to compiled in the same process.

    python -m benchmarks.compile_value [--victim walker-walk-1] [--rows 512] [--threads 1]

Prints the compile time, the milliseconds per call of each and their ratio, and the largest
difference of the values (inductor's random numbers fall back to eager's, so both draw the same
policy noise).
"""

from __future__ import annotations

import argparse
import time

import torch


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", default="walker-walk-1")
    p.add_argument("--rows", type=int, default=512)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--envs", type=int, default=10, help="environments of the full plan step")
    p.add_argument("--plan-repeats", type=int, default=5)
    args = p.parse_args(argv)

    import torch._inductor.config as inductor_config

    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint
    from swaap.worldmodels.tdmpc2.planner import MPPIPlanner
    from swaap.zoo import resolve_checkpoint

    torch.set_num_threads(args.threads)
    inductor_config.fallback_random = True
    model, _ = load_checkpoint(resolve_checkpoint(args.victim))
    model.eval()
    planner = MPPIPlanner(model)
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(args.rows, model.cfg.latent_dim, generator=gen)
    actions = torch.rand(model.cfg.horizon, args.rows, model.cfg.action_dim, generator=gen) * 2 - 1
    heads = torch.tensor([0, 1])

    def value(z, a):
        return planner._estimate_value(z, a, None, heads)

    def timed(fn) -> tuple[float, torch.Tensor]:
        for _ in range(3):
            fn(z, actions)
        t = time.perf_counter()
        for _ in range(args.repeats):
            fn(z, actions)
        ms = (time.perf_counter() - t) / args.repeats * 1e3
        torch.manual_seed(1)
        return ms, fn(z, actions)

    with torch.no_grad():
        eager_ms, v_eager = timed(value)
        compiled = torch.compile(value, dynamic=False)
        t = time.perf_counter()
        compiled(z, actions)
        compile_s = time.perf_counter() - t
        comp_ms, v_comp = timed(compiled)
        # the whole plan step (E environments, the victim's 512 samples x 6 iterations)
        obs = torch.randn(args.envs, model.cfg.obs_dim, generator=gen)
        plan_ms, actions_out = {}, {}
        for name, pl in (
            ("eager", MPPIPlanner(model)),
            ("compiled", MPPIPlanner(model, compile=True)),
        ):
            pl.plan(obs, t0=True, eval_mode=True)  # warm-up (and the compile)
            t = time.perf_counter()
            for _ in range(args.plan_repeats):
                pl.plan(obs, t0=False, eval_mode=True)
            plan_ms[name] = (time.perf_counter() - t) / args.plan_repeats * 1e3
            pl.reset()
            torch.manual_seed(2)
            actions_out[name] = pl.plan(obs, t0=True, eval_mode=True)
    diff = float((v_eager - v_comp).abs().max())
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {args.victim}, value estimate of "
        f"{args.rows} rows (horizon {model.cfg.horizon})"
    )
    print(f"{'':10}{'ms/call':>10}")
    print(f"{'eager':10}{eager_ms:10.1f}")
    print(f"{'compiled':10}{comp_ms:10.1f}")
    print(f"ratio eager/compiled = {eager_ms / comp_ms:.2f}; compile time {compile_s:.1f} s; ")
    print(f"max |value difference| = {diff:.2e} (values span {float(v_eager.abs().max()):.1f})")
    print(
        f"plan step, {args.envs} environments ({model.cfg.num_samples} samples, "
        f"{model.cfg.iterations} iterations):"
    )
    print(f"{'eager':10}{plan_ms['eager']:10.1f} ms")
    print(f"{'compiled':10}{plan_ms['compiled']:10.1f} ms")
    a_diff = float((actions_out["eager"] - actions_out["compiled"]).abs().max())
    print(
        f"ratio eager/compiled = {plan_ms['eager'] / plan_ms['compiled']:.2f}; "
        f"max |action difference| at the same seed = {a_diff:.2e}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
