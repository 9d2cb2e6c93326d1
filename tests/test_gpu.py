"""CUDA checks (marker `gpu`, excluded by default): `pytest -m gpu` on a machine with a GPU."""

from __future__ import annotations

import pytest
import torch

import helpers
from swaap.worldmodels.tdmpc2.agent import TDMPC2Agent
from swaap.worldmodels.tdmpc2.config import make_config

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]


def test_model_outputs_match_cpu():
    model = helpers.tiny_model(24, 6).eval()
    obs, a = torch.randn(8, 24), torch.rand(8, 6) * 2 - 1
    gpu = helpers.tiny_model(24, 6).eval().cuda()
    with torch.no_grad():
        z = model.encode(obs)
        zg = gpu.encode(obs.cuda())
        torch.testing.assert_close(zg.cpu(), z, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(
            gpu.next(zg, a.cuda()).cpu(), model.next(z, a), rtol=1e-4, atol=1e-5
        )
        torch.testing.assert_close(
            gpu.reward(zg, a.cuda()).cpu(), model.reward(z, a), rtol=1e-4, atol=1e-4
        )


@pytest.mark.parametrize("bf16", [False, True])
def test_plan_and_update_on_cuda(bf16):
    cfg = make_config(24, 6, preset="tiny", plan_bf16=bf16)
    agent = TDMPC2Agent(cfg, device="cuda")
    a = agent.act(torch.randn(3, 24), t0=True, eval_mode=True)
    assert a.device.type == "cuda" and a.shape == (3, 6) and a.abs().max() <= 1
    H, B = cfg.horizon, cfg.batch_size
    batch = (
        torch.randn(H + 1, B, 24, device="cuda"),
        torch.rand(H, B, 6, device="cuda") * 2 - 1,
        torch.rand(H, B, 1, device="cuda"),
    )
    losses = agent.update(*batch)
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values())


def test_tiny_experiment_runs_on_cuda(tmp_path):
    from swaap.runner.config import experiment_config
    from swaap.runner.pipeline import run_experiment

    cfg = experiment_config("tiny", {"defenses": False})
    rows = run_experiment(cfg, tmp_path, progress=False, log=lambda m: None, device="cuda")
    assert {r["runtime"]["device"] for r in rows} == {"cuda"}
    assert all(r["return_mean"] is not None and r["delta_m"] > 0 for r in rows)
