"""The victim zoo: TD-MPC2 checkpoints shipped inside the package, one JSON manifest each.

A manifest records task, model size, seed, env steps, wall time, the command that trained the
model, its evaluation by :func:`swaap.evaluate.evaluate` (mean, std, per-episode returns, seed,
batch size) and the checkpoint's sha256. A file whose hash does not match is refused.
"""

from __future__ import annotations

import csv
import json
import os
import shlex
import shutil
from pathlib import Path
from typing import Any

from swaap.utils.io import atomic_write_json, runtime_info, sha256_file

ZOO_DIR = Path(__file__).resolve().parent / "checkpoints"
MANIFEST_FORMAT = "swaap-zoo-manifest"


class ZooError(ValueError):
    """A zoo name that does not exist, or a zoo file that does not match its manifest."""


def zoo_dir() -> Path:
    """The zoo folder (``SWAAP_ZOO_DIR`` overrides the packaged one, e.g. for tests)."""
    return Path(os.environ.get("SWAAP_ZOO_DIR", ZOO_DIR))


def list_zoo(directory: Path | None = None) -> list[dict[str, Any]]:
    """All manifests, sorted by name."""
    directory = directory or zoo_dir()
    if not directory.is_dir():
        return []
    out = []
    for path in sorted(directory.glob("*.json")):
        manifest = json.loads(path.read_text())
        if manifest.get("format") == MANIFEST_FORMAT:
            out.append(manifest)
    return out


def manifest(name: str, directory: Path | None = None) -> dict[str, Any]:
    for m in list_zoo(directory):
        if m["name"] == name:
            return m
    names = [m["name"] for m in list_zoo(directory)]
    raise ZooError(f"no zoo model named {name!r}; the zoo has: {names or 'nothing yet'}")


def zoo_path(name: str, directory: Path | None = None, verify: bool = True) -> Path:
    """The checkpoint file of zoo model ``name``, after checking its sha256 against the manifest."""
    directory = directory or zoo_dir()
    m = manifest(name, directory)
    path = directory / m["file"]
    if not path.exists():
        raise ZooError(f"zoo model {name!r}: its file {path} is missing")
    if verify:
        digest = sha256_file(path)
        if digest != m["sha256"]:
            raise ZooError(
                f"zoo model {name!r}: {path} has sha256 {digest}, but its manifest says "
                f"{m['sha256']}; the file is corrupt or was replaced — refusing to load it"
            )
    return path


def resolve_checkpoint(name_or_path: str | os.PathLike) -> Path:
    """A checkpoint path, or the verified file of a zoo name."""
    path = Path(name_or_path)
    if path.exists():
        return path
    names = [m["name"] for m in list_zoo()]
    if str(name_or_path) in names:
        return zoo_path(str(name_or_path))
    raise ZooError(
        f"{name_or_path} is neither an existing file nor a zoo model; zoo models: "
        f"{names or 'none yet'}"
    )


def _train_command(pretrain_config: dict[str, Any], steps: int) -> str:
    """The ``swaap pretrain`` command of a run; ``steps``: the env steps it reached, which is more
    than its last ``--steps`` when it was stopped past that and finished with ``--resume``."""
    c = pretrain_config
    args = [
        "swaap", "pretrain",
        "--task", c["task"],
        "--model-size", str(c["model_size"]),
        "--preset", c["preset"],
        "--steps", str(steps),
        "--seed", str(c["seed"]),
        "--eval-every", str(c["eval_every"]),
        "--eval-episodes", str(c["eval_episodes"]),
        "--checkpoint-every", str(c["checkpoint_every"]),
    ]  # fmt: skip
    if not c["mpc"]:
        args.append("--no-mpc")
    if not c.get("eval_mpc", True):
        args.append("--eval-policy")
    if c.get("seed_steps") is not None:
        args += ["--seed-steps", str(c["seed_steps"])]
    for k, v in sorted(c.get("agent_overrides", {}).items()):
        args += ["--set", f"{k}={json.dumps(v)}"]
    return shlex.join(args)


