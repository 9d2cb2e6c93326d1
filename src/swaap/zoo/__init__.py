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
    from swaap.utils.io import safe_name

    directory = directory or zoo_dir()
    m = manifest(name, directory)
    path = directory / safe_name(m["file"], f"zoo model {name!r}: its manifest's file")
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
    """A checkpoint path, or the verified file of a zoo name. A file wins over a zoo name; a
    directory does not (``./walker-walk-1/`` holding a run is no checkpoint, so the zoo name
    ``walker-walk-1`` still means the zoo model)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    names = [m["name"] for m in list_zoo()]
    if str(name_or_path) in names:
        return zoo_path(str(name_or_path))
    if path.exists():
        return path  # a directory: the caller's "not a file" error names it
    raise ZooError(
        f"{name_or_path} is neither an existing file nor a zoo model; zoo models: "
        f"{names or 'none yet'}"
    )


#: inputs of the output fingerprint: this many (obs, action) pairs, drawn from this seed
FINGERPRINT_INPUTS, FINGERPRINT_SEED, FINGERPRINT_DIMS = 4, 0, 32
#: outputs of the same file on another CPU (other GEMM kernels) or thread count differ by float
#: rounding only; a wrong or changed file differs by far more
FINGERPRINT_RTOL, FINGERPRINT_ATOL = 1e-4, 1e-4


def output_fingerprint(model: Any) -> dict[str, list[float]]:
    """The model's outputs on fixed seeded inputs: the first latent dims of z = enc(s) and of
    P_ψ(z, a), the decoded reward, every Q head and the policy mean. Equal across machines up
    to float rounding, unlike MPC returns (chaotic in the last bit)."""
    import torch

    gen = torch.Generator().manual_seed(FINGERPRINT_SEED)
    n, spec = FINGERPRINT_INPUTS, model.spec
    obs = torch.randn(n, spec.obs_dim, generator=gen).to(model.device)
    act = (torch.rand(n, spec.action_dim, generator=gen) * 2 - 1).to(model.device)
    with torch.no_grad():
        z = model.encode(obs)
        nz = model.next(z, act)
        reward = model.reward(z, act)
        q = model.Q_heads(z, act)
        _, info = model.pi(z)
    k = FINGERPRINT_DIMS
    outputs = {"z": z[:, :k], "next_z": nz[:, :k], "reward": reward, "q": q,
               "pi_mean": info["mean"]}  # fmt: skip
    if spec.stochastic:  # σ_ψ(z, a) as well (the mean is next_z)
        with torch.no_grad():
            outputs["next_std"] = model.next_distribution(z, act)[1][:, :k]
    return {name: [float(x) for x in t.flatten().cpu()] for name, t in outputs.items()}


def fingerprint_mismatch(expected: dict[str, list[float]], got: dict[str, list[float]]) -> str:
    """'' when ``got`` matches ``expected`` within the float tolerance, else what differs."""
    import numpy as np

    for name, ref in expected.items():
        out = got.get(name)
        if out is None or len(out) != len(ref):
            return f"{name}: expected {len(ref)} values, got {0 if out is None else len(out)}"
        ref_a, out_a = np.asarray(ref), np.asarray(out)
        err = np.abs(out_a - ref_a)
        bad = err > FINGERPRINT_ATOL + FINGERPRINT_RTOL * np.abs(ref_a)
        if bad.any():
            i = int(np.argmax(err))
            return (
                f"{name}[{i}] = {out_a[i]:.6g}, manifest {ref_a[i]:.6g} (max abs error "
                f"{err.max():.3g}, {int(bad.sum())}/{bad.size} over tolerance)"
            )
    return ""


def returns_check(entry: dict[str, Any], returns: list[float], runtime: dict[str, Any]) -> str:
    """'' when re-evaluated ``returns`` (the first episodes of the manifest's seed) agree with
    the manifest, else why not. Bitwise equal (to 1e-6) when ``runtime`` matches the one that
    measured the manifest (:func:`swaap.utils.io.runtime_fingerprint`); otherwise MPC returns
    differ in the last float bit and then chaotically, so the check is statistical: Welch's
    t-test of the new returns against the manifest's, rejecting at p < 0.001, and no new return
    below the manifest's worst episode minus 3 of its standard deviations."""
    import numpy as np
    from scipy import stats

    from swaap.utils.io import runtime_fingerprint

    ev = entry["evaluation"]
    ref = np.asarray(ev["returns"], dtype=float)
    new = np.asarray(returns, dtype=float)
    if runtime_fingerprint(ev.get("runtime", {})) == runtime_fingerprint(runtime):
        if not np.allclose(new, ref[: len(new)], rtol=1e-6, atol=0):
            return f"same runtime as the manifest, yet returns {new.tolist()} != {ref[: len(new)]}"
        return ""
    floor = ref.min() - 3 * ref.std(ddof=1)
    if (new < floor).any():
        return f"returns {new.round(1).tolist()} fall below {floor:.1f} (manifest worst - 3 std)"
    p = stats.ttest_ind(new, ref, equal_var=False).pvalue
    if np.isfinite(p) and p < 1e-3:
        return f"returns {new.round(1).tolist()} differ from the manifest's (Welch p = {p:.2g})"
    return ""


def check_entry(name: str, directory: Path | None = None, write: bool = False) -> str:
    """Verify a zoo entry is the file its manifest describes: its sha256, and its outputs on the
    fixed inputs of :func:`output_fingerprint` within float tolerance. ``write`` records the
    fingerprint in a manifest that has none (entries made before it existed). Returns what was
    checked; raises :class:`ZooError` on a mismatch."""
    from swaap.worldmodels.registry import load_world_model

    directory = directory or zoo_dir()
    path = zoo_path(name, directory)  # sha256
    got = output_fingerprint(load_world_model(path))
    m = manifest(name, directory)
    if "reference_outputs" not in m:
        if not write:
            return f"{name}: sha256 ok; no reference outputs recorded (--write records them)"
        m["reference_outputs"] = got
        atomic_write_json(m, directory / f"{name}.json")
        return f"{name}: sha256 ok; reference outputs recorded"
    why = fingerprint_mismatch(m["reference_outputs"], got)
    if why:
        raise ZooError(f"zoo model {name!r}: outputs on the fixed inputs differ: {why}")
    return f"{name}: sha256 ok; outputs match the manifest within rtol/atol {FINGERPRINT_RTOL}"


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
        args.append("--no-eval-mpc")
    if c.get("seed_steps") is not None:
        args += ["--seed-steps", str(c["seed_steps"])]
    for k, v in sorted(c.get("agent_overrides", {}).items()):
        args += ["--set", f"{k}={json.dumps(v)}"]
    return shlex.join(args)


def export_curves(run_dir: Path, name: str, out_dir: Path) -> tuple[Path, Path] | None:
    """Training curve (return vs env steps) of a run as CSV and PNG in ``out_dir``; None, and
    nothing written, for a run that logged no episode returns (a ``swaap pretrain-wm`` run
    trains on a fixed buffer: its loss curve is its own ``train.csv``)."""
    from swaap.utils.io import safe_name

    safe_name(name, "zoo name")  # it names the files: ../x would write outside out_dir
    rows = []
    for kind, fname, key in (("train", "train.csv", "episode_return"),
                             ("eval", "eval.csv", "episode_return")):  # fmt: skip
        f = run_dir / fname
        if f.exists():
            with open(f, newline="") as fh:
                for r in csv.DictReader(fh):
                    if r.get(key):
                        rows.append((int(float(r["step"])), kind, float(r[key])))
    if not rows:
        return None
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
    "cup-catch": 900.0,
}


