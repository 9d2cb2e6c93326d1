"""The backbone contract and registry: nothing outside a backbone's folder reaches into it, the
contract holds for every registered backbone, and a toy backbone (``toy_backbone.py``, one file
plus one ``register`` call) runs through the generic code: collection, evaluation, fine-tuning,
Stage 1's gradients, Stage 2, PGD and the zoo fingerprint."""

from __future__ import annotations

import ast
import copy
from pathlib import Path

import pytest
import torch

import toy_backbone
from swaap.worldmodels import registry
from swaap.worldmodels.base import Planner, WorldModel

SRC = Path(__file__).resolve().parents[1] / "src" / "swaap"
TASK = "cartpole-balance"  # obs 5, action 1


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            out += [(node.lineno, node.module)]
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


def test_no_module_outside_a_backbone_imports_its_internals():
    registry._register_builtin()
    offenders = []
    for name in registry.BACKBONES:
        pkg = f"swaap.worldmodels.{name}"
        folder = f"worldmodels/{name}/"
        for f in SRC.rglob("*.py"):
            rel = f.relative_to(SRC).as_posix()
            if rel.startswith(folder) or rel == "worldmodels/registry.py":
                continue
            offenders += [
                f"{rel}:{line} {mod}"
                for line, mod in _imports(f)
                if mod == pkg or mod.startswith(pkg + ".")
            ]
    assert offenders == []
    # the scan sees such an import where there is one (the tests' own helpers have them)
    helpers = Path(__file__).with_name("helpers.py")
    assert any(m.startswith("swaap.worldmodels.tdmpc2") for _, m in _imports(helpers))


@pytest.fixture
def toy():
    registry.register(toy_backbone.backbone())
    yield registry.get("toy")
    registry.unregister("toy")


@pytest.fixture(params=["tdmpc2", "toy", "dinowm"])
def backbone(request, toy):
    return registry.get(request.param)


DIMS = {"dinowm": (392, 10)}  # a Push-T layout of 8-px frames; the others take any (obs, action)


def _dims(bb) -> tuple[int, int]:
    return DIMS.get(bb.name, (5, 1))


def _tiny(bb, seed=0):
    torch.manual_seed(seed)
    model = bb.tiny(*_dims(bb)).eval()
    with torch.no_grad():  # TD-MPC2 zero-initialises its reward / Q outputs
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return model


def test_contract_holds(backbone, tmp_path):
    model = _tiny(backbone)
    assert isinstance(model, WorldModel)
    spec = model.spec
    O, A = _dims(backbone)
    assert spec.backbone == backbone.name and (spec.obs_dim, spec.action_dim) == (O, A)
    obs, a = torch.randn(7, O), torch.rand(7, A) * 2 - 1
    z = model.encode(obs)
    assert z.shape == (7, spec.latent_dim) and spec.latent.is_valid(z)
    nz, r = model.step(z, a)
    assert nz.shape == z.shape and spec.latent.is_valid(nz) and r.shape == (7,)
    torch.testing.assert_close(nz, model.next(z, a))
    torch.testing.assert_close(r, model.reward(z, a).squeeze(-1))
    heads = model.Q_heads(z, a)
    assert heads.dim() == 3 and heads.shape[1:] == (7, 1)
    assert model.Q(z, a, return_type="avg").shape == (7, 1)
    act, info = model.pi(z)
    assert act.shape == (7, A) and bool((act.abs() <= 1).all()) and "mean" in info
    # parameter groups are disjoint, and each loss reaches its own group
    groups = {
        "dynamics": model.dynamics_parameters(),
        "policy": model.policy_parameters(),
        "value": model.value_parameters(),
    }
    ids = [id(p) for g in groups.values() for p in g]
    assert len(ids) == len(set(ids))
    for name, loss in (
        ("dynamics", model.dynamics_loss(z.detach(), a, nz.detach() + 0.1)),
        ("policy", model.policy_objective(z.detach(), scale=2.0)),
        ("value", model.td_loss(z.detach(), a, torch.ones(7, 1))),
    ):
        model.zero_grad(set_to_none=True)
        loss.backward()
        touched = {n for n, g in groups.items() if any(p.grad is not None for p in g)}
        assert touched == {name}, (name, touched)
    assert model.value_scale(model.Q(z, a, return_type="avg").detach()) > 0
    model.update_targets()
    # the planner
    plan = model.planner_defaults()
    assert {"num_samples", "horizon", "iterations"} <= set(plan)
    planner = model.make_planner(model.planner_overrides(num_samples=8, horizon=2))
    assert isinstance(planner, Planner)
    assert planner.plan(obs[:3], t0=True, eval_mode=True).shape == (3, A)
    # dynamics state and checkpoints round-trip through the registry
    other = _tiny(backbone, seed=1)
    other.load_dynamics_state(model.dynamics_state())
    torch.testing.assert_close(other.next(z, a), model.next(z, a))
    path = registry.save_checkpoint(tmp_path / "m.pt", model, TASK)
    assert registry.backbone_for(path) is backbone
    loaded, info = registry.load_checkpoint(path)
    assert info["task"] == TASK and type(loaded) is type(model)
    torch.testing.assert_close(loaded.next(z, a), model.next(z, a))


