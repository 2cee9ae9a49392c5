"""The agent's own exploration draws as instruments: an estimate of the executed action when the actuator is hidden.

Under an action confounder a~_t = a_t + u_t with u_t hidden, a critic fit on the nominal a_t learns the confounded
E[u_t | s_t] as part of the dynamics (docs/dosac.md, "Where the bias lives"); fit on the executed a~_t it is exact (the
``--critic-action executed`` oracle). This module estimates a~_t without seeing it, for ``--critic-action iv``.

The draws d_t behind the agent's actions (SAC's N(0, 1) reparameterisation sample; the uniform action itself while
acting at random) are exogenous: d_t, d_{t-1}, ... are independent of u_t, yet they move a_t and, through the
dynamics, s_t. So they are instruments for (s_t, a_t) in s_{t+1} = F(s_t, a_t) + B u_t, for any exogenous
confounder, with memory or without (lagged states are not: under AR(1) or an episodic bias they correlate with u_t).

``ExecutedActionIV`` fits the linear model s' = theta' (s, a, 1) by two-stage least squares with instruments
z_t = (d_t, d_{t-1}, ..., d_{t-L}, 1) (draws before an episode's start are 0), from moments accumulated online
(Z'Z, Z'X, Z'Y: no transitions are stored), and estimates the executed action as a + B^+ (s' - theta' (s, a, 1)),
B the fitted action block, clipped to the action box. Assumptions: additive noise on the action; u exogenous;
dynamics linear in (s, a) (exact on ConfoundedLQ-v0; on MuJoCo the model's misfit enters the estimate); L act_dim
>= obs_dim for the order condition, and the lags must move the state (weak instruments give noisy fits).
References: the two-stage least squares of Angrist & Pischke (2009, ch. 4); Swamy et al. (2022) for lagged
instruments in imitation.

Example:
    >>> import numpy as np
    >>> iv = ExecutedActionIV(obs_dim=1, act_dim=1, num_envs=1, lags=1, low=[-3.0], high=[3.0])
    >>> iv.lags, iv.fitted
    (1, False)
"""
import math

import numpy as np
import torch

__all__ = ["ExecutedActionIV", "default_lags"]


def default_lags(obs_dim: int, act_dim: int) -> int:
    """ceil(obs_dim / act_dim) + 1 lags: one more than the order condition L act_dim >= obs_dim needs."""
    return math.ceil(obs_dim / act_dim) + 1


class ExecutedActionIV:
    """Two-stage least squares of s' on (s, a, 1) with the exploration draws as instruments, and the executed-action
    estimate it implies. ``observe`` each vector step, ``fit`` now and then, ``executed`` on replay batches."""

    def __init__(self, obs_dim, act_dim, num_envs, lags=0, low=None, high=None, device="cpu"):
        """low, high: the box the executed action stays within (None: unbounded); device: where the replay batches
        are (the fit is placed there once per refit)."""
        self.obs_dim, self.act_dim, self.device = obs_dim, act_dim, device
        self.lags = lags or default_lags(obs_dim, act_dim)
        self.low = torch.as_tensor(np.asarray(low, dtype=np.float32), device=device) if low is not None else None
        self.high = torch.as_tensor(np.asarray(high, dtype=np.float32), device=device) if high is not None else None
        self.history = np.zeros((num_envs, self.lags + 1, act_dim))  # d_t, d_{t-1}, ..., d_{t-L} of each env
        nz, nx = (self.lags + 1) * act_dim + 1, obs_dim + act_dim + 1
        self.zz, self.zx, self.zy = np.zeros((nz, nz)), np.zeros((nz, nx)), np.zeros((nz, obs_dim))
        self.count = 0
        self.theta = None  # (nx, obs_dim): s' = (s, a, 1) @ theta
        self.b_pinv = None  # (obs_dim, act_dim): u = (s' - (s, a, 1) @ theta) @ b_pinv

    @property
    def fitted(self) -> bool:
        return self.theta is not None

    def observe(self, obs, actions, next_obs, draws, dones):
        """Adds one vector step: each env's (s, a, s') and this step's draws d_t; dones (terminated or truncated)
        clear an env's draws, so that the next episode's instruments start at zero."""
        self.history = np.roll(self.history, 1, axis=1)
        self.history[:, 0] = draws
        n = len(obs)
        z = np.concatenate([self.history.reshape(n, -1), np.ones((n, 1))], 1)
        x = np.concatenate([np.asarray(obs, np.float64).reshape(n, -1), np.asarray(actions, np.float64).reshape(n, -1),
                            np.ones((n, 1))], 1)
        self.zz += z.T @ z
        self.zx += z.T @ x
        self.zy += z.T @ np.asarray(next_obs, np.float64).reshape(n, -1)
        self.count += n
        self.history[np.asarray(dones, dtype=bool)] = 0.0

    def fit(self) -> bool:
        """Two-stage least squares from the moments: first stage Pi = (Z'Z)^-1 Z'X, then theta = (Pi' Z'Z Pi)^-1
        Pi' Z'Y (the regression of Y on the fitted X = Z Pi). False, and no fit, until there are more rows than
        instruments."""
        if self.count <= self.zz.shape[0]:
            return False
        pi = np.linalg.lstsq(self.zz, self.zx, rcond=None)[0]
        theta = np.linalg.lstsq(pi.T @ self.zz @ pi, pi.T @ self.zy, rcond=None)[0]
        b = theta[self.obs_dim: self.obs_dim + self.act_dim].T  # (obs_dim, act_dim): ds' / da
        self.theta = torch.as_tensor(theta, dtype=torch.float32, device=self.device)
        self.b_pinv = torch.as_tensor(np.linalg.pinv(b).T, dtype=torch.float32, device=self.device)
        return True

    @property
    def action_matrix(self) -> np.ndarray | None:
        """The fitted B = ds'/da (obs_dim, act_dim), None before the first fit."""
        return None if self.theta is None else self.theta[self.obs_dim: self.obs_dim + self.act_dim].T.cpu().numpy()

    @property
    def state_matrix(self) -> np.ndarray | None:
        """The fitted ds'/ds (obs_dim, obs_dim), None before the first fit."""
        return None if self.theta is None else self.theta[: self.obs_dim].T.cpu().numpy()

    def executed(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """The executed-action estimate a + B^+ (s' - theta' (s, a, 1)) of a batch, clipped to the action box; the
        nominal actions themselves before the first fit."""
        if self.theta is None:
            return actions
        x = torch.cat([obs, actions, torch.ones_like(actions[:, :1])], 1)
        estimate = actions + (next_obs - x @ self.theta) @ self.b_pinv
        if self.low is not None:
            estimate = torch.clamp(estimate, self.low, self.high)
        return estimate

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("history", "zz", "zx", "zy", "count", "theta", "b_pinv")}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v)
