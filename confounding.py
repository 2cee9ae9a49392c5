"""Confounders, a known-answer environment and the evaluation protocol shared by every script.

This is the one module the algorithm scripts import (the scripts never import each other, as in CleanRL):

- ``ConfoundedAction``: a gymnasium wrapper that sends ``a~_t = a_t + u_t`` to the environment, for the confounder
  kinds in ``KINDS`` (``iid`` is the DoSAC paper's setting, section 5; see ``README.md`` for every kind's formula).
- ``ConfoundedLQEnv`` (registered as ``ConfoundedLQ-v0``): a linear-quadratic task with an AR(1) confounder inside
  whose deconfounded and confounded solutions are known in closed form (``lq_*`` functions).
- ``make``, ``check_args``, ``evaluate``, ``final_evaluation``, ``periodic_evaluation``, ``lq_report``,
  ``write_summary`` and ``Progress``: what a training script needs to build its envs, reject bad input, evaluate a
  policy clean, confounded and across noise scales, and write ``runs/{run_name}/summary.json``.

Example:
    >>> import gymnasium as gym
    >>> env = ConfoundedAction(gym.make("Pendulum-v1"), kind="iid", std=0.5, seed=0)
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(k for k in info if k in ("u", "executed_action"))
    ['executed_action', 'u']
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import random
import signal
import sys
import time
import zlib
from collections.abc import Callable

import gymnasium as gym
import numpy as np

__all__ = [
    "KINDS",
    "Confounder",
    "ConfoundedAction",
    "ConfoundedLQEnv",
    "UsageError",
    "make",
    "check_args",
    "confounder_from_args",
    "evaluate",
    "periodic_evaluation",
    "final_evaluation",
    "lq_stationary_cov",
    "lq_stationary_reward",
    "lq_return",
    "lq_slope",
    "lq_k_obs",
    "lq_lambda",
    "lq_gains",
    "lq_report",
    "executed_actions",
    "write_summary",
    "Progress",
    "Checkpointer",
    "EXIT_INTERRUPTED",
]

KINDS = ("none", "iid", "ar1", "episodic", "ma", "replace")
"""Confounder kinds: ``none`` clean; ``iid`` the paper's; ``ar1``, ``episodic`` and ``ma`` carry memory (a backdoor
path opens); ``replace`` is Tessler et al.'s action-robustness perturbation, a control, not a confounder."""

LQ_ID = "ConfoundedLQ-v0"


class UsageError(ValueError):
    """Bad input from the command line: reported as one line, never as a traceback."""


@dataclasses.dataclass(frozen=True)
class Confounder:
    """Parameters of an additive action confounder (see ``ConfoundedAction``)."""

    kind: str = "iid"
    mean: float = 0.0
    std: float = 1.0
    rho: float = 0.0
    clip: bool = True
    horizon: int = 0
    ma_average: bool = False
    shared: bool = False
    prob: float = 0.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"confounder kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not (self.std >= 0 and math.isfinite(self.std)):
            raise ValueError(f"confounder std must be a finite number >= 0, got {self.std}")
        if not math.isfinite(self.mean):
            raise ValueError(f"confounder mean must be finite, got {self.mean}")
        if not abs(self.rho) < 1:
            raise ValueError(f"confounder rho must satisfy |rho| < 1, got {self.rho}")
        if self.horizon < 0:
            raise ValueError(f"confounder horizon H must be >= 0, got {self.horizon}")
        if not 0 <= self.prob <= 1:
            raise ValueError(f"confounder prob (alpha) must lie in [0, 1], got {self.prob}")

    @property
    def marginal_std(self) -> float:
        """Standard deviation of each component of u_t in the stationary regime (``replace``: not additive, 0)."""
        if self.kind in ("none", "replace"):
            return 0.0
        if self.kind == "ma":
            # sum of H + 1 independent draws: std sqrt(H + 1); their average: std / sqrt(H + 1)
            n = self.horizon + 1
            return self.std / math.sqrt(n) if self.ma_average else self.std * math.sqrt(n)
        return self.std


class ConfoundedAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds a hidden confounder to the agent's action: the environment receives ``a~_t = a_t + u_t``.

    Kinds (``u_t`` per action dimension, ``mean`` mu, ``std`` sigma):

    - ``none``: u_t = 0.
    - ``iid``: u_t ~ N(mu, sigma^2), the DoSAC paper's setting (no backdoor path: method notes P2).
    - ``ar1``: u_t = mu + rho (u_{t-1} - mu) + sigma sqrt(1 - rho^2) eps_t, u_0 ~ N(mu, sigma^2) at reset: the same
      marginal as ``iid`` with lag-1 correlation rho.
    - ``episodic``: u_t = c, c ~ N(mu, sigma^2) drawn at each reset (a hidden actuator bias).
    - ``ma``: u_t = mu + e_t + e_{t-1} + ... + e_{t-H}, e ~ N(0, sigma^2) (Swamy et al. 2022), or their average with
      ``ma_average``; the history is drawn afresh at reset, so the process is stationary from the first step.
    - ``replace``: with probability ``prob`` the executed action is a uniform draw in the action box, else a_t
      (Tessler et al. 2019); ``u`` is reported as the difference.

    ``shared`` draws one scalar per step and broadcasts it to every action dimension (Swamy et al.'s setting).
    The sum is clipped to the action bounds unless ``clip=False``. ``info["u"]`` and ``info["executed_action"]``
    report what was added and what was sent. Randomness comes from the wrapper's own generator, seeded by ``seed``
    and reseeded by ``reset(seed=...)``, independent of the environment's.

    Example:
        >>> import gymnasium as gym
        >>> env = ConfoundedAction(gym.make("Pendulum-v1"), kind="ar1", std=0.3, rho=0.9, seed=1)
        >>> _ = env.reset(seed=1)
        >>> info = env.step(np.zeros(1, dtype=np.float32))[-1]
        >>> bool(np.all(np.abs(info["executed_action"]) <= 2.0))
        True
    """

    def __init__(
        self,
        env: gym.Env,
        kind: str = "iid",
        mean: float = 0.0,
        std: float = 1.0,
        rho: float = 0.0,
        clip: bool = True,
        seed: int | None = None,
        horizon: int = 0,
        ma_average: bool = False,
        shared: bool = False,
        prob: float = 0.0,
    ):
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"ConfoundedAction needs a Box action space, got {type(env.action_space).__name__}")
        gym.utils.RecordConstructorArgs.__init__(self, kind=kind, mean=mean, std=std, rho=rho, clip=clip, seed=seed,
                                                 horizon=horizon, ma_average=ma_average, shared=shared, prob=prob)
        gym.Wrapper.__init__(self, env)
        self.confounder = Confounder(kind, mean, std, rho, clip, horizon, ma_average, shared, prob)
        self._seed = seed
        self.rng = np.random.default_rng(seed)
        self.u = np.zeros(env.action_space.shape)
        self._history = np.zeros((horizon + 1, *env.action_space.shape))

    def _draw(self, scale: float) -> np.ndarray:
        c = self.confounder
        shape = (1,) * len(self.u.shape) if c.shared else self.u.shape
        return np.broadcast_to(self.rng.normal(0.0, scale, size=shape), self.u.shape).copy()

    def _restart(self):
        c = self.confounder
        if c.kind in ("iid", "ar1", "episodic"):
            self.u = c.mean + self._draw(c.std)
        elif c.kind == "ma":
            self._history = np.stack([self._draw(c.std) for _ in range(c.horizon + 1)])
        else:
            self.u = np.zeros(self.u.shape)

    def _advance(self, action: np.ndarray) -> np.ndarray:
        """Returns the executed action for this step and sets ``self.u`` to the noise added in it."""
        c = self.confounder
        low, high = self.action_space.low, self.action_space.high
        if c.kind == "iid":
            self.u = c.mean + self._draw(c.std)
        elif c.kind == "ar1":
            self.u = c.mean + c.rho * (self.u - c.mean) + self._draw(c.std * math.sqrt(1.0 - c.rho**2))
        elif c.kind == "ma":
            self._history = np.concatenate([self._draw(c.std)[None], self._history[:-1]])
            total = self._history.sum(0)
            self.u = c.mean + (total / (c.horizon + 1) if c.ma_average else total)
        elif c.kind == "replace":
            if self.rng.random() < c.prob:
                executed = self.rng.uniform(low, high)
                self.u = executed - action
                return executed
            self.u = np.zeros(self.u.shape)
            return np.asarray(action, dtype=np.float64)
        # "none" keeps u = 0; "episodic" keeps the bias drawn at reset
        executed = action + self.u
        return np.clip(executed, low, high) if c.clip else executed

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            # a generator of our own, never the env's: the same integer must not give correlated streams
            self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0xC0F,)))
        obs, info = self.env.reset(seed=seed, options=options)
        self._restart()
        return obs, info

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        executed = self._advance(action)
        obs, reward, terminated, truncated, info = self.env.step(executed.astype(self.action_space.dtype))
        info["u"] = self.u.copy()
        info["executed_action"] = executed.copy()
        return obs, reward, terminated, truncated, info


# --------------------------------------------------------------------------------------------------------------
# The known-answer environment (method notes, section 5)
# --------------------------------------------------------------------------------------------------------------


class ConfoundedLQEnv(gym.Env):
    """``s_{t+1} = s_t + beta (a_t + u_t) + sigma_w w_t``, ``r_t = -|s_{t+1}|^2``, u_t an AR(1) confounder hidden
    from the agent (only in ``info["u"]``), s_0 ~ N(0, I), 50 steps (the ``ConfoundedLQ-v0`` time limit).

    Under do(s) the best linear gain is ``k_do = 1 / beta`` (a = -k s) whatever rho; a learner that takes replay
    data as unconfounded drifts to ``k_obs = 1 / beta + c``, c the slope of u_t on s_t in its data (``lq_k_obs``).
    The nominal action is clipped to the box; the confounder is added unclipped so the closed forms stay exact.
    The env keeps s_t u_t and s_t^2 of its last ``moment_window`` steps, so the slope c of the data the current
    policy generates can be read off (``data_slope``), without the random warm-up of a long-finished past.

    Example:
        >>> import gymnasium as gym
        >>> env = gym.make("ConfoundedLQ-v0", rho=0.8, sigma=0.5)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.high.tolist()
        ((1,), [3.0])
    """

    metadata = {"render_modes": []}

    def __init__(self, beta: float = 1.0, sigma: float = 0.5, rho: float = 0.8, sigma_w: float = 0.0, dim: int = 1,
                 action_bound: float = 3.0, moment_window: int = 5000, render_mode: str | None = None):
        if not abs(rho) < 1:
            raise ValueError(f"ConfoundedLQ rho must satisfy |rho| < 1, got {rho}")
        if sigma < 0 or sigma_w < 0:
            raise ValueError(f"ConfoundedLQ sigma and sigma_w must be >= 0, got {sigma}, {sigma_w}")
        if beta == 0:
            raise ValueError("ConfoundedLQ beta must be non-zero")
        self.beta, self.sigma, self.rho, self.sigma_w = float(beta), float(sigma), float(rho), float(sigma_w)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.action_space = gym.spaces.Box(-action_bound, action_bound, (dim,), np.float32)
        self.render_mode = render_mode
        self.s = np.zeros(dim)
        self.u = np.zeros(dim)
        self._moments = np.zeros((moment_window, 2))  # ring of (s_t . u_t, s_t . s_t), the last moment_window steps
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = self.np_random.normal(size=self.s.shape)
        self.u = self.np_random.normal(0.0, self.sigma, size=self.s.shape)  # u_0 ~ N(0, sigma^2), stationary
        return self.s.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        u = self.u
        self._moments[self._steps % len(self._moments)] = (float(self.s @ u), float(self.s @ self.s))
        self._steps += 1
        self.s = self.s + self.beta * (a + u) + self.sigma_w * self.np_random.normal(size=self.s.shape)
        reward = -float(self.s @ self.s)
        eps = self.np_random.normal(size=u.shape)
        self.u = self.rho * u + self.sigma * math.sqrt(1.0 - self.rho**2) * eps
        return self.s.astype(np.float32), reward, False, False, {"u": u.copy(), "executed_action": a + u}

    @property
    def moments(self) -> np.ndarray:
        """(sum s_t u_t, sum s_t^2) over the last ``moment_window`` steps."""
        return self._moments.sum(0)

    @property
    def data_slope(self) -> float:
        """The least-squares slope c of u_t on s_t over the last ``moment_window`` steps (nan before any)."""
        su, ss = self.moments
        return su / ss if ss > 0 else float("nan")


gym.register(LQ_ID, entry_point=ConfoundedLQEnv, max_episode_steps=50)


def _lq_system(k, rho, beta, sigma, sigma_w, sigma_a):
    # z_t = (s_t, u_t); s_{t+1} = (1 - beta k) s_t + beta u_t + noise, u_{t+1} = rho u_t + sigma sqrt(1-rho^2) eps
    f = np.array([[1.0 - beta * k, beta], [0.0, rho]])
    q = np.diag([sigma_w**2 + (beta * sigma_a) ** 2, sigma**2 * (1.0 - rho**2)])
    return f, q


def lq_stationary_cov(k, rho, beta=1.0, sigma=0.5, sigma_w=0.0, sigma_a=0.0) -> np.ndarray:
    """Stationary covariance of (s_t, u_t) under a = -k s + sigma_a e (discrete Lyapunov equation P = F P F' + Q)."""
    f, q = _lq_system(k, rho, beta, sigma, sigma_w, sigma_a)
    if abs(1.0 - beta * k) >= 1.0:
        raise ValueError(f"gain k={k} does not stabilise the system (|1 - beta k| >= 1)")
    p = np.linalg.solve(np.eye(4) - np.kron(f, f), q.reshape(-1))
    return p.reshape(2, 2)


def lq_stationary_reward(k, rho, beta=1.0, sigma=0.5, sigma_w=0.0, sigma_a=0.0) -> float:
    """Expected per-step reward -E[s_{t+1}^2] of gain k in the stationary regime (method notes' table)."""
    return -float(lq_stationary_cov(k, rho, beta, sigma, sigma_w, sigma_a)[0, 0])


def lq_return(k, rho, beta=1.0, sigma=0.5, sigma_w=0.0, sigma_a=0.0, horizon=50) -> float:
    """Exact expected return of one ``ConfoundedLQ-v0`` episode (s_0 ~ N(0,1), u_0 ~ N(0, sigma^2)) under gain k."""
    f, q = _lq_system(k, rho, beta, sigma, sigma_w, sigma_a)
    p, total = np.diag([1.0, sigma**2]), 0.0
    for _ in range(horizon):
        p = f @ p @ f.T + q
        total -= p[0, 0]
    return float(total)


def lq_slope(k, rho, beta=1.0, sigma=0.5, sigma_w=0.0, sigma_a=0.0) -> float:
    """The slope c = Cov(u_t, s_t) / Var(s_t) of the confounder on the state in the data that gain k generates."""
    p = lq_stationary_cov(k, rho, beta, sigma, sigma_w, sigma_a)
    return float(p[0, 1] / p[0, 0])


def lq_k_obs(rho, beta=1.0, sigma=0.5, sigma_w=0.0, sigma_a=0.0, iters=200) -> float:
    """The confounded fixed point k = 1/beta + c(k) of a learner that fits Q on its own data (gamma = 0)."""
    k = 1.0 / beta
    for _ in range(iters):
        k = 1.0 / beta + lq_slope(k, rho, beta, sigma, sigma_w, sigma_a)
    return float(k)


def lq_lambda(k_hat, k_do, k_obs) -> float:
    """Confounding index (k_hat - k_do) / (k_obs - k_do): 0 deconfounded, 1 fully confounded (nan if k_obs = k_do)."""
    return float((k_hat - k_do) / (k_obs - k_do)) if abs(k_obs - k_do) > 1e-9 else float("nan")


# --------------------------------------------------------------------------------------------------------------
# Building envs and checking input
# --------------------------------------------------------------------------------------------------------------


def make(env_id: str, confounder: Confounder, seed: int | None = None, **kwargs) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` with the confounder applied: the wrapper, or on ConfoundedLQ-v0 its own AR(1)
    inside."""
    if env_id == LQ_ID:
        if confounder.kind not in ("none", "iid", "ar1") or confounder.mean != 0.0 or confounder.shared:
            raise ValueError(f"{LQ_ID} carries its own zero-mean AR(1) confounder: use --confounder none, iid or ar1 "
                             f"with mean 0 (got {confounder.kind}, mean {confounder.mean})")
        sigma = 0.0 if confounder.kind == "none" else confounder.std
        rho = confounder.rho if confounder.kind == "ar1" else 0.0
        return gym.make(env_id, sigma=sigma, rho=rho, **kwargs)
    env = gym.make(env_id, **kwargs)
    if confounder.kind == "none":
        return env
    fields = dataclasses.asdict(confounder)
    return ConfoundedAction(env, seed=seed, **fields)


def confounder_from_args(args, evaluation: bool = False) -> Confounder:
    """The training confounder from a script's ``--confounder-*`` flags, or with ``evaluation`` the one the
    confounded evaluation uses: each ``--eval-confounder-*`` flag where given, else the training value; when
    training is clean and no evaluation kind is given, the paper's ``iid`` (so ``--confounder none`` alone gives
    the appendix protocol: train clean, evaluate clean and confounded)."""
    train = Confounder(args.confounder, args.confounder_mean, args.confounder_std, args.confounder_rho,
                       args.confounder_clip, args.confounder_horizon, args.confounder_ma_average,
                       args.confounder_shared, args.confounder_prob)
    if not evaluation:
        return train
    kind = args.eval_confounder or ("iid" if train.kind == "none" else train.kind)
    pick = {f: getattr(args, f"eval_confounder_{f}") for f in ("mean", "std", "rho", "horizon", "prob")}
    return dataclasses.replace(train, kind=kind, **{f: v for f, v in pick.items() if v is not None})


def check_args(args, choices: dict | None = None, minimum: dict | None = None,
               require: list[tuple[bool, str]] = ()) -> None:
    """Validates a script's parsed ``Args`` (the shared flags, plus a script's own ``choices`` {field: allowed
    values}, ``minimum`` {field: least value} and ``require`` [(condition, message if it fails)]); on bad input
    prints one line to stderr and exits with status 2."""
    try:
        for ok, message in require:
            if not ok:
                raise UsageError(message)
        for name, allowed in (choices or {}).items():
            if getattr(args, name) not in allowed:
                raise UsageError(f"--{name.replace('_', '-')} must be one of {', '.join(allowed)}, "
                                 f"got {getattr(args, name)!r}")
        for name, least in (minimum or {}).items():
            if getattr(args, name) < least:
                raise UsageError(f"--{name.replace('_', '-')} must be >= {least}, got {getattr(args, name)}")
        _check_args(args)
    except (UsageError, ValueError) as e:
        _fail(str(e))


def _fail(message):
    """One line on stderr and exit status 2: how every script reports bad input."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def _check_args(args) -> None:
    for name in ("total_timesteps", "num_envs", "eval_episodes"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if getattr(args, "critic_action", "nominal") not in ("nominal", "executed"):
        raise UsageError(f"--critic-action must be one of nominal, executed, got {args.critic_action!r}")
    if args.eval_frequency < 0:
        raise UsageError(f"--eval-frequency must be >= 0 (0 turns periodic evaluation off), got {args.eval_frequency}")
    if hasattr(args, "learning_starts") and args.learning_starts >= args.total_timesteps:
        raise UsageError(f"--learning-starts ({args.learning_starts}) must be smaller than --total-timesteps "
                         f"({args.total_timesteps}), or no gradient update ever runs")
    if any(s < 0 or not math.isfinite(s) for s in args.eval_confounder_stds):
        raise UsageError(f"--eval-confounder-stds must be finite and >= 0, got {list(args.eval_confounder_stds)}")
    if any(h < 0 for h in args.eval_confounder_horizons):
        raise UsageError(f"--eval-confounder-horizons must be >= 0, got {list(args.eval_confounder_horizons)}")
    if any(not 0 <= p <= 1 for p in args.eval_confounder_probs):
        raise UsageError(f"--eval-confounder-probs must lie in [0, 1], got {list(args.eval_confounder_probs)}")
    if args.env_id == LQ_ID and (args.eval_confounder_horizons or args.eval_confounder_probs):
        raise UsageError(f"{LQ_ID} carries its own AR(1) confounder: sweep it with --eval-confounder-stds only")
    try:  # gym.make, not gym.spec: it imports the module of an id written "my_package:MyEnv-v0"
        env = gym.make(args.env_id)
    except (gym.error.Error, ImportError) as e:
        raise UsageError(f"--env-id {args.env_id!r} is not a gymnasium environment that gym.make can build "
                         f"({type(e).__name__}: {e})") from None
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box):
        raise UsageError(f"--env-id {args.env_id} has a {type(space).__name__} action space; "
                         "these scripts need a continuous (Box) one")
    for evaluation in (False, True):
        try:
            make(args.env_id, confounder_from_args(args, evaluation), seed=0).close()
        except ValueError as e:
            raise UsageError(f"{'--eval-confounder' if evaluation else '--confounder'}: {e}") from None


# --------------------------------------------------------------------------------------------------------------
# Evaluation and outputs
# --------------------------------------------------------------------------------------------------------------

Policy = Callable[[np.ndarray], np.ndarray]
"""A deterministic policy: a batch of observations (1, obs_dim) -> a batch of actions (1, act_dim)."""
Critic = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A learned action value: observations (N, obs_dim) and actions (N, act_dim) -> values (N,) (the min of twin
critics where a script has two)."""


def executed_actions(actions: np.ndarray, infos: dict) -> np.ndarray:
    """The actions the vector env really executed in this step: ``info["executed_action"]`` (``ConfoundedAction``,
    ``ConfoundedLQ-v0``) where an env reports one, read from ``infos["final_info"]`` for an env that ended and was
    reset in this step (SAME_STEP autoreset), and the nominal action elsewhere (no confounder: they are equal).

    Example:
        >>> infos = {"executed_action": np.array([[0.5], [0.0]]), "_executed_action": np.array([True, False]),
        ...          "final_info": {"executed_action": np.array([[0.0], [-0.25]]),
        ...                         "_executed_action": np.array([False, True])}}
        >>> executed_actions(np.array([[0.1], [0.2]]), infos).tolist()
        [[0.5], [-0.25]]
    """
    out = np.array(actions, dtype=np.float32, copy=True)
    for source in (infos, infos.get("final_info", {})):
        if "executed_action" in source:
            mask = np.asarray(source["_executed_action"], dtype=bool)
            out[mask] = source["executed_action"][mask]
    return out

EVAL_SEED_OFFSET = 10_000  # evaluation episodes use seeds disjoint from training's, the same for every method


def evaluate(policy: Policy, env_id: str, confounder: Confounder, episodes: int, seed: int) -> dict:
    """Runs ``episodes`` episodes of ``policy`` on ``env_id`` under ``confounder`` and returns their raw returns.

    Episode i is reset with seed ``seed + EVAL_SEED_OFFSET + i`` (the confounder too), so clean and confounded
    evaluations of one run start from the same states. The policy's action is clipped to the env's action box
    before the confounder is added. The policy sees raw observations (a PPO policy normalises
    them with its frozen training statistics) and the returns are the environment's own rewards.
    """
    env = gym.wrappers.RecordEpisodeStatistics(make(env_id, confounder))
    low, high = env.action_space.low, env.action_space.high
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        while True:
            # clipped here for every policy: MuJoCo clamps the control but charges its control cost on what it got
            obs, _, terminated, truncated, info = env.step(np.clip(policy(obs[None])[0], low, high))
            if terminated or truncated:
                returns.append(float(info["episode"]["r"]))
                lengths.append(int(info["episode"]["l"]))
                break
    env.close()
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "returns": returns, "lengths": lengths}


def periodic_evaluation(policy: Policy, args, writer, global_step: int, history: list,
                        critic: Critic | None = None, envs=None) -> None:
    """Evaluates clean and confounded, logs ``eval/episodic_return_clean`` and ``eval/episodic_return_confounded``
    (the paper's Fig. 3, middle and bottom rows) and appends both means to ``history``. On ConfoundedLQ-v0 it also
    logs the actor's and the critic's gains and lambda (``lq/k_hat``, ``lq/k_critic``, ``lq/lambda``: see
    ``lq_gains``), so that their convergence shows in TensorBoard and in the summary's ``periodic`` list."""
    point = {"step": int(global_step)}
    for name, confounder in (("clean", Confounder("none")), ("confounded", confounder_from_args(args, True))):
        result = evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed)
        writer.add_scalar(f"eval/episodic_return_{name}", result["mean"], global_step)
        point[name] = result["mean"]
    if args.env_id == LQ_ID and envs is not None:
        gains = lq_gains(policy, critic, envs)
        for key in ("k_hat", "k_critic", "lambda", "lambda_critic"):
            if gains.get(key) is not None and math.isfinite(gains[key]):
                writer.add_scalar(f"lq/{key}", gains[key], global_step)
        point |= gains
    history.append(point)


def _describe(confounder: Confounder) -> dict:
    return dataclasses.asdict(confounder) | {"marginal_std": confounder.marginal_std}


def final_evaluation(policy: Policy, args) -> dict:
    """The evaluation protocol at the end of a run: ``clean``, ``confounded`` (the evaluation confounder) and the
    sensitivity sweeps: ``sweep`` (the evaluation confounder at each of ``--eval-confounder-stds``; the paper's
    Fig. 4), ``sweep_horizon`` (kind ma at each of ``--eval-confounder-horizons``) and ``sweep_prob`` (kind replace
    at each of ``--eval-confounder-probs``). Each entry names its value as ``confounder_{std,horizon,prob}``."""
    confounder = confounder_from_args(args, evaluation=True)
    out = {
        "clean": evaluate(policy, args.env_id, Confounder("none"), args.eval_episodes, args.seed),
        "confounded": evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed),
        "confounder": _describe(confounder),
        "train_confounder": _describe(confounder_from_args(args)),
    }
    sweeps = (("sweep", "std", confounder.kind, args.eval_confounder_stds),
              ("sweep_horizon", "horizon", "ma", args.eval_confounder_horizons),
              ("sweep_prob", "prob", "replace", args.eval_confounder_probs))
    for key, field, kind, values in sweeps:
        out[key] = []
        for value in values:
            swept = dataclasses.replace(confounder, kind=kind, **{field: value})
            result = evaluate(policy, args.env_id, swept, args.eval_episodes, args.seed)
            out[key].append({f"confounder_{field}": value, "marginal_std": swept.marginal_std, **result})
    return out


LQ_STATE_GRID = np.linspace(-1.0, 1.0, 21, dtype=np.float32)  # states s at which the gains are read off
LQ_ACTION_GRID = 1201  # actions per state at which the critic's argmax is searched (a step of 0.005 in +-3)


def lq_gains(policy: Policy, critic: Critic | None, envs) -> dict:
    """The gains of a run on ConfoundedLQ-v0 (1-D): ``k_hat``, minus the slope of the deterministic action over the
    states ``LQ_STATE_GRID``; ``k_critic``, minus the slope of argmax_a Q(s, a) over the same states (the greedy
    policy of the critic, searched on ``LQ_ACTION_GRID`` actions of the box; None without a critic);
    ``k_do = 1 / beta``; ``k_obs = 1 / beta + c``, c the slope of u_t on s_t in the training envs' recent data
    (their last ``moment_window`` steps, pooled); and lambda for each gain (``lq_lambda``).

    k_critic beside k_hat says where a bias sits: a critic with k_critic near k_obs carries the confounding, and an
    actor that maximises it inherits it, whatever else it conditions on (method notes, section 8)."""
    lq = envs.envs[0].unwrapped
    grid = LQ_STATE_GRID[:, None]
    k_hat = -float(np.polyfit(grid[:, 0], policy(grid)[:, 0], 1)[0])
    moments = np.sum([e.unwrapped.moments for e in envs.envs], axis=0)
    c = float(moments[0] / moments[1]) if moments[1] > 0 else float("nan")
    k_do, k_obs = 1.0 / lq.beta, 1.0 / lq.beta + c
    out = {"k_hat": k_hat, "k_do": k_do, "k_obs": k_obs, "data_slope": c, "lambda": lq_lambda(k_hat, k_do, k_obs),
           "k_critic": None, "lambda_critic": None}
    if critic is not None:
        actions = np.linspace(lq.action_space.low[0], lq.action_space.high[0], LQ_ACTION_GRID, dtype=np.float32)
        obs = np.repeat(grid, len(actions), 0)  # (states x actions, 1), state-major
        values = np.asarray(critic(obs, np.tile(actions, len(grid))[:, None])).reshape(len(grid), len(actions))
        k_critic = -float(np.polyfit(grid[:, 0], actions[values.argmax(1)], 1)[0])
        out |= {"k_critic": k_critic, "lambda_critic": lq_lambda(k_critic, k_do, k_obs)}
    return out


def lq_report(policy: Policy, args, envs, critic: Critic | None = None) -> dict:
    """For a run on ConfoundedLQ-v0: the gains and lambdas of ``lq_gains`` (actor and critic), and the evaluation
    returns clean, at rho and at -rho next to their closed-form values for gain k_hat."""
    lq = envs.envs[0].unwrapped
    beta, sigma, rho = lq.beta, lq.sigma, lq.rho
    out = lq_gains(policy, critic, envs) | {"beta": beta, "sigma": sigma, "rho": rho, "eval": {}}
    k_hat = out["k_hat"]
    cases = {"clean": Confounder("none"), "rho": Confounder("ar1", std=sigma, rho=rho),
             "minus_rho": Confounder("ar1", std=sigma, rho=-rho)}
    for name, confounder in cases.items():
        result = evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed)
        try:
            closed = lq_return(k_hat, confounder.rho, beta, confounder.std if confounder.kind != "none" else 0.0,
                               lq.sigma_w)
        except ValueError:
            closed = float("nan")
        out["eval"][name] = {"mean": result["mean"], "std": result["std"], "closed_form": closed}
    return out


def _versions() -> dict:
    import torch  # the scripts import it anyway; kept local so the module works without it for env-only use

    out = {"python": platform.python_version(), "numpy": np.__version__, "gymnasium": gym.__version__,
           "torch": torch.__version__}
    try:
        import mujoco

        out["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def write_summary(run_dir: str, args, **fields) -> str:
    """Writes ``run_dir/summary.json`` atomically (temporary file, then rename): the arguments, the library
    versions and every field given (wall time, steps/s, training returns, ``eval``...). Returns its path."""
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, "summary.json")
    data = {"args": dataclasses.asdict(args), "versions": _versions(), **fields}
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(_jsonable(data), f, indent=2, allow_nan=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


class Progress:
    """A one-line progress display on stderr (steps, steps/s, last return, time left), only on a terminal."""

    def __init__(self, total: int, enabled: bool | None = None, interval: float = 1.0):
        self.total, self.interval = total, interval
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.start = self.last = time.time()

    def update(self, step: int, last_return: float | None = None) -> None:
        now = time.time()
        if not self.enabled or now - self.last < self.interval:
            return
        self.last = now
        sps = step / max(now - self.start, 1e-9)
        left = (self.total - step) / max(sps, 1e-9)
        ret = "" if last_return is None else f"  return {last_return:.1f}"
        print(f"\r{step}/{self.total} steps  {sps:.0f} steps/s{ret}  {left / 60:.1f} min left ", end="",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


# --------------------------------------------------------------------------------------------------------------
# Checkpoints: a long run survives interruption
# --------------------------------------------------------------------------------------------------------------

EXIT_INTERRUPTED = 75
"""Exit status after SIGTERM / SIGINT once the checkpoint is written (EX_TEMPFAIL: try again; the SLURM template
requeues on it, and a rerun of the same command resumes)."""

CHECKPOINT_FORMAT = 1
# flags that may differ between the run that wrote a checkpoint and the one that resumes it
RESUMABLE_FLAGS = {"run_name", "progress", "track", "wandb_project_name", "wandb_entity", "checkpoint_frequency",
                   "resume", "capture_video", "save_model", "total_timesteps", "torch_threads", "compile",
                   "eval_confounder_stds", "eval_confounder_horizons", "eval_confounder_probs"}


def _alive(pid: int) -> bool:
    """Whether a process with this id exists (signal 0 checks without sending anything)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _crc32(path, chunk=1 << 24):
    crc = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            crc = zlib.crc32(block, crc)
    return crc


def _rng_states(envs) -> dict:
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "action_spaces": [e.action_space.np_random.bit_generator.state for e in envs.envs]}


def _set_rng_states(envs, state) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    for e, s in zip(envs.envs, state["action_spaces"]):
        e.action_space.np_random.bit_generator.state = s


def _layers(env):
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


def _env_state(env) -> dict:
    """What it takes to continue one env where it was: the wrappers' counters, the confounder's generator and memory,
    the simulator's state (MuJoCo's full integration state, ConfoundedLQ's, classic control's) and its generator."""
    layers = []
    for layer in _layers(env):
        st = {}
        for name in ("_elapsed_steps", "episode_returns", "episode_lengths", "episode_count", "_has_reset", "u",
                     "_history", "s", "_moments", "_steps", "state", "last_u", "_seed"):
            if name in vars(layer) and not callable(vars(layer)[name]):
                st[name] = vars(layer)[name]
        if isinstance(layer, ConfoundedAction):
            st["rng"] = layer.rng.bit_generator.state
        if layer is env.unwrapped:
            st["np_random"] = layer.np_random.bit_generator.state
            if hasattr(layer, "model") and hasattr(layer, "data"):  # MuJoCo
                import mujoco

                spec = mujoco.mjtState.mjSTATE_INTEGRATION
                st["mujoco"] = np.empty(mujoco.mj_stateSize(layer.model, spec))
                mujoco.mj_getState(layer.model, layer.data, st["mujoco"], spec)
        layers.append(st)
    return {"types": [type(x).__name__ for x in _layers(env)], "layers": layers}


def _set_env_state(env, state) -> bool:
    """Restores _env_state; returns False (and leaves the freshly reset env) where the env kind is not restorable."""
    if [type(x).__name__ for x in _layers(env)] != state["types"]:
        return False
    base = env.unwrapped
    restorable = isinstance(base, ConfoundedLQEnv) or "mujoco" in state["layers"][-1] or "state" in state["layers"][-1]
    if not restorable:
        return False
    for layer, st in zip(_layers(env), state["layers"]):
        for name, value in st.items():
            if name == "rng":
                layer.rng.bit_generator.state = value
            elif name == "np_random":
                layer.np_random.bit_generator.state = value
            elif name == "mujoco":
                import mujoco

                mujoco.mj_setState(layer.model, layer.data, value, mujoco.mjtState.mjSTATE_INTEGRATION)
                mujoco.mj_forward(layer.model, layer.data)
            else:
                setattr(layer, name, value.copy() if isinstance(value, np.ndarray) else value)
    return True


class Checkpointer:
    """Atomic checkpoints of a run in ``runs/{run_name}/``, resuming, and SIGTERM / SIGINT handling.

    ``save`` writes ``checkpoint.pt`` through a temporary file and a rename, with a ``checkpoint.pt.sum`` beside it
    (size and CRC-32); the one before stays as ``checkpoint.prev.pt`` until the new one is complete. ``load`` checks
    the format, the script and the flags (a checkpoint of other flags is refused with one line), verifies the sum,
    and falls back to the previous checkpoint when the latest is damaged. ``capture`` / ``restore`` cover every
    object with a state_dict (networks, optimizers, replay buffer, PPO's normalisation statistics), tensors, the RNG
    states (python, numpy, torch, the action spaces'), the envs' state and the loop's own variables.
    """

    def __init__(self, run_dir: str, args, script: str):
        self.run_dir, self.args, self.script = run_dir, args, os.path.basename(script)
        self.path = os.path.join(run_dir, "checkpoint.pt")
        self.stop_requested, self.seconds, self.bytes, self.count = False, 0.0, 0, 0
        self.envs_restored = None
        self.next_step = args.checkpoint_frequency or None
        self.remove_orphans()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)

    def remove_orphans(self) -> list[str]:
        """Deletes the temporary files (``checkpoint.pt.tmp<pid>``, ``checkpoint.pt.sum.tmp<pid>``,
        ``summary.json.tmp<pid>``) of processes that no longer exist: a run killed mid-write leaves them. Returns
        what it removed."""
        removed = []
        if not os.path.isdir(self.run_dir):
            return removed
        for name in os.listdir(self.run_dir):
            stem, sep, pid = name.rpartition(".tmp")
            if not sep or not pid.isdigit() or stem not in ("checkpoint.pt", "checkpoint.pt.sum", "summary.json"):
                continue
            if int(pid) != os.getpid() and not _alive(int(pid)):
                os.remove(os.path.join(self.run_dir, name))
                removed.append(name)
        return removed

    def _on_signal(self, signum, frame):
        if self.stop_requested:  # a second signal: stop now
            raise KeyboardInterrupt
        self.stop_requested = True
        print(f"\n{signal.Signals(signum).name}: checkpointing at the end of this step, then exiting "
              f"({EXIT_INTERRUPTED})", file=sys.stderr, flush=True)

    def _flags(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self.args).items() if k not in RESUMABLE_FLAGS}

    def due(self, global_step: int) -> bool:
        """Whether to write a checkpoint now: the frequency was reached, or a signal asked for one."""
        if self.stop_requested:
            return True
        if self.next_step is not None and global_step >= self.next_step:
            while self.next_step <= global_step:
                self.next_step += self.args.checkpoint_frequency
            return True
        return False

    def save(self, state: dict, global_step: int) -> None:
        import torch

        start = time.time()
        os.makedirs(self.run_dir, exist_ok=True)
        meta = {"format": CHECKPOINT_FORMAT, "script": self.script, "flags": self._flags(), "global_step": global_step}
        tmp = f"{self.path}.tmp{os.getpid()}"
        with open(tmp, "wb") as f:
            torch.save({"meta": meta, "state": state}, f)
            f.flush()
            os.fsync(f.fileno())
        summary = {"size": os.path.getsize(tmp), "crc32": _crc32(tmp), "global_step": global_step}
        if os.path.exists(f"{self.path}.sum"):  # complete (its .sum is written last): keep it as the previous one
            os.replace(self.path, self.path.replace(".pt", ".prev.pt"))
            os.replace(f"{self.path}.sum", self.path.replace(".pt", ".prev.pt") + ".sum")
        os.replace(tmp, self.path)
        with open(f"{self.path}.sum.tmp{os.getpid()}", "w") as f:
            json.dump(summary, f)
        os.replace(f"{self.path}.sum.tmp{os.getpid()}", f"{self.path}.sum")
        self.seconds += time.time() - start
        self.bytes, self.count = summary["size"], self.count + 1

    def _valid(self, path) -> str | None:
        """None if path and its .sum agree, else what is wrong."""
        try:
            with open(f"{path}.sum") as f:
                summary = json.load(f)
        except (OSError, ValueError):
            return "no readable .sum beside it"
        if os.path.getsize(path) != summary["size"]:
            return f"size {os.path.getsize(path)} bytes, {summary['size']} expected (truncated?)"
        if _crc32(path) != summary["crc32"]:
            return "CRC-32 mismatch (corrupted)"
        return None

    def load(self) -> dict | None:
        """The state to resume from, or None to start fresh (no checkpoint, or --no-resume); exits with one line on
        a checkpoint of other flags or when no valid checkpoint is left."""
        import torch

        candidates = [p for p in (self.path, self.path.replace(".pt", ".prev.pt")) if os.path.exists(p)]
        if not self.args.resume or not candidates:
            if candidates:
                print(f"--no-resume: starting over; removing the checkpoints in {self.run_dir}", file=sys.stderr)
                self.remove()
            return None
        for path in candidates:
            problem = self._valid(path)
            if problem:
                print(f"warning: {path} is not usable: {problem}; trying the previous one", file=sys.stderr)
                continue
            data = torch.load(path, weights_only=False, mmap=True)  # mmap: a large buffer is not read in twice
            meta = data["meta"]
            if meta["format"] != CHECKPOINT_FORMAT or meta["script"] != self.script:
                _fail(f"{path} was written by {meta['script']} (format {meta['format']}), not by {self.script} "
                      f"(format {CHECKPOINT_FORMAT}); use another --run-name or --no-resume")
            ours = self._flags()
            changed = sorted(k for k in set(ours) | set(meta["flags"]) if ours.get(k) != meta["flags"].get(k))
            if changed:
                k = changed[0]
                _fail(f"{path} was written with other flags (--{k.replace('_', '-')} {meta['flags'].get(k)!r}, "
                      f"not {ours.get(k)!r}{f' and {len(changed) - 1} more' if len(changed) > 1 else ''}); "
                      "use the same flags, another --run-name, or --no-resume")
            print(f"resuming from {path} at step {meta['global_step']}", file=sys.stderr)
            return data["state"]
        _fail(f"no valid checkpoint left in {self.run_dir}; rerun with --no-resume to start clean")

    @staticmethod
    def capture(objects: dict, envs, **loop) -> dict:
        """A checkpoint's state: state_dict (or value) of every object, the RNGs, the envs, the loop variables."""
        import torch

        state = {"objects": {}, "rng": _rng_states(envs), "envs": [_env_state(e) for e in envs.envs], "loop": loop}
        for name, obj in objects.items():
            state["objects"][name] = obj.detach().clone() if isinstance(obj, torch.Tensor) else obj.state_dict()
        return state

    def restore(self, objects: dict, envs, state: dict) -> dict:
        """Loads a captured state into objects and envs (after envs.reset); returns the loop variables. Envs that
        cannot be restored exactly (Box2D, say) keep their fresh episode; ``envs_restored`` says which."""
        import torch

        for name, obj in objects.items():
            if isinstance(obj, torch.Tensor):
                with torch.no_grad():
                    obj.copy_(state["objects"][name])
            else:
                obj.load_state_dict(state["objects"][name])
        self.envs_restored = [_set_env_state(e, s) for e, s in zip(envs.envs, state["envs"])]
        _set_rng_states(envs, state["rng"])
        if not all(self.envs_restored):
            print("note: this env's state cannot be restored; its episode in progress restarts", file=sys.stderr)
        return state["loop"]

    def remove(self) -> None:
        """Deletes the checkpoints once the run is complete (its summary.json written): they can be large."""
        for p in (self.path, self.path.replace(".pt", ".prev.pt")):
            for f in (p, f"{p}.sum"):
                if os.path.exists(f):
                    os.remove(f)

    def report(self) -> dict:
        return {"count": self.count, "seconds": self.seconds, "bytes": self.bytes,
                "envs_restored": self.envs_restored}
