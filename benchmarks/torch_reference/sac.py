"""SAC v1 and v2 in PyTorch, written from the equations of the SAC papers.

It follows the structure of the classic PyTorch SAC (separate modules for each critic, one
Adam per network) with two bugs of that code fixed:

- the reparameterization noise is drawn per element, not one scalar shared by the batch;
- log pi(a|s) is summed over the action dimensions, and the tanh correction uses the exact
  form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).

Every `update` takes its Gaussian noise as an optional argument, so a test can feed both
implementations the same numbers.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Normal

_ACTIVATIONS = {"relu": F.relu, "tanh": torch.tanh, "elu": F.elu}


def _last_layer(in_features: int, out_features: int, init_w: float) -> nn.Linear:
    layer = nn.Linear(in_features, out_features)
    nn.init.uniform_(layer.weight, -init_w, init_w)
    nn.init.uniform_(layer.bias, -init_w, init_w)
    return layer


class _Torso(nn.Module):
    def __init__(self, in_features: int, hidden_sizes: Sequence[int], activation: str):
        super().__init__()
        sizes = [in_features, *hidden_sizes]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.act = _ACTIVATIONS[activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = self.act(layer(x))
        return x


class ValueNetwork(nn.Module):
    def __init__(self, obs_dim: int, hidden_sizes=(256, 256), activation="relu", init_w=3e-3):
        super().__init__()
        self.torso = _Torso(obs_dim, hidden_sizes, activation)
        self.out = _last_layer(hidden_sizes[-1], 1, init_w)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.out(self.torso(obs)).squeeze(-1)


class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes=(256, 256), activation="relu", init_w=3e-3):
        super().__init__()
        self.torso = _Torso(obs_dim + act_dim, hidden_sizes, activation)
        self.out = _last_layer(hidden_sizes[-1], 1, init_w)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.out(self.torso(torch.cat([obs, action], dim=-1))).squeeze(-1)


class PolicyNetwork(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes=(256, 256),
        activation="relu",
        init_w=3e-3,
        log_std_min=-20.0,
        log_std_max=2.0,
    ):
        super().__init__()
        self.torso = _Torso(obs_dim, hidden_sizes, activation)
        self.mean_linear = _last_layer(hidden_sizes[-1], act_dim, init_w)
        self.log_std_linear = _last_layer(hidden_sizes[-1], act_dim, init_w)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor):
        h = self.torso(obs)
        log_std = torch.clamp(self.log_std_linear(h), self.log_std_min, self.log_std_max)
        return self.mean_linear(h), log_std

    def sample(self, obs: torch.Tensor, eps: torch.Tensor | None = None):
        """Reparameterized a = tanh(mean + std * eps), eps ~ N(0, I) per element, and log pi(a|s)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        if eps is None:
            eps = torch.randn_like(mean)
        u = mean + std * eps
        log_jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        log_prob = (Normal(mean, std).log_prob(u) - log_jacobian).sum(-1)
        return torch.tanh(u), log_prob

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


def _tensors(batch, device, dtype):
    return [torch.as_tensor(x, dtype=dtype, device=device) for x in batch]


@torch.no_grad()
def _polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    for t, o in zip(target.parameters(), online.parameters()):
        t.mul_(1.0 - tau).add_(tau * o)


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


