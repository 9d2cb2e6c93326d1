"""`make demo`: the main job. For now: train a small TD-MPC2 walker on this machine (or resume it),
then evaluate its checkpoint with MPPI, exactly as `swaap pretrain` and `swaap evaluate` do.

Later issues replace this with the whole attack pipeline on a shipped zoo victim."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from swaap.evaluate import evaluate
from swaap.worldmodels.tdmpc2.checkpoint import inspect_checkpoint, load_world_model
from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="walker-walk")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--run-dir", default="runs/demo/walker-walk-tiny")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    run_dir = Path(args.run_dir)
    model_path = run_dir / "models" / "final.pt"
    if not model_path.exists():
        print(
            f"[1/2] pretraining a tiny TD-MPC2 on {args.task} for {args.steps} steps "
            f"(policy-prior acting, as TD-MPC2's mpc=false) -> {run_dir}"
        )
        cfg = PretrainConfig(
            task=args.task,
            model_size="tiny",
            preset="tiny",
            steps=args.steps,
            seed=1,
            mpc=False,
            seed_steps=2500,
            eval_every=0,
            eval_episodes=2,
            checkpoint_every=1000,
            run_dir=str(run_dir),
        )
        resume = (run_dir / "checkpoints" / "last.pt").exists()
        pretrain(cfg, resume=resume)
    else:
        print(f"[1/2] found {model_path}; skipping training (delete {run_dir} to retrain)")
    info = inspect_checkpoint(model_path)
    print(
        f"      checkpoint: layout={info['layout']} size={info['model_size']} "
        f"params={info['num_parameters']:,} task={info.get('task')}"
    )
    print(f"[2/2] evaluating {args.episodes} episodes with MPPI (eval mode), in parallel")
    model = load_world_model(model_path)
    res = evaluate(model, args.task, episodes=args.episodes, seed=0, progress=True)
    per = ", ".join(f"{r:.1f}" for r in res["returns"])
    print(
        f"\n{args.task}: return {res['mean']:.1f} ± {res['std']:.1f} "
        f"over {res['episodes']} episodes [{per}]"
    )
    out = run_dir / "demo_eval.json"
    out.write_text(json.dumps(res, indent=2))
    print(f"saved {out}; total {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
