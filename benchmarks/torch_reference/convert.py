"""Weights between jaxsac's Flax params and the PyTorch reference, in both directions.

Flax Dense kernels are [in, out], torch Linear weights [out, in]; the Q ensemble's stacked
leading axis holds critic i of the torch list `qs`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from benchmarks.torch_reference.sac import PolicyNetwork, SoftQNetwork, ValueNetwork


def _np(x) -> np.ndarray:
    return np.asarray(x)


@torch.no_grad()
def _load_linear(layer: nn.Linear, kernel, bias) -> None:
    layer.weight.copy_(torch.from_numpy(_np(kernel).T.copy()).to(layer.weight.dtype))
    layer.bias.copy_(torch.from_numpy(_np(bias).copy()).to(layer.bias.dtype))


def _dump_linear(layer: nn.Linear) -> dict:
    return {
        "kernel": layer.weight.detach().cpu().numpy().T.copy(),
        "bias": layer.bias.detach().cpu().numpy().copy(),
    }


def _torso_to_torch(torso_params: dict, torso, index=None) -> None:
    pick = (lambda x: x) if index is None else (lambda x: _np(x)[index])
    for i, layer in enumerate(torso.hidden):
        p = torso_params[f"hidden_{i}"]
        _load_linear(layer, pick(p["kernel"]), pick(p["bias"]))


def _torso_from_torch(torso) -> dict:
    return {f"hidden_{i}": _dump_linear(layer) for i, layer in enumerate(torso.hidden)}


def policy_to_torch(params: dict, policy: PolicyNetwork) -> PolicyNetwork:
    p = params["params"]
    _torso_to_torch(p["torso"], policy.torso)
    _load_linear(policy.mean_linear, p["mean"]["kernel"], p["mean"]["bias"])
    _load_linear(policy.log_std_linear, p["log_std"]["kernel"], p["log_std"]["bias"])
    return policy


def policy_from_torch(policy: PolicyNetwork) -> dict:
    return {
        "params": {
            "torso": _torso_from_torch(policy.torso),
            "mean": _dump_linear(policy.mean_linear),
            "log_std": _dump_linear(policy.log_std_linear),
        }
    }


def value_to_torch(params: dict, v: ValueNetwork) -> ValueNetwork:
    p = params["params"]
    _torso_to_torch(p["torso"], v.torso)
    _load_linear(v.out, p["out"]["kernel"], p["out"]["bias"])
    return v


def value_from_torch(v: ValueNetwork) -> dict:
    return {"params": {"torso": _torso_from_torch(v.torso), "out": _dump_linear(v.out)}}


def q_ensemble_to_torch(params: dict, qs: Sequence[SoftQNetwork]) -> Sequence[SoftQNetwork]:
    p = params["params"]["critics"]
    for i, q in enumerate(qs):
        _torso_to_torch(p["torso"], q.torso, index=i)
        _load_linear(q.out, _np(p["out"]["kernel"])[i], _np(p["out"]["bias"])[i])
    return qs


def q_ensemble_from_torch(qs: Sequence[SoftQNetwork]) -> dict:
    members = [{"torso": _torso_from_torch(q.torso), "out": _dump_linear(q.out)} for q in qs]
    stacked = _stack(members)
    return {"params": {"critics": stacked}}


def _stack(trees: list):
    if isinstance(trees[0], dict):
        return {k: _stack([t[k] for t in trees]) for k in trees[0]}
    return np.stack(trees)


def sac_to_torch(state, agent) -> None:
    """Copy a jaxsac SAC agent state's networks (and targets) into a reference SACv1/SACv2 agent."""
    policy_to_torch(state.policy_params, agent.policy)
    q_ensemble_to_torch(state.q_params, [agent.q1, agent.q2])
    if hasattr(agent, "v"):
        value_to_torch(state.v_params, agent.v)
        value_to_torch(state.target_v_params, agent.v_target)
    else:
        q_ensemble_to_torch(state.target_q_params, [agent.q1_target, agent.q2_target])
        with torch.no_grad():
            agent.log_alpha.copy_(torch.tensor(float(np.asarray(state.log_alpha)), dtype=torch.float64))


def sac_from_torch(agent) -> dict:
    """The reference agent's weights as jaxsac param trees (keys as the agent state's fields)."""
    out = {
        "policy_params": policy_from_torch(agent.policy),
        "q_params": q_ensemble_from_torch([agent.q1, agent.q2]),
    }
    if hasattr(agent, "v"):
        out["v_params"] = value_from_torch(agent.v)
        out["target_v_params"] = value_from_torch(agent.v_target)
    else:
        out["target_q_params"] = q_ensemble_from_torch([agent.q1_target, agent.q2_target])
        out["log_alpha"] = agent.log_alpha.detach().cpu().numpy().copy()
    return out