class SACv1:
    """SAC v1: V, twin Q, target V, fixed temperature alpha, reward scale."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes=(256, 256),
        activation="relu",
        policy_lr=3e-4,
        q_lr=3e-4,
        v_lr=3e-4,
        gamma=0.99,
        tau=0.005,
        alpha=1.0,
        reward_scale=1.0,
        device="cpu",
        dtype=torch.float32,
    ):
        self.gamma, self.tau, self.alpha, self.reward_scale = gamma, tau, alpha, reward_scale
        self.device, self.dtype = torch.device(device), dtype
        mk = dict(hidden_sizes=hidden_sizes, activation=activation)
        self.policy = PolicyNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q1 = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q2 = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.v = ValueNetwork(obs_dim, **mk).to(self.device, dtype)
        self.v_target = ValueNetwork(obs_dim, **mk).to(self.device, dtype)
        self.v_target.load_state_dict(self.v.state_dict())
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=policy_lr)
        self.q1_opt = torch.optim.Adam(self.q1.parameters(), lr=q_lr)
        self.q2_opt = torch.optim.Adam(self.q2.parameters(), lr=q_lr)
        self.v_opt = torch.optim.Adam(self.v.parameters(), lr=v_lr)

    def update(self, batch, eps: torch.Tensor | None = None, metrics: bool = True) -> dict[str, float] | None:
        """One update in the order: Q step; V and policy with the updated Q and one shared
        sample a~; Polyak on the target V. `batch` = (obs, action, reward, next_obs, terminated).
        With `metrics=False` nothing is copied to the host (no device synchronisation)."""
        obs, action, reward, next_obs, terminated = _tensors(batch, self.device, self.dtype)
        if eps is not None:
            eps = torch.as_tensor(eps, dtype=self.dtype, device=self.device)

        with torch.no_grad():
            target_q = self.reward_scale * reward + self.gamma * (1.0 - terminated) * self.v_target(next_obs)
        q1_loss = 0.5 * (self.q1(obs, action) - target_q).pow(2).mean()
        q2_loss = 0.5 * (self.q2(obs, action) - target_q).pow(2).mean()
        _step(self.q1_opt, q1_loss)
        _step(self.q2_opt, q2_loss)

        new_action, log_prob = self.policy.sample(obs, eps)
        q_new = torch.min(self.q1(obs, new_action), self.q2(obs, new_action))
        v_target_value = (q_new - self.alpha * log_prob).detach()
        v_loss = 0.5 * (self.v(obs) - v_target_value).pow(2).mean()
        policy_loss = (self.alpha * log_prob - q_new).mean()
        _step(self.v_opt, v_loss)
        _step(self.policy_opt, policy_loss)

        _polyak(self.v_target, self.v, self.tau)
        if not metrics:
            return None
        return {
            "q_loss": float(q1_loss.detach() + q2_loss.detach()),
            "v_loss": float(v_loss.detach()),
            "policy_loss": float(policy_loss.detach()),
            "log_prob": float(log_prob.detach().mean()),
        }


class SACv2:
    """SAC v2: twin Q with target Q, no V, learned (or fixed) temperature."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes=(256, 256),
        activation="relu",
        policy_lr=3e-4,
        q_lr=3e-4,
        alpha_lr=3e-4,
        gamma=0.99,
        tau=0.005,
        alpha=1.0,
        learn_alpha=True,
        target_entropy=None,
        reward_scale=1.0,
        device="cpu",
        dtype=torch.float32,
    ):
        self.gamma, self.tau, self.reward_scale, self.learn_alpha = gamma, tau, reward_scale, learn_alpha
        self.target_entropy = -float(act_dim) if target_entropy is None else target_entropy
        self.device, self.dtype = torch.device(device), dtype
        mk = dict(hidden_sizes=hidden_sizes, activation=activation)
        self.policy = PolicyNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q1 = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q2 = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q1_target = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q2_target = SoftQNetwork(obs_dim, act_dim, **mk).to(self.device, dtype)
        self.q1_target.load_state_dict(self.q1.state_dict())
        self.q2_target.load_state_dict(self.q2.state_dict())
        self.log_alpha = torch.tensor(math.log(alpha), device=self.device, dtype=dtype, requires_grad=True)
        self.policy_opt = torch.optim.Adam(self.policy.parameters(), lr=policy_lr)
        self.q1_opt = torch.optim.Adam(self.q1.parameters(), lr=q_lr)
        self.q2_opt = torch.optim.Adam(self.q2.parameters(), lr=q_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=alpha_lr)

    def update(self, batch, eps_next: torch.Tensor | None = None, eps: torch.Tensor | None = None,
               metrics: bool = True):
        """One update: Q step against the target Q (a' ~ pi(.|s') from `eps_next`), policy step
        with the updated Q (a~ from `eps`), temperature step, Polyak on the target Q.
        With `metrics=False` nothing is copied to the host (no device synchronisation)."""
        obs, action, reward, next_obs, terminated = _tensors(batch, self.device, self.dtype)
        as_t = lambda e: None if e is None else torch.as_tensor(e, dtype=self.dtype, device=self.device)  # noqa: E731
        eps_next, eps = as_t(eps_next), as_t(eps)
        alpha = self.log_alpha.detach().exp()

        with torch.no_grad():
            next_action, next_log_prob = self.policy.sample(next_obs, eps_next)
            q_next = torch.min(self.q1_target(next_obs, next_action), self.q2_target(next_obs, next_action))
            target_q = self.reward_scale * reward + self.gamma * (1.0 - terminated) * (q_next - alpha * next_log_prob)
        q1_loss = 0.5 * (self.q1(obs, action) - target_q).pow(2).mean()
        q2_loss = 0.5 * (self.q2(obs, action) - target_q).pow(2).mean()
        _step(self.q1_opt, q1_loss)
        _step(self.q2_opt, q2_loss)

        new_action, log_prob = self.policy.sample(obs, eps)
        q_new = torch.min(self.q1(obs, new_action), self.q2(obs, new_action))
        policy_loss = (alpha * log_prob - q_new).mean()
        _step(self.policy_opt, policy_loss)

        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        if self.learn_alpha:
            _step(self.alpha_opt, alpha_loss)

        _polyak(self.q1_target, self.q1, self.tau)
        _polyak(self.q2_target, self.q2, self.tau)
        if not metrics:
            return None
        return {
            "q_loss": float(q1_loss.detach() + q2_loss.detach()),
            "policy_loss": float(policy_loss.detach()),
            "alpha_loss": float(alpha_loss.detach()),
            "log_prob": float(log_prob.detach().mean()),
        }