def test_unknown_format_and_unregistered_model_are_refused(tmp_path, toy):
    torch.save({"format": "nobody-wm", "model": {}}, tmp_path / "x.pt")
    with pytest.raises(registry.RegistryError, match="'nobody-wm' is not one of"):
        registry.load_checkpoint(tmp_path / "x.pt")
    model = _tiny(toy)
    registry.unregister("toy")
    with pytest.raises(registry.RegistryError, match="unknown backbone 'toy'"):
        registry.save_checkpoint(tmp_path / "y.pt", model, TASK)
    with pytest.raises(registry.RegistryError, match="not a swaap WorldModel"):
        registry.backbone_of(torch.nn.Linear(2, 2))
    with pytest.raises(registry.RegistryError, match="unknown fast paths"):
        registry.set_acceleration(warp_drive=True)


def test_generic_code_runs_on_the_toy_backbone(toy, tmp_path):
    from swaap.attacks.pgd import PGDConfig, pgd_poison
    from swaap.attacks.stage1 import (
        policy_return_gradient,
        transition_return_gradient,
        value_spread,
    )
    from swaap.attacks.stage2 import poison, stage2_config
    from swaap.data.collect import collect_dataset
    from swaap.evaluate import evaluate
    from swaap.finetune import finetune, finetune_config
    from swaap.metrics import model_distance
    from swaap.zoo import output_fingerprint

    victim = _tiny(toy)
    over = victim.planner_overrides(num_samples=8)
    data = collect_dataset(victim, TASK, 60, seed=0, mpc=True, num_envs=2, planner_overrides=over,
                           progress=False)  # fmt: skip
    data_all = collect_dataset(victim, TASK, 120, seed=50, mpc=False, num_envs=2, progress=False)
    assert len(data) == 60 and data.z.shape[1] == victim.spec.latent_dim
    res = evaluate(victim, TASK, episodes=2, seed=0, num_envs=2, planner_overrides=over,
                   max_steps=20)  # fmt: skip
    assert len(res["returns"]) == 2
    tuned, log = finetune(victim, data, finetune_config("tiny", epochs=2))
    assert model_distance(victim, tuned, data_all.z, data_all.action) > 0
    g = transition_return_gradient(victim, data.z[:16], data.action[:16], scale=1.0)
    assert len(g) == len(victim.dynamics_parameters()) and all(torch.isfinite(x).all() for x in g)
    g = policy_return_gradient(victim, data.z[:16], scale=1.0)
    assert len(g) == len(victim.policy_parameters())
    assert value_spread(victim, data.z[:16], num_actions=4).shape == (16,)
    target = copy.deepcopy(victim)
    with torch.no_grad():
        for p in target.dynamics_parameters():
            p.add_(0.05 * torch.randn_like(p))
    result = poison(victim, target, data, data_all, stage2_config("tiny", poison_ratio=0.1))
    assert result.budget_used == 6 and int(result.data.poisoned.sum()) == 6
    changed = (result.data.next_z != data.next_z).any(-1)
    assert bool(changed[result.indices].all()) and int(changed.sum()) == 6
    pgd = pgd_poison(victim, data, PGDConfig(poison_ratio=0.1, steps=2))
    assert pgd.budget_used == 6
    fp = output_fingerprint(victim)
    assert len(fp["q"]) > 0 and all(map(lambda v: v == v, fp["z"]))


def _shift_attack():
    """A toy attack: the first floor(r_p·|D|) next-state targets replaced by the current latent
    (a 'stay put' model). Defined and registered in this test only."""
    from swaap.attacks.base import DataPoisoningAttack
    from swaap.attacks.stage2 import PoisonResult, apply_targets
    from swaap.data.dataset import poison_budget

    class ShiftAttack(DataPoisoningAttack):
        name, title = "toy-shift", "Toy shift"
        default = False

        def key(self, settings):
            return {"poison_ratio": settings.stage2.poison_ratio}

        def poison(self, victim, data, settings, target=None, data_all=None, progress=False):
            budget = poison_budget(settings.stage2.poison_ratio, len(data))
            idx = torch.arange(budget)
            return PoisonResult(apply_targets(data, idx, data.z[idx]), idx, budget, self.name)

    return ShiftAttack()


@pytest.fixture
def shift_attack():
    from swaap.attacks import base

    attack = base.register_attack(_shift_attack())
    yield attack
    base.unregister_attack(attack.name)


