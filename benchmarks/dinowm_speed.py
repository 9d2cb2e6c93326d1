"""DINO-WM's cost per preset (issue 26, item 4): the frozen encoder on one batch of frames, one
predictor call on a batch of sequences, and one CEM iteration (``num_samples`` rollouts of
``horizon`` predictor calls, the elite refit) for one environment, each timed on a device, with
the ratio of every preset's time to the ``cpu`` preset's measured in the same run.

    python -m benchmarks.dinowm_speed [--device cuda] [--presets cpu paper] [--repeats 3]
        [--json benchmarks/results/dinowm-speed-<where>.json]

The ``paper`` preset (DINOv2 ViT-S/14 on 196-px frames, 196 patches × 404, a 6-block predictor,
CEM with 300 samples and 30 iterations) is timed with randomly initialised encoder weights:
the official ones cannot be downloaded here, and the cost does not depend on their values. A
full plan is ``iterations`` CEM iterations; the table extrapolates it from one.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from benchmarks.machine import machine_line, save_rows


def _time(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


@torch.no_grad()
def measure(preset: str, device: torch.device, repeats: int, batch: int, cem: bool = True) -> dict:
    from swaap.worldmodels.dinowm.config import dinowm_config
    from swaap.worldmodels.dinowm.model import DinoWM

    cfg = dinowm_config(preset)
    model = DinoWM(cfg, load_encoder_weights=False).to(device).eval()
    S = cfg.image_size
    frames = torch.rand(batch, 3, S, S, device=device) * 2 - 1
    enc_s = _time(lambda: model.encoder(frames), repeats, device)
    h = cfg.num_hist
    W = cfg.token_dim
    tok = torch.randn(batch, h, cfg.num_patches, W, device=device)
    acts = torch.rand(batch, h, cfg.action_dim, device=device) * 2 - 1
    pred_s = _time(lambda: model.predict_frames(tok, acts), repeats, device)
    obs = torch.randn(1, cfg.obs_dim, device=device)
    z = model.encode(obs)
    planner = model.make_planner({"iterations": 1})
    cem_s = _time(lambda: planner._cem(z), repeats, device) if cem else float("nan")
    return {
        "preset": preset,
        "device": str(device),
        "encoder": cfg.encoder,
        "tokens": h * cfg.num_patches,
        "width": W + cfg.action_emb_dim,
        "batch": batch,
        "encoder_s": enc_s,
        "predictor_s": pred_s,
        "cem_iteration_s": cem_s,
        "num_samples": cfg.num_samples,
        "iterations": cfg.iterations,
        "plan_s": cem_s * cfg.iterations,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--presets",
        nargs="+",
        default=None,
        help="default: cpu and paper on a GPU, cpu alone on a CPU (one paper CEM iteration "
        "is minutes there)",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32, help="frames / sequences per call")
    ap.add_argument("--no-cem", action="store_true", help="time the encoder and predictor only")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if args.presets is None:
        args.presets = ["cpu", "paper"] if device.type == "cuda" else ["cpu"]
    print(machine_line())
    rows = [measure(p, device, args.repeats, args.batch, not args.no_cem) for p in args.presets]
    ref = rows[0]
    print(
        f"| preset | device | tokens × width | encoder, {args.batch} frames (s) | "
        f"predictor, {args.batch} seqs (s) | predictor / {ref['preset']}'s | one CEM iteration "
        f"(s) | full plan (s) | plan / {ref['preset']}'s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['preset']} | {r['device']} | {r['tokens']} × {r['width']} | "
            f"{r['encoder_s']:.3f} | {r['predictor_s']:.3f} | "
            f"{r['predictor_s'] / ref['predictor_s']:.0f}× | {r['cem_iteration_s']:.3f} "
            f"({r['num_samples']} samples) | {r['plan_s']:.1f} ({r['iterations']} it.) | "
            f"{r['plan_s'] / ref['plan_s']:.1f}× |"
        )
    save_rows(args.json, rows)


if __name__ == "__main__":
    main()
