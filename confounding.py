"""Confounders and a known-answer environment: the science every script shares.

- ``ConfoundedAction``: a gymnasium wrapper that sends ``a~_t = a_t + u_t`` to the environment, for the confounder
  kinds in ``KINDS`` (``iid`` is the DoSAC paper's setting, section 5; see ``docs/confounders.md`` for every kind's formula).
- ``ConfoundedLQEnv`` (registered as ``ConfoundedLQ-v0``): a linear-quadratic task with an AR(1) confounder inside
  whose deconfounded and confounded solutions are known in closed form (``lq_*`` functions).
- ``History``: the agent's own last H transitions (observation, NOMINAL action, a has-past mask) appended to its
  observation, outside the confounder (``--history H``): what a memoryless agent lacks to infer a u with memory.
- ``make`` builds an env with its confounder (and history); ``executed_actions`` reads what a vector env really
  executed.

Running an experiment (the shared flags, evaluation, summaries, progress) is in ``experiment.py``, and resuming one
in ``checkpoints.py``; the scripts import these three modules and never each other (CleanRL's rule).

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
import math

import gymnasium as gym
import numpy as np

__all__ = [
    "CTRL_COSTS",
    "KINDS",
    "LQ_ID",
    "Confounder",
    "ConfoundedAction",
    "ConfoundedLQEnv",
    "History",
    "make",
    "mean_noise_cost",
    "executed_actions",
    "executed_bounds",
    "lq_stationary_cov",
    "lq_stationary_reward",
    "lq_return",
    "lq_slope",
    "lq_k_obs",
    "lq_lambda",
]

KINDS = ("none", "iid", "ar1", "episodic", "ma", "replace")
MARKOV_KINDS = ("iid", "ar1", "episodic")  # the kinds whose next u depends on this step's u alone (next_draws)
"""Confounder kinds: ``none`` clean; ``iid`` the paper's; ``ar1``, ``episodic`` and ``ma`` carry memory (a backdoor
path opens); ``replace`` is Tessler et al.'s action-robustness perturbation, a control, not a confounder."""

# per ctrl_cost: (the control cost moved from the executed action to the nominal one, the sign with which the
# noise's mean cost is added to each step's reward)
_CTRL_COST_TERMS = {"executed": (False, 0), "nominal": (True, 0), "mean": (False, 1), "expected": (True, -1)}
CTRL_COSTS = tuple(_CTRL_COST_TERMS)
"""Which action the env's control cost is charged on: ``executed`` (the env's own reward, on a + u), ``nominal``
(on a: the noise's own control cost refunded), ``mean`` (on a + u, with the noise's mean cost refunded as a
constant a step, so the reward stays a function of the executed action), or ``expected`` (on a, plus the noise's
mean cost as a constant a step: the env's cost on average, without the randomness u adds to it): training-only
devices to tell what the noise costs from what it confounds (docs/confounders.md)."""