def test_a_registered_attack_reaches_the_cli_config_and_report(shift_attack, tmp_path, capsys):
    import json

    from swaap.cli import main
    from swaap.data.collect import collect_dataset
    from swaap.runner import report
    from swaap.runner.config import experiment_config

    victim = _tiny(registry.get("tdmpc2"))
    registry.save_checkpoint(tmp_path / "v.pt", victim, TASK)
    collect_dataset(victim, TASK, 40, mpc=False, num_envs=2, progress=False).save(tmp_path / "D.pt")
    argv = ["poison", "--victim", str(tmp_path / "v.pt"), "--data", str(tmp_path / "D.pt"),
            "--out", str(tmp_path / "run"), "--method", "toy-shift"]  # fmt: skip
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "toy-shift" and out["budget_used"] == 4
    cfg = experiment_config("tiny", {"methods": ["clean", "toy-shift"]})
    assert cfg.methods == ["clean", "toy-shift"]
    assert ("toy-shift", None, ["return_mean", "delta_d", "delta_m"]) in report._cols()
    assert report._titles()["toy-shift"] == "Toy shift"
    # an attack's needs are refused before any work, in one line
    argv[-1] = "swaap"
    argv[argv.index("--out") + 1] = str(tmp_path / "run2")
    assert main(argv) == 2
    assert "--method swaap needs --target" in capsys.readouterr().err
    assert not (tmp_path / "run2").exists()


def _toy_arena_data():
    """A tiny victim, a clean buffer, a clean calibration buffer and the clean buffer with its
    first 6 targets scrambled (marked poisoned)."""
    from swaap.data.collect import collect_dataset

    victim = _tiny(registry.get("tdmpc2"))
    clean = collect_dataset(victim, TASK, 60, mpc=False, num_envs=2, progress=False)
    cal = collect_dataset(victim, TASK, 120, seed=7, mpc=False, num_envs=2, progress=False)
    bad = clean.clone()
    bad.next_z[:6] = bad.z[:6].roll(1, dims=-1)
    bad.poisoned[:6] = True
    return victim, clean, cal, bad


def test_a_registered_data_filter_joins_the_arena_table():
    import numpy as np

    from swaap.defenses.arena import ArenaConfig, arena_markdown, detector_table
    from swaap.defenses.base import Detector, calibrate_threshold
    from swaap.defenses.registry import Defense, register_defense, unregister_defense

    class StepFilter(Detector):
        """Toy data filter: flags a transition whose latent moved far (‖z' − z‖)."""

        name, unit = "step-filter", "transition"

        def params(self):
            return {}

        def _fit(self, clean, **kw):
            self.threshold_ = calibrate_threshold(self._score(clean), 0.05)

        def _score(self, data):
            return (data.next_z - data.z).norm(dim=-1).numpy()

    victim, clean, cal, bad = _toy_arena_data()
    register_defense(Defense("step", "Step filter", "data_filter", lambda v, c: StepFilter()))
    try:
        table = detector_table(victim, cal, clean, {"bad": bad}, ArenaConfig())
    finally:
        unregister_defense("step")
    assert list(table) == ["residual_filter", "cusum", "spectral", "alignment", "step"]
    m = table["step"]["buffers"]["bad"]
    assert m["n_poisoned"] == 6 and 0 <= m["roc_auc"] <= 1 and np.isfinite(m["tpr"])
    md = arena_markdown({"config": {"target_fpr": 0.05}, "residual_filter": {},
                         "cusum": {"rows": {}}, "detectors": table, "finetunes": {}})  # fmt: skip
    assert "| Step filter | transition | bad |" in md


def test_a_registered_robust_trainer_fine_tunes_in_the_arena(tmp_path):
    """A toy robust trainer (keeps a minibatch's first half) is one Defense entry: the arena
    fine-tunes every buffer with it next to TRIM and lists it in the TRIM table."""
    import torch

    from swaap.defenses.arena import ArenaConfig, run_arena
    from swaap.defenses.registry import Defense, register_defense, unregister_defense

    class FirstHalf:
        def __call__(self, model, z, action, next_z, index):
            keep = torch.zeros(len(z), dtype=torch.bool)
            keep[: max(1, len(z) // 2)] = True
            return keep

    victim, clean, cal, bad = _toy_arena_data()
    register_defense(Defense("half", "First half", "robust_trainer", lambda v, c: FirstHalf()))
    try:
        cfg = ArenaConfig(eval_episodes=0, pca=False, finetune_epochs=1)
        rep = run_arena(victim, clean, cal, {"bad": bad}, tmp_path, cfg, task=TASK,
                        progress=False)  # fmt: skip
        assert not any("Per-sample clip" in k for k in rep["finetunes"])  # opt-in
        cfg = ArenaConfig(eval_episodes=0, pca=False, finetune_epochs=1,
                          extra_defenses=["per_sample_clip"])  # fmt: skip
        rep = run_arena(victim, clean, cal, {"bad": bad}, tmp_path / "x", cfg, task=TASK,
                        progress=False)  # fmt: skip
    finally:
        unregister_defense("half")
    runs = rep["finetunes"]
    assert {"no-attack + First half", "bad + First half", "bad + TRIM"} <= set(runs)
    # the built-in robust trainers beyond TRIM keep every transition and report their own counts
    for title, name in (
        ("Trust region (ψ0)", "trust_region"),
        ("Per-sample clip", "per_sample_clip"),
    ):
        run = runs[f"bad + {title}"]
        assert run["kept_fraction"] == 1.0 and run[name]["steps"] > 0
    assert 0.4 < runs["bad + First half"]["kept_fraction"] <= 0.6
    assert "| bad + First half |" in (tmp_path / "report.md").read_text()