def export_curves(run_dir: Path, name: str, out_dir: Path) -> tuple[Path, Path]:
    """Training curve (return vs env steps) of a run as CSV and PNG in ``out_dir``."""
    rows = []
    for kind, fname, key in (("train", "train.csv", "episode_return"),
                             ("eval", "eval.csv", "episode_return")):  # fmt: skip
        f = run_dir / fname
        if f.exists():
            with open(f, newline="") as fh:
                for r in csv.DictReader(fh):
                    if r.get(key):
                        rows.append((int(float(r["step"])), kind, float(r[key])))
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / f"{name}.csv", out_dir / f"{name}.png"
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "kind", "episode_return"])
        w.writerows(sorted(rows))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for kind, style in (("train", dict(alpha=0.5, lw=1)), ("eval", dict(marker="o", lw=2))):
        pts = sorted((s, r) for s, k, r in rows if k == kind)
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=kind, **style)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(name)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
    return csv_path, png_path


#: return each zoo task should reach (mean over 10 MPC episodes in eval mode): what TD-MPC2's
#: published DMControl curves reach within ~100k steps (the zoo issue's targets)
TARGET_RETURNS: dict[str, float] = {
    "walker-walk": 900.0,
    "cheetah-run": 500.0,
    "reacher-easy": 900.0,
    "cartpole-swingup": 800.0,
    "finger-spin": 900.0,
}


def markdown_table(entries: list[dict[str, Any]]) -> str:
    """The zoo as a Markdown table (one row per manifest), next to each task's target return."""
    lines = [
        "| name | task | size | env steps | train wall time (h) | return (MPC, eval mode) "
        "| target | eval seed | sha256 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in entries:
        ev = m["evaluation"]
        target = TARGET_RETURNS.get(m["task"])
        lines.append(
            f"| {m['name']} | {m['task']} | {m['model_size']} | {m['env_steps']:,} "
            f"| {m['train_wall_time_s'] / 3600:.1f} | {ev['mean']:.1f} ± {ev['std']:.1f} "
            f"(n={len(ev['returns'])}) | {'–' if target is None else f'{target:.0f}'} "
            f"| {ev['seed']} | `{m['sha256'][:12]}` |"
        )
    return "\n".join(lines)


def add_to_zoo(
    run_dir: str | os.PathLike,
    name: str,
    episodes: int = 10,
    seed: int = 0,
    num_envs: int = 2,
    directory: Path | None = None,
    curves_dir: Path | None = None,
    device: str = "cpu",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Copy a finished ``swaap pretrain`` run's model into the zoo, evaluate it and write its
    manifest and training curves. Refuses to replace an existing entry unless ``overwrite``."""
    from swaap.evaluate import evaluate
    from swaap.worldmodels.tdmpc2.checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    directory = directory or zoo_dir()
    src = run_dir / "models" / "final.pt"
    if not src.exists():
        raise ZooError(f"{run_dir} has no models/final.pt; finish (or --resume) the run first")
    meta = json.loads((run_dir / "config.json").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    dest = directory / f"{name}.pt"
    if (directory / f"{name}.json").exists() and not overwrite:
        raise ZooError(f"zoo entry {name!r} already exists in {directory}; pass overwrite")
    directory.mkdir(parents=True, exist_ok=True)
    # evaluate a private copy; the entry (file, then manifest) appears only once it is measured,
    # so an interrupted add leaves no half-made entry behind
    tmp = dest.with_suffix(".pt.tmp")
    shutil.copyfile(src, tmp)
    try:
        model, info = load_checkpoint(tmp, device=device)
        res = evaluate(model, meta["task"], episodes=episodes, seed=seed, num_envs=num_envs)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    sha, size = sha256_file(tmp), tmp.stat().st_size
    os.replace(tmp, dest)
    entry = {
        "format": MANIFEST_FORMAT,
        "name": name,
        "file": dest.name,
        "sha256": sha,
        "bytes": size,
        "task": meta["task"],
        "model_size": info["model_size"],
        "num_parameters": info["num_parameters"],
        "seed": meta["seed"],
        "env_steps": summary["steps"],
        "train_wall_time_s": summary["wall_time_s"],
        "git_revision": meta["git_revision"],
        "command": _train_command(meta["pretrain_config"], steps=summary["steps"]),
        "evaluation": {
            k: res[k]
            for k in (
                "episodes",
                "seed",
                "num_envs",
                "mpc",
                "eval_mode",
                "mean",
                "std",
                "returns",
                "wall_time_s",
            )
        },  # fmt: skip
    }
    # returns depend on these (torch threads, the MuJoCo release): record them with the evaluation
    entry["evaluation"]["runtime"] = runtime_info()
    atomic_write_json(entry, directory / f"{name}.json")
    if curves_dir is not None:
        export_curves(run_dir, name, curves_dir)
    return entry