LQ_ID = "ConfoundedLQ-v0"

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
    ctrl_cost: str = "executed"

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
        if self.ctrl_cost not in CTRL_COSTS:
            raise ValueError(f"confounder ctrl_cost must be one of {', '.join(CTRL_COSTS)}, got {self.ctrl_cost!r}")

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

    def marginal_draws(self, n: int, shape: tuple, normal):
        """n draws of u (each of ``shape``) from its stationary marginal, N(mean, marginal_std^2) a component, one
        scalar for every component if ``shared`` (then of shape (n, 1), which broadcasts), from ``normal(size)``, a
        standard normal source: numpy's ``rng.standard_normal`` or torch's ``randn``.

        Example:
            >>> normal = np.random.default_rng(0).standard_normal
            >>> Confounder("iid", mean=1.0, std=0.0).marginal_draws(2, (3,), normal).tolist()
            [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
            >>> Confounder("iid", shared=True).marginal_draws(2, (3,), normal).shape
            (2, 1)
        """
        return self.mean + self.marginal_std * normal((n, 1) if self.shared else (n, *shape))

    def next_draws(self, u, normal):
        """Draws of the next step's noise given each row of u, this step's (n rows), as ``ConfoundedAction`` draws
        it, from ``normal(size)`` as in ``marginal_draws``: ``iid``, a fresh draw from the marginal; ``ar1``, mu +
        rho (u - mu) + sigma sqrt(1 - rho^2) eps; ``episodic``, u itself (the bias holds for the episode, and an
        episode cut by its time limit would have gone on with it). Other kinds are not Markov in u alone.

        Example:
            >>> normal = np.random.default_rng(0).standard_normal
            >>> Confounder("ar1", mean=1.0, std=0.0, rho=0.5).next_draws(np.array([[3.0, -1.0]]), normal).tolist()
            [[2.0, 0.0]]
            >>> Confounder("episodic").next_draws(np.array([[0.3]]), normal).tolist()
            [[0.3]]
        """
        if self.kind == "iid":
            return self.marginal_draws(len(u), tuple(u.shape[1:]), normal)
        if self.kind == "ar1":
            eps = normal((len(u), 1) if self.shared else tuple(u.shape))
            return self.mean + self.rho * (u - self.mean) + self.std * math.sqrt(1.0 - self.rho**2) * eps
        if self.kind == "episodic":
            return u
        raise ValueError(f"the next noise given this one is drawn for {', '.join(MARKOV_KINDS)}, not {self.kind}")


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
    report what was added and what was sent. With ``ctrl_cost="nominal"`` the reward is the env's own with its
    control cost moved from the executed action to the nominal one, ``r + c(a~_t) - c(a_t)`` for the env's
    ``control_cost`` c (MuJoCo locomotion tasks have one): the noise no longer pays for itself. With
    ``ctrl_cost="mean"`` it is ``r + refund``, the constant ``refund`` the noise's mean cost with the zero action
    (``mean_noise_cost``): the same refund on average (exactly, unclipped, where c is quadratic: E c(a + u) - c(a)
    is then c's weight times E|u|^2 for every a), but a function of what an executed-action critic sees. With
    ``ctrl_cost="expected"`` it is the nominal one less ``refund``: the env's own cost on average (the same identity),
    with none of the randomness that u adds to the reward. Randomness comes
    from the wrapper's own generator, seeded by ``seed`` and reseeded by ``reset(seed=...)``, independent of the
    environment's.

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
        ctrl_cost: str = "executed",
    ):
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"ConfoundedAction needs a Box action space, got {type(env.action_space).__name__}")
        on_nominal, sign = _CTRL_COST_TERMS.get(ctrl_cost, (False, 0))  # an unknown value: Confounder names it
        if (on_nominal or sign) and not callable(getattr(env.unwrapped, "control_cost", None)):
            raise ValueError(f"ctrl_cost {ctrl_cost!r} needs an env with a control_cost(action) method (MuJoCo "
                             f"locomotion: Ant, HalfCheetah, Hopper, Walker2d, Humanoid, Swimmer); {env.unwrapped} has none")
        if sign and kind == "replace":
            raise ValueError(f"ctrl_cost {ctrl_cost!r} needs additive noise; replace is not (use nominal)")
        gym.utils.RecordConstructorArgs.__init__(self, kind=kind, mean=mean, std=std, rho=rho, clip=clip, seed=seed,
                                                 horizon=horizon, ma_average=ma_average, shared=shared, prob=prob,
                                                 ctrl_cost=ctrl_cost)
        gym.Wrapper.__init__(self, env)
        self.confounder = Confounder(kind, mean, std, rho, clip, horizon, ma_average, shared, prob, ctrl_cost)
        self.rng = np.random.default_rng(seed)
        self.u = np.zeros(env.action_space.shape)
        self._history = np.zeros((horizon + 1, *env.action_space.shape))
        self.refund = mean_noise_cost(env, self.confounder) if sign else 0.0
        self._on_nominal, self._constant = on_nominal, sign * self.refund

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
        sent = executed.astype(self.action_space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(sent)
        if self._on_nominal:
            cost = self.env.unwrapped.control_cost
            reward = reward + cost(sent) - cost(action)
        if self._constant:
            reward = reward + self._constant
        info["u"] = self.u.copy()
        info["executed_action"] = executed.copy()
        return obs, reward, terminated, truncated, info


def mean_noise_cost(env: gym.Env, confounder: Confounder, draws: int = 50_000) -> float:
    """E c(u): the env's control cost c of the noise alone (the zero action, clipped to the bounds as the wrapper
    clips), over ``draws`` draws of u from its stationary marginal, N(mean, marginal_std^2) a component (one scalar
    for every component if shared), from a fixed generator: the same figure for every run.

    Example (Ant-v4 charges 0.5 |a|^2; std 0.5 on 8 actuators, clipped at 1: 4 E min(u^2, 1) = 0.92):
        >>> round(mean_noise_cost(gym.make("Ant-v4"), Confounder("iid", std=0.5)), 2)
        0.92
    """
    space = env.action_space
    rng = np.random.default_rng(0)
    u = np.broadcast_to(confounder.marginal_draws(draws, space.shape, rng.standard_normal), (draws, *space.shape))
    if confounder.clip:
        u = np.clip(u, space.low, space.high)
    cost = env.unwrapped.control_cost
    return float(np.mean([cost(x) for x in u.astype(space.dtype)]))


HISTORY_PADS = ("zero", "reset")


class History(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Appends the agent's last ``length`` transitions to its observation:
    ``[o_t, (o_{t-1}, a_{t-1}, 1), ..., (o_{t-H}, a_{t-H}, 1)]``, a lag's block all zeros (its mask 0) before the
    episode has that much past. Each ``a_{t-k}`` is the action the agent passed to ``step``: placed OUTSIDE the
    confounder (``make`` does), that is the NOMINAL action, never the executed ``a + u`` (that would be the
    executed-action oracle). With noise-free dynamics the past transitions reveal the past u, so under a confounder
    with memory E[u_t | past] is a function of what the agent sees: the standard remedy for partial observability,
    as frame stacking (Mnih et al. 2015) and history-based adaptation (Kumar et al. 2021, RMA) do.

    The observation space grows from ``n`` to ``n + H (n + m + 1)`` (m the action size). The state, ``past`` and
    ``last_obs``, is what ``checkpoints.py`` saves.

    ``pad`` fills the blocks of a past not yet lived (their mask stays 0): ``"zero"``, zeros; ``"reset"``, the
    episode's first observation with a zero action, as if the agent had stood still there before the episode (the
    padding gymnasium's ``FrameStackObservation`` defaults to, repeating the reset observation). A network that
    reads a zero block as a past infers from it the u that took o = 0, a = 0 to o_0, though u_0 is drawn
    independently of o_0; a still past with a zero action implies none where the start is at rest (exactly on
    ConfoundedLQ-v0, where it implies u_{-1} = 0).

    Example:
        >>> env = History(gym.make("Pendulum-v1"), length=2)
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, obs[3:].tolist() == [0.0] * 10
        ((13,), True)
        >>> obs2 = env.step(np.array([0.5], dtype=np.float32))[0]
        >>> bool(np.allclose(obs2[3:8], [*obs[:3], 0.5, 1.0])), obs2[8:].tolist() == [0.0] * 5
        (True, True)
        >>> obs = History(gym.make("Pendulum-v1"), length=2, pad="reset").reset(seed=0)[0]
        >>> bool(np.allclose(obs[3:8], [*obs[:3], 0.0, 0.0]))
        True
    """

    def __init__(self, env: gym.Env, length: int = 1, pad: str = "zero"):
        obs_space, act_space = env.observation_space, env.action_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
            raise ValueError(f"--history needs a 1-D Box observation space, got {obs_space}")
        if not isinstance(act_space, gym.spaces.Box):
            raise ValueError(f"--history needs a Box action space, got {type(act_space).__name__}")
        if length < 1:
            raise ValueError(f"History length must be >= 1, got {length}")
        if pad not in HISTORY_PADS:
            raise ValueError(f"--history-pad must be one of {', '.join(HISTORY_PADS)}, got {pad!r}")
        gym.utils.RecordConstructorArgs.__init__(self, length=length, pad=pad)
        gym.Wrapper.__init__(self, env)
        self.length, self.pad = length, pad
        n, m = obs_space.shape[0], int(np.prod(act_space.shape))
        dtype = np.result_type(obs_space.dtype, np.float32)
        block_low = np.concatenate([obs_space.low, act_space.low.ravel(), [0.0]])
        block_high = np.concatenate([obs_space.high, act_space.high.ravel(), [1.0]])
        self.observation_space = gym.spaces.Box(np.concatenate([obs_space.low, np.tile(block_low, length)]).astype(dtype),
                                                np.concatenate([obs_space.high, np.tile(block_high, length)]).astype(dtype),
                                                dtype=dtype)
        self.past = np.zeros((length, n + m + 1), dtype=dtype)  # row k-1: (o_{t-k}, a_{t-k}, has it)
        self.last_obs = np.zeros(n, dtype=dtype)

    def _observation(self, obs) -> np.ndarray:
        self.last_obs = np.asarray(obs, dtype=self.past.dtype).copy()
        return np.concatenate([self.last_obs, self.past.ravel()])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.past[:] = 0.0
        if self.pad == "reset":  # a still past: o_0 with a zero action, its mask 0
            self.past[:, : len(self.last_obs)] = obs
        return self._observation(obs), info

    def step(self, action):
        row = np.concatenate([self.last_obs, np.asarray(action, dtype=self.past.dtype).ravel(),
                              np.ones(1, self.past.dtype)])  # a float64 1.0 would promote the past to float64
        self.past = np.concatenate([row[None], self.past[:-1]])
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observation(obs), reward, terminated, truncated, info


def state_dim(obs_dim: int, act_dim: int, history: int) -> int:
    """The size n of the state o_t that heads a ``History(length=history)`` observation of ``obs_dim`` columns
    (``obs_dim = n + history (n + act_dim + 1)``).

    Example:
        >>> state_dim(25, 2, 1), state_dim(11, 2, 0)
        (11, 11)
    """
    return (obs_dim - history * (act_dim + 1)) // (history + 1)


# --------------------------------------------------------------------------------------------------------------
# The known-answer environment (method notes, section 5)
# --------------------------------------------------------------------------------------------------------------


class ConfoundedLQEnv(gym.Env):
    """``s_{t+1} = s_t + beta (a_t + u_t) + sigma_w w_t``, ``r_t = -|s_{t+1}|^2``, u_t an AR(1) confounder hidden
    from the agent (only in ``info["u"]``), s_0 ~ N(0, I), 50 steps (the ``ConfoundedLQ-v0`` time limit). rho = 1
    is an episodic bias (u_0 ~ N(0, sigma^2) held all episode: ``--confounder episodic``), and the closed-form
    returns (``lq_return``) hold for it too; the stationary ones (``lq_k_obs``) need |rho| < 1.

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
        if not abs(rho) <= 1:
            raise ValueError(f"ConfoundedLQ rho must satisfy |rho| <= 1, got {rho}")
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
# Building envs, reading what they executed
# --------------------------------------------------------------------------------------------------------------


def make(env_id: str, confounder: Confounder, seed: int | None = None, history: int = 0, history_pad: str = "zero",
         **kwargs) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` with the confounder applied: the wrapper, or on ConfoundedLQ-v0 its own AR(1)
    inside; with ``history`` H > 0, ``History`` around it (outside the confounder: it records nominal actions),
    its empty past filled as ``history_pad`` says."""
    env = _make_confounded(env_id, confounder, seed, **kwargs)
    return History(env, history, history_pad) if history else env


def _make_confounded(env_id: str, confounder: Confounder, seed: int | None, **kwargs) -> gym.Env:
    if env_id == LQ_ID:
        if (confounder.kind not in ("none", "iid", "ar1", "episodic") or confounder.mean != 0.0 or confounder.shared
                or confounder.ctrl_cost != "executed"):
            raise ValueError(f"{LQ_ID} carries its own zero-mean AR(1) confounder: use --confounder none, iid, ar1 or "
                             f"episodic (rho 1) with mean 0 and its control cost where it is (got {confounder.kind}, mean "
                             f"{confounder.mean}, ctrl_cost {confounder.ctrl_cost})")
        sigma = 0.0 if confounder.kind == "none" else confounder.std
        rho = {"ar1": confounder.rho, "episodic": 1.0}.get(confounder.kind, 0.0)
        return gym.make(env_id, sigma=sigma, rho=rho, **kwargs)
    env = gym.make(env_id, **kwargs)
    if confounder.kind == "none":
        return env
    fields = dataclasses.asdict(confounder)
    return ConfoundedAction(env, seed=seed, **fields)


def executed_bounds(env_id: str, confounder: Confounder, action_space: gym.spaces.Box):
    """(low, high) that the executed action a + u stays within: the action box where ``ConfoundedAction`` clips
    the sum (its default) or no confounder acts; (None, None) where it is not clipped (ConfoundedLQ-v0, clip=False).

    Example:
        >>> box = gym.spaces.Box(-1.0, 1.0, (1,))
        >>> [b.tolist() for b in executed_bounds("Hopper-v4", Confounder("ar1", std=0.5, rho=0.8), box)]
        [[-1.0], [1.0]]
        >>> executed_bounds(LQ_ID, Confounder("ar1", std=0.5, rho=0.8), box)
        (None, None)
    """
    if env_id == LQ_ID or (confounder.kind != "none" and not confounder.clip):
        return None, None
    return action_space.low, action_space.high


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
    return step_infos(infos, "executed_action", actions)


def step_infos(infos: dict, key: str, default: np.ndarray) -> np.ndarray:
    """Each env's ``info[key]`` of this step as float32 rows, from ``infos["final_info"]`` for an env that ended and
    was reset in it (SAME_STEP autoreset: ``infos`` then holds its reset's info), ``default``'s row where an env
    reports none; ``key="u"`` with zeros gives the noise each env added (``ConfoundedAction``)."""
    out = np.array(default, dtype=np.float32, copy=True)
    for source in (infos, infos.get("final_info", {})):
        if key in source:
            mask = np.asarray(source[f"_{key}"], dtype=bool)
            out[mask] = source[key][mask]
    return out