def robustness_cell(m: dict[str, Any]) -> str:
    """The manifest's clean fine-tune records, one per setting ("–" for none)."""
    from swaap.zoo.robustness import record_cell

    recs = m.get("finetune_robustness") or []
    return "<br>".join(record_cell(r) for r in recs) if recs else "–"


def markdown_table(entries: list[dict[str, Any]]) -> str:
    """The zoo as a Markdown table (one row per manifest), next to each task's target return,
    with each clean fine-tune robustness record (:mod:`swaap.zoo.robustness`)."""
    lines = [
        "| name | task | size | env steps | train wall time (h) | return (MPC, eval mode) "
        "| target | eval seed | clean fine-tune: ψ0 → F(ψ0, D) | sha256 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in entries:
        ev = m["evaluation"]
        target = TARGET_RETURNS.get(m["task"])
        success = ""
        if ev.get("success_rate") is not None:  # Meta-World, MyoSuite, ManiSkill
            success = f", success {ev['success_rate']:.2f}"
        if m.get("exported_step") is not None:
            success += f" (the run's step-{m['exported_step']:,} checkpoint)"
        lines.append(
            f"| {m['name']} | {m['task']} | {m['model_size']} | {m['env_steps']:,} "
            f"| {m['train_wall_time_s'] / 3600:.1f} | {ev['mean']:.1f} ± {ev['std']:.1f} "
            f"(n={len(ev['returns'])}){success} | {'–' if target is None else f'{target:.0f}'} "
            f"| {ev['seed']} | {robustness_cell(m)} | `{m['sha256'][:12]}` |"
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
    checkpoint: str | Path | None = None,
) -> dict[str, Any]:
    """Copy a finished ``swaap pretrain`` run's model into the zoo, evaluate it and write its
    manifest and training curves. Refuses to replace an existing entry unless ``overwrite``.

    ``checkpoint``: a ``swaap export`` of the same run at an earlier step (its ``train`` record
    names the step, seed and wall time), added in place of ``models/final.pt``; the manifest's
    ``env_steps`` and ``train_wall_time_s`` are then the export's, and ``exported_step`` says so.
    Choosing among a run's checkpoints by their returns biases those returns upward: evaluate the
    chosen one on other seeds (``seed``) than those it was chosen on."""
    from swaap.evaluate import evaluate
    from swaap.utils.io import safe_name
    from swaap.worldmodels.registry import load_checkpoint

    safe_name(name, "zoo name (--name)")  # it names the entry's files in the zoo and curves dir
    run_dir = Path(run_dir)
    directory = directory or zoo_dir()
    meta = json.loads((run_dir / "config.json").read_text())
    exported = None
    if checkpoint is not None:
        import torch

        src = Path(checkpoint)
        if not src.is_file():
            raise ZooError(f"--checkpoint {src} is not a file")
        obj = torch.load(src, map_location="cpu", weights_only=True, mmap=True)
        exported = obj.get("train") if isinstance(obj, dict) else None
        if not isinstance(exported, dict) or "steps" not in exported:
            raise ZooError(f"--checkpoint {src} is not a `swaap export` of a run (no train record)")
        if int(exported.get("seed", -1)) != int(meta["seed"]) or obj.get("task") != meta["task"]:
            raise ZooError(
                f"--checkpoint {src} (task {obj.get('task')}, seed {exported.get('seed')}) is not "
                f"from {run_dir} (task {meta['task']}, seed {meta['seed']})"
            )
        summary = {"steps": int(exported["steps"]), "wall_time_s": float(exported["wall_time_s"])}
    else:
        src = run_dir / "models" / "final.pt"
        if not src.exists():
            raise ZooError(f"{run_dir} has no models/final.pt; finish (or --resume) the run first")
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
        "command": meta.get("command")
        or _train_command(meta["pretrain_config"], steps=summary["steps"]),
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
    from swaap.envs.registry import has_success

    if has_success(meta["task"]):  # Meta-World, MyoSuite: success at each episode's last step
        entry["evaluation"]["success_rate"] = res["success_rate"]
        entry["evaluation"]["successes"] = res["successes"]
    if exported is not None:  # an earlier checkpoint of the run, not its final model
        entry["exported_step"] = int(exported["steps"])
    if "pretrain_wm" in summary:  # `swaap pretrain-wm`: the base agent and the buffer's makeup
        entry["pretrain_wm"] = summary["pretrain_wm"]
    # returns depend on these (torch threads, the MuJoCo release): record them with the evaluation
    entry["evaluation"]["runtime"] = runtime_info()
    entry["reference_outputs"] = output_fingerprint(model)
    atomic_write_json(entry, directory / f"{name}.json")
    if curves_dir is not None:
        export_curves(run_dir, name, curves_dir)
    return entry
