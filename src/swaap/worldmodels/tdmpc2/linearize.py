"""Jacobian products of a TD-MPC2 MLP at fixed parameters and fixed inputs, from cached
activations.

Stage 2 needs, at the victim's ψ0 and on the same poisoned inputs at every step, both
Jᵀu (parameter gradient of <u, P_ψ(x)>) and J v (the change of P_ψ(x) along a parameter
direction v). Everything the chain rule needs — each layer's input, LayerNorm's normalised
value and 1/σ, Mish' and the SimNorm output — is fixed, so it is computed once; a product then
costs a few GEMMs per layer, without autograd or forward-mode tracing. Supports the sequences
:func:`swaap.worldmodels.tdmpc2.layers.mlp` builds (NormedLinear with Mish or SimNorm, and a
plain final Linear); :func:`supports` says whether a module qualifies.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2.layers import Mish, NormedLinear, SimNorm


def supports(net: nn.Module) -> bool:
    if not isinstance(net, nn.Sequential) or len(net) == 0:
        return False
    for layer in net:
        if isinstance(layer, NormedLinear):
            if layer.dropout is not None or not isinstance(layer.act, Mish | SimNorm):
                return False
        elif type(layer) is not nn.Linear:
            return False
    return True


def _mish_prime(u: torch.Tensor) -> torch.Tensor:
    tsp = torch.tanh(F.softplus(u))
    return tsp + u * torch.sigmoid(u) * (1 - tsp * tsp)


class LinearizedMLP:
    """``jvp(v)`` and ``vjp(u)`` of ``net`` at its current parameters and the input ``x``.

    Parameter directions are dicts keyed like ``net.named_parameters()`` (with ``prefix``)."""

    def __init__(self, net: nn.Sequential, x: torch.Tensor, prefix: str = ""):
        if not supports(net):
            raise TypeError("LinearizedMLP supports Sequential(NormedLinear..., Linear) only")
        self.prefix = prefix
        self.layers = []
        h = x.detach()
        with torch.no_grad():
            for i, layer in enumerate(net):
                rec = {"x": h, "W": layer.weight.detach(), "name": f"{prefix}{i}."}
                pre = F.linear(h, layer.weight, layer.bias)
                if isinstance(layer, NormedLinear):
                    ln = layer.ln
                    mu = pre.mean(-1, keepdim=True)
                    var = pre.var(-1, unbiased=False, keepdim=True)
                    inv = torch.rsqrt(var + ln.eps)
                    nhat = (pre - mu) * inv
                    u = nhat * ln.weight + ln.bias
                    rec.update(nhat=nhat, inv=inv, gamma=ln.weight.detach())
                    if isinstance(layer.act, SimNorm):
                        g = layer.act.dim
                        s = torch.softmax(u.view(*u.shape[:-1], -1, g), -1).view(u.shape)
                        rec.update(kind="simnorm", s=s, g=g)
                        h = s
                    else:
                        rec.update(kind="mish", dact=_mish_prime(u))
                        h = F.mish(u)
                else:
                    rec.update(kind="linear")
                    h = pre
                self.layers.append(rec)
        self.output = h

    # ----------------------------------------------------------------- helpers
    @staticmethod
    def _ln_jvp(rec, hdot, gdot, bdot):
        nhat, inv, gamma = rec["nhat"], rec["inv"], rec["gamma"]
        c = hdot - hdot.mean(-1, keepdim=True)
        ndot = (c - nhat * (c * nhat).mean(-1, keepdim=True)) * inv
        return ndot * gamma + nhat * gdot + bdot

    @staticmethod
    def _ln_vjp(rec, ubar):
        nhat, inv, gamma = rec["nhat"], rec["inv"], rec["gamma"]
        gbar = (ubar * nhat).sum(0)
        bbar = ubar.sum(0)
        nbar = ubar * gamma
        hbar = nbar - nbar.mean(-1, keepdim=True) - nhat * (nbar * nhat).mean(-1, keepdim=True)
        return hbar * inv, gbar, bbar

    @staticmethod
    def _simnorm_jvp(rec, udot):
        s, g = rec["s"], rec["g"]
        sv = (s * udot).view(*s.shape[:-1], -1, g)
        return (sv - s.view_as(sv) * sv.sum(-1, keepdim=True)).view(s.shape)

    # ----------------------------------------------------------------- products
    def jvp(self, v: dict[str, torch.Tensor]) -> torch.Tensor:
        """J v: d P(x) along the parameter direction v."""
        xdot = None
        for rec in self.layers:
            n = rec["name"]
            hdot = F.linear(rec["x"], v[n + "weight"], v[n + "bias"])
            if xdot is not None:
                hdot = hdot + xdot @ rec["W"].t()
            if rec["kind"] == "linear":
                xdot = hdot
                continue
            udot = self._ln_jvp(rec, hdot, v[n + "ln.weight"], v[n + "ln.bias"])
            xdot = self._simnorm_jvp(rec, udot) if rec["kind"] == "simnorm" else rec["dact"] * udot
        return xdot

    def vjp(self, u: torch.Tensor) -> dict[str, torch.Tensor]:
        """Jᵀu: the parameter gradient of <u, P(x)> (summed over the batch)."""
        out: dict[str, torch.Tensor] = {}
        xbar = u
        for rec in reversed(self.layers):
            n = rec["name"]
            if rec["kind"] == "linear":
                hbar = xbar
            else:
                if rec["kind"] == "simnorm":
                    ubar = self._simnorm_jvp(rec, xbar)  # the softmax Jacobian is symmetric
                else:
                    ubar = rec["dact"] * xbar
                hbar, gbar, bbar = self._ln_vjp(rec, ubar)
                out[n + "ln.weight"], out[n + "ln.bias"] = gbar, bbar
            out[n + "weight"] = hbar.t() @ rec["x"]
            out[n + "bias"] = hbar.sum(0)
            xbar = hbar @ rec["W"]
        return out
