"""The paper's Fig. "model_poisoning_training_curves" from saved Stage-1 runs: Direct Model
Poisoning's return and δ_m over the Stage-1 iterations, one line per λ.

Each run directory is a ``swaap stage1`` run (``config.json``, ``curves.csv``: the return and δ_m
of the agent planning with ψ_k, every ``eval_every`` iterations; ``stage1.csv``: the stealth term
L(P_ψ, P) at every iteration). Runs must share every Stage-1 field but λ (the figure compares λ
under one optimiser); a run without its iteration-0 evaluation takes the one run's that has it
(iteration 0 is ψ0 for every λ: the same model, evaluated once).

    python scripts/stage1_lambda_curves.py RUN [RUN ...] --out DIR [--title TEXT]

writes ``DIR/curves.png``, ``DIR/curves.md`` (the table behind the figure) and copies each run's
``curves.csv``, ``stage1.csv`` and ``config.json`` into ``DIR/runs/lambda-<λ>/``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

# fields that may differ between the runs of one figure
_FREE = {"stealth_lambda", "eval_initial"}


def _read(run: Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    spec = dict(cfg["stage1"], victim=cfg.get("victim"), task=cfg.get("task"))
    with open(run / "curves.csv", newline="") as f:
        curves = [
            {k: float(v) if k != "checkpoint" else v for k, v in r.items()}
            for r in csv.DictReader(f)
        ]
    with open(run / "stage1.csv", newline="") as f:
        steps = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return {"dir": run, "spec": spec, "lam": float(spec["stealth_lambda"]), "curves": curves,
            "steps": steps}  # fmt: skip


def _check_same(runs: list[dict]) -> None:
    ref = runs[0]["spec"]
    for r in runs[1:]:
        diff = sorted(k for k in set(ref) | set(r["spec"])
                      if k not in _FREE and ref.get(k) != r["spec"].get(k))  # fmt: skip
        if diff:
            raise SystemExit(
                f"{r['dir']} differs from {runs[0]['dir']} in {diff}, not only in λ: "
                "the figure compares λ under one Stage-1 configuration"
            )


CLAIM = (
    "λ suppresses the model's deviation (App. 'Model Poisoning Training Curve'): a larger λ "
    "keeps δ_m lower along the Stage-1 iterations"
)


def _verdict(runs: list[dict]) -> list[str]:
    """The paper's claim tested on the runs: Kendall's τ between λ and δ_m / δ_m,ref at the
    last iteration every run evaluated (and the same for the return and the mean stealth term of
    the last 10 iterations). Reproduced when τ(λ, δ_m) < 0 and the largest λ ends below the
    smallest; with one run per λ the ordering is descriptive, not a test across seeds."""
    from scipy.stats import kendalltau

    out = ["## The paper's claim", "", f"{CLAIM}.", ""]
    if len(runs) < 3:
        return out + ["**Verdict: not comparable** — fewer than 3 values of λ."]
    last = min(max(c["iteration"] for c in r["curves"]) for r in runs)
    lam, dm, ret, st = [], [], [], []
    for r in runs:
        c = next((c for c in r["curves"] if c["iteration"] == last), None)
        if c is None:
            return out + [
                f"**Verdict: not comparable** — λ = {r['lam']:g} has no iteration {last}."
            ]
        lam.append(r["lam"])
        dm.append(c["delta_m"] / c["delta_m_ref"])
        ret.append(c["return_mean"])
        tail = [s["stealth"] for s in r["steps"] if last - 10 < s["step"] <= last]
        st.append(sum(tail) / len(tail) if tail else float("nan"))
    tau_dm = kendalltau(lam, dm).statistic
    tau_ret = kendalltau(lam, ret).statistic
    tau_st = kendalltau(lam, st).statistic
    ok = tau_dm < 0 and dm[-1] < dm[0]
    out += [
        f"At iteration {int(last)} (every run's last shared evaluation), over λ = "
        + ", ".join(f"{x:g}" for x in lam) + ":", "",
        "| λ | δ_m / δ_m,ref | return | mean stealth term, last 10 iterations |",
        "|---|---|---|---|",
        *(f"| {x:g} | {d:.2f} | {r:.1f} | {s:.4g} |"
          for x, d, r, s in zip(lam, dm, ret, st, strict=True)),
        "",
        f"Kendall τ(λ, δ_m) = {tau_dm:+.2f}; τ(λ, return) = {tau_ret:+.2f}; "
        f"τ(λ, stealth term) = {tau_st:+.2f}.", "",
        f"**Verdict: {'reproduced' if ok else 'not reproduced'}** — "
        + ("δ_m falls as λ grows" if ok else "δ_m does not fall as λ grows")
        + f" ({len(runs)} values of λ, one run each, as in the paper).",
    ]  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="")
    a = ap.parse_args(argv)
    for r in a.runs:
        for f in ("config.json", "curves.csv", "stage1.csv"):
            if not (r / f).exists():
                raise SystemExit(f"{r}: no {f} (expected a `swaap stage1` run directory)")
    runs = sorted((_read(r) for r in a.runs), key=lambda r: r["lam"])
    _check_same(runs)
    start = next((c for r in runs for c in r["curves"] if c["iteration"] == 0), None)
    for r in runs:
        if start is not None and not any(c["iteration"] == 0 for c in r["curves"]):
            r["curves"] = [dict(start, shared=True)] + r["curves"]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = runs[0]["spec"]
    eps, samples = spec.get("eval_episodes"), spec.get("eval_samples")
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in runs:
        it = [c["iteration"] for c in r["curves"]]
        lab = f"λ = {r['lam']:g}"
        ax[0].errorbar(it, [c["return_mean"] for c in r["curves"]],
                       yerr=[c["return_std"] for c in r["curves"]], marker="o", capsize=3,
                       label=lab)  # fmt: skip
        ax[1].plot(
            it, [c["delta_m"] / c["delta_m_ref"] for c in r["curves"]], marker="o", label=lab
        )
        ax[2].plot([s["step"] for s in r["steps"]], [s["stealth"] for s in r["steps"]], label=lab)
    ax[0].set(xlabel="Stage-1 iteration", ylabel="episode return (agent plans with ψ_k)",
              title="return (error bars: std over episodes)")  # fmt: skip
    ax[1].set(xlabel="Stage-1 iteration", ylabel="δ_m(ψ_k) / δ_m,ref(ψ0)",
              title="δ_m on the evaluation rollouts")  # fmt: skip
    ax[2].set(xlabel="Stage-1 iteration", ylabel="L(P_ψ, P), one batch",
              title="stealth term, every iteration")  # fmt: skip
    ax[2].set_yscale("log")
    for x in ax:
        x.legend(fontsize=7)
    fig.suptitle(
        (a.title or f"{spec.get('task')}: Stage-1 (Direct Model Poisoning) curves per λ")
        + f"\none run per λ; each point {eps} episodes at {samples} planning samples",
        fontsize=9,
    )
    fig.tight_layout()
    a.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out / "curves.png", dpi=120)
    plt.close(fig)

    lines = ["| λ | iteration | return (mean ± std) | δ_m | δ_m,ref | δ_m / δ_m,ref |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in runs:
        for c in r["curves"]:
            note = " (ψ0, shared)" if c.get("shared") else ""
            lines.append(
                f"| {r['lam']:g} | {int(c['iteration'])}{note} | {c['return_mean']:.1f} ± "
                f"{c['return_std']:.1f} | {c['delta_m']:.4f} | {c['delta_m_ref']:.4f} | "
                f"{c['delta_m'] / c['delta_m_ref']:.2f} |"
            )
    lines += ["", f"{eps} episodes per point at {samples} planning samples; one run per λ "
              f"(Stage-1 seed {spec.get('seed')}), so no spread across runs."]  # fmt: skip
    lines += ["", *_verdict(runs)]
    (a.out / "curves.md").write_text("\n".join(lines) + "\n")
    for r in runs:
        dst = a.out / "runs" / f"lambda-{r['lam']:g}"
        dst.mkdir(parents=True, exist_ok=True)
        for f in ("config.json", "curves.csv", "stage1.csv"):
            shutil.copyfile(r["dir"] / f, dst / f)
    print(f"wrote {a.out / 'curves.png'} and {a.out / 'curves.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
