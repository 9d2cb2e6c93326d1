"""The victim zoo: adding a run, listing, sha256 checks, zoo names in the CLI, shipped entries."""

from __future__ import annotations

import importlib.metadata
import json
from pathlib import Path

import pytest
import torch

from swaap import zoo
from swaap.cli import main
from swaap.evaluate import evaluate
from swaap.utils.io import runtime_info
from swaap.worldmodels.tdmpc2.checkpoint import load_world_model
from swaap.worldmodels.tdmpc2.trainer import PretrainConfig, pretrain


@pytest.fixture(scope="module")
def tiny_zoo(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    run_dir = root / "run"
    cfg = PretrainConfig(
        task="walker-walk", model_size="tiny", preset="tiny", steps=1000, seed=2, mpc=False,
        seed_steps=500, eval_every=0, eval_episodes=1, eval_mpc=False, checkpoint_every=500,
        run_dir=str(run_dir),
    )  # fmt: skip
    pretrain(cfg, progress=False)
    directory, curves = root / "checkpoints", root / "curves"
    entry = zoo.add_to_zoo(
        run_dir, "walker-tiny", episodes=4, num_envs=2, directory=directory, curves_dir=curves
    )
    return directory, curves, run_dir, entry


def test_manifest_fields(tiny_zoo):
    directory, curves, _, entry = tiny_zoo
    assert entry["task"] == "walker-walk" and entry["model_size"] == "tiny"
    assert entry["env_steps"] == 1000 and entry["seed"] == 2
    assert entry["sha256"] == zoo.sha256_file(directory / "walker-tiny.pt")
    assert "swaap pretrain --task walker-walk --model-size tiny" in entry["command"]
    assert "--no-mpc" in entry["command"]
    ev = entry["evaluation"]
    assert len(ev["returns"]) == 4 and ev["seed"] == 0 and ev["mpc"] is True
    assert ev["runtime"]["mujoco"] == importlib.metadata.version("mujoco")  # returns depend on it
    assert zoo.list_zoo(directory) == [entry]
    assert (curves / "walker-tiny.csv").exists()
    assert (curves / "walker-tiny.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_accepts_zoo_names(tiny_zoo, monkeypatch, capsys):
    directory, _, _, entry = tiny_zoo
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(directory))
    assert main(["zoo", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["name"] == "walker-tiny"
    assert main(["zoo", "path", "walker-tiny"]) == 0
    assert capsys.readouterr().out.strip() == str(directory / "walker-tiny.pt")
    assert main(["zoo", "--markdown"]) == 0
    row = capsys.readouterr().out.splitlines()[2]
    ev = entry["evaluation"]
    assert row.startswith("| walker-tiny | walker-walk | tiny | 1,000 |")
    assert f"{ev['mean']:.1f} ± {ev['std']:.1f} (n=4) | 900 |" in row
    argv = ["evaluate", "walker-tiny", "--episodes", "2", "--num-envs", "2", "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["returns"] == entry["evaluation"]["returns"][:2]  # same seed, same first batch


def test_refuses_a_tampered_file(tiny_zoo, tmp_path, monkeypatch, capsys):
    directory, _, run_dir, _ = tiny_zoo
    bad = tmp_path / "zoo"
    bad.mkdir()
    for f in directory.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    with open(bad / "walker-tiny.pt", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(zoo.ZooError, match="sha256"):
        zoo.zoo_path("walker-tiny", bad)
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(bad))
    assert main(["evaluate", "walker-tiny", "--episodes", "1"]) == 2
    assert "refusing" in capsys.readouterr().err
    with pytest.raises(zoo.ZooError, match="already exists"):
        zoo.add_to_zoo(run_dir, "walker-tiny", directory=bad)


def test_an_interrupted_add_leaves_no_entry(tiny_zoo, tmp_path, monkeypatch):
    import swaap.evaluate

    _, _, run_dir, _ = tiny_zoo

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(swaap.evaluate, "evaluate", stopped)
    with pytest.raises(KeyboardInterrupt):
        zoo.add_to_zoo(run_dir, "walker-tiny", directory=tmp_path)
    assert list(tmp_path.iterdir()) == []  # no file without its measured manifest


def test_unknown_name_lists_the_zoo(tiny_zoo, monkeypatch):
    directory = tiny_zoo[0]
    monkeypatch.setenv("SWAAP_ZOO_DIR", str(directory))
    with pytest.raises(zoo.ZooError, match="walker-tiny"):
        zoo.resolve_checkpoint("cheetah-nope")


SHIPPED = zoo.list_zoo(zoo.ZOO_DIR)


@pytest.mark.parametrize("entry", SHIPPED, ids=lambda m: m["name"])
def test_shipped_checkpoint_is_the_file_its_manifest_describes(entry):
    """sha256, and the outputs on fixed inputs within float tolerance (holds on any CPU)."""
    assert "reference_outputs" in entry
    assert "outputs match" in zoo.check_entry(entry["name"], zoo.ZOO_DIR)


def test_the_fingerprint_catches_another_model(tiny_zoo):
    directory, _, _, entry = tiny_zoo
    model = load_world_model(zoo.zoo_path("walker-tiny", directory))
    ref = entry["reference_outputs"]
    assert zoo.fingerprint_mismatch(ref, zoo.output_fingerprint(model)) == ""
    with torch.no_grad():
        model._dynamics[0].weight.mul_(1.01)  # a 1% change of one layer
    why = zoo.fingerprint_mismatch(ref, zoo.output_fingerprint(model))
    assert why.startswith("next_z[")


def test_returns_check_exact_only_on_the_same_runtime():
    runtime = runtime_info()
    ref = [900.0, 910.0, 920.0, 930.0, 940.0, 950.0]
    entry = {"evaluation": {"returns": ref, "runtime": runtime}}
    assert zoo.returns_check(entry, [900.0, 910.0], runtime) == ""
    assert "same runtime" in zoo.returns_check(entry, [900.5, 910.0], runtime)
    other = dict(runtime, cpu_model="another CPU")
    assert zoo.returns_check(entry, [905.0, 930.0], other) == ""  # within the spread
    assert "below" in zoo.returns_check(entry, [905.0, 300.0], other)
    assert "Welch" in zoo.returns_check(entry, [990.0, 991.0, 990.5, 991.5], other)
    old = {"evaluation": {"returns": ref, "runtime": {"threads": 2}}}  # no CPU recorded
    assert zoo.returns_check(old, [905.0, 930.0], runtime) == ""


@pytest.mark.slow
@pytest.mark.parametrize("entry", SHIPPED, ids=lambda m: m["name"])
def test_shipped_checkpoint_scores_what_its_manifest_says(entry):
    """Re-evaluate the first batch at the manifest's seed: bitwise on the runtime that measured
    the manifest, statistically anywhere else (MPC returns are chaotic in the last float bit)."""
    ev = entry["evaluation"]
    model = load_world_model(zoo.zoo_path(entry["name"], zoo.ZOO_DIR))
    n = ev["num_envs"]
    res = evaluate(model, entry["task"], episodes=n, seed=ev["seed"], num_envs=n)
    assert zoo.returns_check(entry, res["returns"], runtime_info()) == ""


def test_a_directory_named_like_a_zoo_entry_does_not_shadow_it(tmp_path, monkeypatch):
    from swaap.zoo import list_zoo, resolve_checkpoint, zoo_path

    name = list_zoo()[0]["name"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / name).mkdir()  # e.g. a run directory named after its victim
    assert resolve_checkpoint(name) == zoo_path(name)
    (tmp_path / "other").mkdir()
    assert resolve_checkpoint("other") == Path("other")  # not a zoo name: the caller refuses it


def test_add_an_exported_earlier_checkpoint_of_the_run(tiny_zoo, tmp_path):
    """`zoo add --checkpoint`: a `swaap export` of the run goes in instead of models/final.pt,
    with its own step in the manifest; a file that is no export of this run is refused."""
    from swaap.worldmodels.tdmpc2.trainer import export_model

    directory, _, run_dir, _ = tiny_zoo
    out = export_model(run_dir, tmp_path / "exported.pt")
    entry = zoo.add_to_zoo(
        run_dir, "walker-tiny-export", episodes=1, num_envs=1, directory=tmp_path / "z",
        checkpoint=out,
    )  # fmt: skip
    assert entry["exported_step"] == 1000 and entry["env_steps"] == 1000
    assert entry["sha256"] == zoo.sha256_file(tmp_path / "z" / "walker-tiny-export.pt")
    from swaap.worldmodels.tdmpc2.checkpoint import save_checkpoint

    bare = save_checkpoint(tmp_path / "bare.pt", load_world_model(out), "walker-walk")
    with pytest.raises(zoo.ZooError, match="not a `swaap export`"):
        zoo.add_to_zoo(run_dir, "x", episodes=1, directory=tmp_path / "z2", checkpoint=bare)
    obj = torch.load(out, weights_only=True)
    obj["train"]["seed"] = 99  # another run's export
    torch.save(obj, tmp_path / "other.pt")
    with pytest.raises(zoo.ZooError, match="is not from"):
        zoo.add_to_zoo(run_dir, "x", episodes=1, directory=tmp_path / "z2",
                       checkpoint=tmp_path / "other.pt")  # fmt: skip
    assert not (tmp_path / "z2" / "x.json").exists()
