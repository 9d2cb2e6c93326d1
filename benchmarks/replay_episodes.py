"""The training episodes of a `swaap pretrain` run, read from its resume checkpoint's replay buffer.

One row per stored episode: its return and, for reacher, where the target was (radius and angle
around the arm's base, from the first observation: finger position by forward kinematics of the
two joint angles, plus `to_target`) and the closest the finger came. It shows *which* episodes a
run fails, e.g. reacher-easy targets on one side of the base while the other side is solved.

    python -m benchmarks.replay_episodes /work/zoo-runs/reacher-easy-1 [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

# dm_control's reacher.xml: upper arm 0.12, hand body at 0.12 from the wrist to the finger
REACHER_LINKS = (0.12, 0.12)


def episodes(run_dir: Path) -> tuple[str, int, list[dict[str, float]]]:
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True, map_location="cpu")
    task = json.loads((run_dir / "config.json").read_text())["task"]
    buf = state["buffer"]
    obs, rew = buf["obs"].numpy(), buf["reward"].numpy()
    rows = [{"episode": i, "return": float(r)} for i, r in enumerate(rew.sum(1))]
    if task.startswith("reacher"):
        # observation: joint angles (2), to_target (2), joint velocities (2)
        q = obs[:, 0, :2]
        l1, l2 = REACHER_LINKS
        fx = l1 * np.cos(q[:, 0]) + l2 * np.cos(q[:, 0] + q[:, 1])
        fy = l1 * np.sin(q[:, 0]) + l2 * np.sin(q[:, 0] + q[:, 1])
        tx, ty = fx + obs[:, 0, 2], fy + obs[:, 0, 3]
        dist = np.linalg.norm(obs[:, :, 2:4], axis=-1)
        for row, r, a, d0, dmin in zip(
            rows, np.hypot(tx, ty), np.degrees(np.arctan2(ty, tx)), dist[:, 0], dist.min(1),
            strict=True,
        ):  # fmt: skip
            row.update(target_radius=float(r), target_angle_deg=float(a), start_distance=float(d0),
                       min_distance=float(dmin))  # fmt: skip
    return task, int(state["step"]), rows


def markdown(run_dir: Path, task: str, step: int, rows: list[dict[str, float]]) -> str:
    keys = list(rows[0])
    out = [
        f"# Training episodes of `{run_dir.name}` ({task}, buffer at step {step:,})",
        "",
        f"`python -m benchmarks.replay_episodes {run_dir}`",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    whole = ("episode", "return", "target_angle_deg")
    for r in rows:
        cells = (f"{r[k]:.0f}" if k in whole else f"{r[k]:.3f}" for k in keys)
        out.append("| " + " | ".join(cells) + " |")
    if "target_angle_deg" in keys:
        out += [
            "",
            "Episodes with return ≥ 500 (solved) vs < 100 (missed), after the first 10:",
            "",
        ]
        late = rows[10:]
        for name, sel in (("solved", [r for r in late if r["return"] >= 500]),
                          ("missed", [r for r in late if r["return"] < 100])):  # fmt: skip
            ang = np.array([r["target_angle_deg"] for r in sel])
            upper = int((ang > 0).sum()) if len(ang) else 0
            out.append(
                f"- {name}: {len(sel)} episodes, {upper} with the target at angle > 0 "
                f"(upper half-plane), {len(sel) - upper} at angle ≤ 0"
            )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    task, step, rows = episodes(args.run_dir)
    md = markdown(args.run_dir, task, step, rows)
    print(md)
    if args.out:
        from swaap.utils.io import atomic_write_text

        atomic_write_text(md, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
