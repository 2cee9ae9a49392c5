"""The confounder wrapper: statistics, memory, clipping, seeding, validation, gymnasium's env checker."""
import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import confounding
from confounding import ConfoundedAction


class RecordingEnv(gym.Env):
    """A tiny env that records the action it received; episodes last `length` steps (then terminate)."""

    def __init__(self, dim=2, bound=100.0, length=50):
        self.action_space = gym.spaces.Box(-bound, bound, (dim,), np.float64)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.length, self.t, self.received = length, 0, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.received.append(np.array(action))
        self.t += 1
        return np.zeros(1, np.float32), 0.0, self.t >= self.length, False, {}


def collect_u(n_steps, seed=0, episode_length=50, **kw):
    """Rolls the wrapper with a zero nominal action; returns u per step (n_steps, dim) and the episode index."""
    env = ConfoundedAction(RecordingEnv(length=episode_length), seed=seed, **kw)
    env.reset(seed=seed)
    us, episodes, episode = [], [], 0
    for _ in range(n_steps):
        _, _, terminated, _, info = env.step(np.zeros(2))
        us.append(info["u"])
        episodes.append(episode)
        if terminated:
            env.reset()
            episode += 1
    return np.array(us), np.array(episodes)


def lag_corr(x, k):
    return float(np.corrcoef(x[:-k], x[k:])[0, 1])


def test_iid_moments():
    """Test that iid u has the requested mean and std per dimension."""
    u, _ = collect_u(20000, kind="iid", mean=0.5, std=2.0)
    np.testing.assert_allclose(u.mean(0), 0.5, atol=0.06)  # 4 standard errors: 4 * 2 / sqrt(20000)
    np.testing.assert_allclose(u.std(0), 2.0, rtol=0.03)
    assert abs(lag_corr(u[:, 0], 1)) < 0.03


def test_ar1_lag1_autocorrelation_and_marginal():
    """Test that ar1 keeps the iid marginal and has lag-1 autocorrelation rho within episodes."""
    u, ep = collect_u(40000, kind="ar1", std=1.0, rho=0.8, episode_length=1000)
    np.testing.assert_allclose(u.std(0), 1.0, rtol=0.05)
    same = ep[1:] == ep[:-1]
    for d in range(2):
        r = np.corrcoef(u[:-1, d][same], u[1:, d][same])[0, 1]
        assert abs(r - 0.8) < 0.02


@pytest.mark.parametrize("kw", [{"kind": "iid"}, {"kind": "ar1", "rho": 0.8}, {"kind": "ar1", "rho": 0.8, "shared": True},
                                {"kind": "episodic"}])
def test_next_draws_follow_the_wrappers_step_from_u_to_the_next_u(kw):
    """Test that Confounder.next_draws, given each u the wrapper added, draws the next u with the wrapper's own law:
    the same mean, std and correlation with u a component (within an episode), one scalar a row where shared."""
    kw = {"mean": 0.5, "std": 1.0, **kw}
    u, ep = collect_u(40000, episode_length=1000, **kw)
    same = ep[1:] == ep[:-1]
    now, env_next = u[:-1][same], u[1:][same]
    drawn = confounding.Confounder(**kw).next_draws(now, np.random.default_rng(1).standard_normal)
    assert drawn.shape == now.shape or drawn.shape == (len(now), 1)
    for d in range(2):
        for stat in (np.mean, np.std, lambda x, d=d: np.corrcoef(now[:, d], x)[0, 1]):
            assert abs(stat(np.broadcast_to(drawn, now.shape)[:, d]) - stat(env_next[:, d])) < 0.03, (d, stat)
    assert np.all(np.broadcast_to(drawn, now.shape)[:, 0] == np.broadcast_to(drawn, now.shape)[:, 1]) == bool(
        kw.get("shared"))
    with pytest.raises(ValueError, match="not ma"):
        confounding.Confounder("ma", horizon=2).next_draws(now, np.random.default_rng(1).standard_normal)


def test_ar1_restarts_at_reset():
    """Test that ar1 is redrawn at reset: the first u of an episode does not carry over the last one."""
    u, ep = collect_u(40000, kind="ar1", std=1.0, rho=0.95, episode_length=10)
    starts = np.flatnonzero(ep[1:] != ep[:-1]) + 1
    assert abs(np.corrcoef(u[starts - 1, 0], u[starts, 0])[0, 1]) < 0.05


def test_episodic_constant_within_and_different_across_episodes():
    """Test that episodic u is constant within an episode and differs between episodes."""
    u, ep = collect_u(500, kind="episodic", std=1.0, episode_length=50)
    firsts = []
    for e in np.unique(ep):
        block = u[ep == e]
        assert np.all(block == block[0])
        firsts.append(block[0])
    firsts = np.array(firsts)
    assert len(np.unique(firsts[:, 0])) == len(firsts)
    assert 0.7 < firsts[:, 0].std() < 1.3  # 10 episodes: a halved or doubled std fails


@pytest.mark.parametrize("kind, flags, tol", [
    ("episodic", {}, 0.2),  # 400 episode draws: standard error 0.05
    ("ar1", {"rho": 0.8}, 0.1),  # about 2200 effective draws
    ("ma", {"horizon": 2}, 0.15),  # std sqrt(3), correlated over 3 steps
])
def test_means_and_stds_of_confounders_with_memory(kind, flags, tol):
    """Test that episodic, ar1 and ma u have the requested mean and their stated marginal std."""
    u, _ = collect_u(20000, kind=kind, mean=0.5, std=1.0, **flags)
    np.testing.assert_allclose(u.mean(0), 0.5, atol=tol)
    expected = confounding.Confounder(kind, mean=0.5, std=1.0, **flags).marginal_std
    np.testing.assert_allclose(u.std(0), expected, rtol=0.15)


def test_clipping_to_action_bounds():
    """Test that a + u is clipped to the bounds by default, and passes unclipped with clip=False."""
    for clip in (True, False):
        env = ConfoundedAction(RecordingEnv(bound=0.4), kind="iid", std=1.0, clip=clip, seed=3)
        env.reset(seed=3)
        infos = [env.step(np.full(2, 0.3))[-1] for _ in range(200)]
        sent = np.array(env.unwrapped.received)
        np.testing.assert_array_equal(sent, np.array([i["executed_action"] for i in infos]))
        u = np.array([i["u"] for i in infos])
        assert len(np.unique(u)) == u.size and 0.8 < u.std() < 1.2  # fresh N(0, 1) draws, reported unclipped
        if clip:
            assert np.all(np.abs(sent) <= 0.4) and np.any(np.abs(sent) == 0.4)
            np.testing.assert_allclose(sent, np.clip(0.3 + np.array([i["u"] for i in infos]), -0.4, 0.4))
        else:
            np.testing.assert_allclose(sent, 0.3 + np.array([i["u"] for i in infos]))
            assert np.any(np.abs(sent) > 0.4)


def test_none_sends_the_nominal_action():
    """Test that kind none adds nothing."""
    env = ConfoundedAction(RecordingEnv(), kind="none", seed=0)
    env.reset(seed=0)
    a = np.array([0.25, -1.5])
    info = env.step(a)[-1]
    np.testing.assert_array_equal(env.unwrapped.received[-1], a)
    np.testing.assert_array_equal(info["u"], 0.0)


@pytest.mark.parametrize("kind", ["iid", "ar1", "episodic", "ma", "replace"])
def test_same_seed_same_noise(kind):
    """Test that the same seed gives the same u and another seed a different one."""
    kw = dict(kind=kind, std=1.0, rho=0.5, horizon=3, prob=0.5)
    a, _ = collect_u(300, seed=7, **kw)
    b, _ = collect_u(300, seed=7, **kw)
    c, _ = collect_u(300, seed=8, **kw)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(std=-0.1), "std must be a finite number >= 0"),
        (dict(rho=1.0), r"\|rho\| < 1"),
        (dict(rho=-1.2), r"\|rho\| < 1"),
        (dict(kind="gaussian"), "kind must be one of none, iid, ar1, episodic, ma, replace, got 'gaussian'"),
        (dict(horizon=-1), "horizon H must be >= 0"),
        (dict(prob=1.5), r"prob \(alpha\) must lie in \[0, 1\]"),
        (dict(prob=-0.1), r"prob \(alpha\) must lie in \[0, 1\]"),
        (dict(ctrl_cost="both"), "ctrl_cost must be one of executed, nominal, mean, expected, got 'both'"),
        (dict(ctrl_cost="nominal"), r"ctrl_cost 'nominal' needs an env with a control_cost\(action\) method"),
        (dict(ctrl_cost="mean"), r"ctrl_cost 'mean' needs an env with a control_cost\(action\) method"),
        (dict(ctrl_cost="expected"), r"ctrl_cost 'expected' needs an env with a control_cost\(action\) method"),
    ],
)
def test_bad_parameters_rejected(kw, match):
    """Test that every bad parameter raises a ValueError naming it."""
    with pytest.raises(ValueError, match=match):
        ConfoundedAction(RecordingEnv(), **kw)


def test_boundary_parameters_accepted():
    """Test that the edges of each range are allowed: std 0 (no noise), prob 0 and 1, horizon 0."""
    for kw in (dict(std=0.0), dict(kind="replace", prob=1.0), dict(prob=0.0), dict(kind="ma", horizon=0)):
        assert ConfoundedAction(RecordingEnv(), **kw).confounder == confounding.Confounder(**kw)


def test_non_box_action_space_rejected():
    """Test that a discrete action space is refused."""
    with pytest.raises(ValueError, match="needs a Box action space"):
        ConfoundedAction(gym.make("CartPole-v1"))


@pytest.mark.parametrize("env_id", ["Hopper-v4", "Pendulum-v1", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("kind", ["iid", "ar1", "episodic"])
def test_check_env_passes_on_wrapped_envs(env_id, kind):
    """Test that gymnasium's env checker accepts the wrapped MuJoCo, classic-control and box2d envs."""
    env = ConfoundedAction(gym.make(env_id).unwrapped, kind=kind, std=0.5, rho=0.5, seed=0)
    check_env(env, skip_render_check=True)


def test_make_applies_confounder_and_is_reproducible():
    """Test that confounding.make wraps the env and that reset(seed) fixes the whole episode."""
    cfg = confounding.Confounder("ar1", std=0.5, rho=0.9)

    def rollout():
        env = confounding.make("Pendulum-v1", cfg)
        env.reset(seed=5)
        return np.array([env.step(np.zeros(1, np.float32))[-1]["u"] for _ in range(20)])

    np.testing.assert_array_equal(rollout(), rollout())
    assert not isinstance(confounding.make("Pendulum-v1", confounding.Confounder("none")), ConfoundedAction)


def test_make_gives_the_wrapper_its_seed_and_every_confounder_field():
    """Test that make's seed seeds the confounder's draws (the same without a reset seed; another seed, others) and
    that the wrapper carries each field of the confounder it was given, under History too."""
    cfg = confounding.Confounder("ma", mean=0.2, std=0.3, rho=0.4, clip=False, horizon=2, ma_average=True,
                                 shared=True, prob=0.1)

    def draws(seed):
        env = confounding.make("Pendulum-v1", cfg, seed=seed, history=1)
        env.reset()
        return np.array([env.step(np.zeros(1, np.float32))[-1]["u"] for _ in range(10)])

    np.testing.assert_array_equal(draws(3), draws(3))
    assert not np.array_equal(draws(3), draws(4))
    env = confounding.make("Pendulum-v1", cfg, seed=3, history=1)
    assert isinstance(env, confounding.History) and env.env.confounder == cfg


@pytest.mark.parametrize("horizon, average", [(0, False), (3, False), (3, True), (6, True)])
def test_ma_autocorrelation_and_marginal(horizon, average):
    """Test that MA(H) has lag-k autocorrelation (H + 1 - k) / (H + 1) for k <= H, near 0 beyond, and the stated
    marginal std (sqrt(H + 1) sigma summed, sigma / sqrt(H + 1) averaged)."""
    kw = dict(kind="ma", std=0.5, horizon=horizon, ma_average=average)
    u, ep = collect_u(60000, episode_length=60000, **kw)
    np.testing.assert_allclose(u.std(0), confounding.Confounder(**kw).marginal_std, rtol=0.04)
    for k in range(1, horizon + 3):
        expected = max(horizon + 1 - k, 0) / (horizon + 1)
        assert abs(lag_corr(u[:, 0], k) - expected) < 0.03, (k, lag_corr(u[:, 0], k), expected)


@pytest.mark.parametrize("kind", ["iid", "ar1", "episodic", "ma"])
def test_shared_draw_equal_across_dimensions(kind):
    """Test that --confounder-shared broadcasts one scalar draw to every action dimension."""
    u, _ = collect_u(500, kind=kind, std=1.0, rho=0.5, horizon=2, shared=True)
    np.testing.assert_array_equal(u[:, 0], u[:, 1])
    assert u[:, 0].std() > 0.3
    independent, _ = collect_u(500, kind=kind, std=1.0, rho=0.5, horizon=2)
    assert not np.array_equal(independent[:, 0], independent[:, 1])


@pytest.mark.parametrize("prob", [0.0, 0.2, 0.7, 1.0])
def test_replace_frequency_and_box(prob):
    """Test that replace swaps the action for a uniform draw in the box at frequency alpha, and only in the box."""
    env = ConfoundedAction(RecordingEnv(bound=2.0), kind="replace", prob=prob, seed=0)
    env.reset(seed=0)
    nominal = np.array([0.5, -0.5])
    sent = np.array([env.step(nominal)[-1]["executed_action"] for _ in range(5000)])
    replaced = np.any(sent != nominal, axis=1)
    assert abs(replaced.mean() - prob) < 4 * np.sqrt(prob * (1 - prob) / 5000) + 1e-9
    assert np.all(np.abs(sent) <= 2.0)
    if prob > 0.5:  # uniform in the box: mean 0, std 2 / sqrt(3)
        np.testing.assert_allclose(sent[replaced].std(0), 2 / np.sqrt(3), rtol=0.05)


@pytest.mark.parametrize("kind", ["ma", "replace"])
def test_check_env_passes_on_new_kinds(kind):
    """Test gymnasium's env checker on the ma and replace kinds."""
    check_env(ConfoundedAction(gym.make("Pendulum-v1").unwrapped, kind=kind, horizon=2, prob=0.3, seed=0),
              skip_render_check=True)


def test_wrapper_defaults_are_the_papers_iid_noise():
    """Test the documented defaults of ConfoundedAction(env): iid N(0, 1), clipped, no memory, no replacement."""
    c = ConfoundedAction(RecordingEnv()).confounder
    assert (c.kind, c.mean, c.std, c.rho, c.clip, c.horizon, c.ma_average, c.shared, c.prob) == \
        ("iid", 0.0, 1.0, 0.0, True, 0, False, False, 0.0)


def test_non_box_error_names_the_space():
    """Test that the refusal of a non-Box action space says which space it got."""
    with pytest.raises(ValueError, match="got Discrete"):
        ConfoundedAction(gym.make("CartPole-v1"))


def test_ar1_starts_each_episode_stationary():
    """Test that the first u of every episode already has the marginal std sigma (u_0 ~ N(mu, sigma^2) at reset),
    not the innovation's sigma sqrt(1 - rho^2) (0.31 at rho 0.95) that a u_0 = 0 would give."""
    u, ep = collect_u(30000, kind="ar1", std=1.0, rho=0.95, episode_length=5)
    first = u[np.r_[0, np.flatnonzero(ep[1:] != ep[:-1]) + 1]]
    np.testing.assert_allclose(first.std(0), 1.0, rtol=0.06)  # about 6000 episodes: 4 standard errors of a std


def test_replace_reports_u_as_executed_minus_nominal():
    """Test that replace's info["u"] is what was added: the executed action minus the nominal one."""
    env = ConfoundedAction(RecordingEnv(bound=2.0), kind="replace", prob=1.0, seed=0)
    env.reset(seed=0)
    nominal = np.array([0.5, -0.5])
    for _ in range(20):
        info = env.step(nominal)[-1]
        np.testing.assert_allclose(info["u"], info["executed_action"] - nominal)
        assert np.any(info["u"] != 0)


def test_reset_passes_options_and_seeds_a_stream_apart_from_the_envs():
    """Test that reset hands options to the env, and that the wrapper's generator, reseeded with the env's seed, is
    not the env's own stream (gymnasium seeds np_random from SeedSequence(seed): ours adds a spawn key)."""
    seen = []

    class OptionsEnv(RecordingEnv):
        def reset(self, *, seed=None, options=None):
            seen.append(options)
            return super().reset(seed=seed, options=options)

    env = ConfoundedAction(OptionsEnv(), kind="none", seed=0)  # none draws nothing at reset: both streams fresh
    env.reset(seed=7, options={"start": 3})
    assert seen == [{"start": 3}]
    ours = env.rng.normal(size=8)
    theirs = env.unwrapped.np_random.normal(size=8)
    assert not np.allclose(ours, theirs)


def test_spec_records_every_argument_and_remakes_the_same_confounder():
    """Test that the wrapper's spec (gymnasium's RecordConstructorArgs) records every constructor argument, so that
    gym.make(env.spec) rebuilds the same confounder, stream included."""
    kwargs = {"kind": "ma", "mean": 0.1, "std": 0.3, "rho": 0.5, "clip": False, "seed": 3, "horizon": 2,
              "ma_average": True, "shared": True, "prob": 0.2, "ctrl_cost": "executed"}
    env = ConfoundedAction(gym.make("Pendulum-v1"), **kwargs)
    assert env.spec.additional_wrappers[-1].kwargs == kwargs
    again = gym.make(env.spec)
    assert isinstance(again, ConfoundedAction) and again.confounder == env.confounder
    streams = []
    for e in (env, again):
        e.reset(seed=5)
        streams.append([e.step(np.zeros(1, np.float32))[-1]["u"] for _ in range(5)])
    np.testing.assert_array_equal(streams[0], streams[1])


def test_nominal_ctrl_cost_moves_the_control_cost_from_the_executed_action_to_the_nominal_one():
    """Test that with ctrl_cost nominal Ant-v4 runs exactly as with its own reward (the same observations, noise
    and ends) and each reward differs by the move of its control cost: with a zero nominal action the env's whole
    reward_ctrl (charged on a + u) is refunded, with another Ant-v4's 0.5 |a|^2 is charged instead; that make
    passes the field through and the spec remakes it."""
    cfg = confounding.Confounder("iid", std=0.5)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(40, 8)).astype(np.float32)
    actions[:20] = 0.0
    steps = {}
    for ctrl_cost in ("executed", "nominal"):
        env = confounding.make("Ant-v4", dataclasses.replace(cfg, ctrl_cost=ctrl_cost), seed=1)
        assert env.confounder.ctrl_cost == ctrl_cost and gym.make(env.spec).confounder == env.confounder
        env.reset(seed=2)
        steps[ctrl_cost] = [env.step(a) for a in actions]
    refund = []
    for a, (obs, r, term, trunc, info), (obs2, r2, term2, trunc2, info2) in zip(actions, *steps.values()):
        np.testing.assert_array_equal(obs, obs2)
        np.testing.assert_array_equal(info["u"], info2["u"])
        assert (term, trunc) == (term2, trunc2)
        assert r2 == pytest.approx(r - info["reward_ctrl"] - 0.5 * np.sum(np.square(a, dtype=np.float64)), abs=1e-6)
        refund.append(r2 - r)
        if term:
            break
    assert len(refund) > 20 and min(refund[:20]) > 0.1  # std 0.5 on 8 actuators: about 0.9 a step


def _clipped_square_mean(std, bound=1.0):
    """E clip(u, -bound, bound)^2 for u ~ N(0, std^2), in closed form (E u^2 1{|u| < b} = std^2 (2 Phi(h) - 1) -
    2 std b phi(h), h = b / std)."""
    h = bound / std
    cdf, pdf = 0.5 * (1 + math.erf(h / math.sqrt(2))), math.exp(-h * h / 2) / math.sqrt(2 * math.pi)
    return std**2 * (2 * cdf - 1) - 2 * std * bound * pdf + 2 * bound**2 * (1 - cdf)


def test_mean_ctrl_cost_adds_the_noise_s_mean_cost_as_a_constant():
    """Test that with ctrl_cost mean Ant-v4 runs exactly as with its own reward (the same observations, noise and
    ends) and each reward is the env's own plus one constant, the noise's mean control cost with the zero action:
    0.5 * 8 * E clip(u)^2 on Ant-v4 (0.92 at std 0.5), 0.1 * 6 * E clip(u)^2 on HalfCheetah-v4, the marginal std for
    ma noise and one scalar for every actuator when shared; that the spec remakes it with the same refund; and that
    it refuses noise that is not additive."""
    cfg = confounding.Confounder("iid", std=0.5)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 8)).astype(np.float32)
    steps, envs = {}, {}
    for ctrl_cost in ("executed", "mean"):
        env = envs[ctrl_cost] = confounding.make("Ant-v4", dataclasses.replace(cfg, ctrl_cost=ctrl_cost), seed=1)
        env.reset(seed=2)
        steps[ctrl_cost] = [env.step(a) for a in actions]
    refund = envs["mean"].refund
    assert envs["executed"].refund == 0.0 and gym.make(envs["mean"].spec).refund == refund
    assert refund == pytest.approx(0.5 * 8 * _clipped_square_mean(0.5), abs=0.01)
    for (obs, r, term, trunc, info), (obs2, r2, term2, trunc2, info2) in zip(*steps.values()):
        np.testing.assert_array_equal(obs, obs2)
        np.testing.assert_array_equal(info["u"], info2["u"])
        assert (term, trunc) == (term2, trunc2) and r2 == r + refund
        if term:
            break
    cheetah = confounding.make("HalfCheetah-v4", dataclasses.replace(cfg, std=0.3, ctrl_cost="mean"), seed=1)
    assert cheetah.refund == pytest.approx(0.1 * 6 * _clipped_square_mean(0.3), abs=0.005)
    ma = confounding.Confounder("ma", std=0.5, horizon=3, ma_average=True, ctrl_cost="mean")  # marginal std 0.25
    assert confounding.make("Ant-v4", ma, seed=1).refund == pytest.approx(4 * _clipped_square_mean(0.25), abs=0.01)
    shared = confounding.Confounder("iid", std=0.5, shared=True, ctrl_cost="mean")  # the same mean, eight times the
    assert confounding.make("Ant-v4", shared, seed=1).refund == pytest.approx(refund, abs=0.03)  # variance of a sum
    with pytest.raises(ValueError, match="ctrl_cost 'mean' needs additive noise; replace is not"):
        confounding.make("Ant-v4", confounding.Confounder("replace", prob=0.2, ctrl_cost="mean"))


def test_expected_ctrl_cost_charges_the_nominal_action_plus_the_noise_s_mean_cost():
    """Test that with ctrl_cost expected Ant-v4 runs exactly as with its own reward (the same observations, noise
    and ends) and each reward is the nominal one less the noise's mean cost, ``mean``'s constant: the env's cost on
    average, with a reward that is the same for every u at a given a (the randomness u adds to the reward gone);
    that the spec remakes it; and that it refuses noise that is not additive."""
    cfg = confounding.Confounder("iid", std=0.5)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 8)).astype(np.float32)
    steps, envs = {}, {}
    for ctrl_cost in ("nominal", "expected", "mean"):
        env = envs[ctrl_cost] = confounding.make("Ant-v4", dataclasses.replace(cfg, ctrl_cost=ctrl_cost), seed=1)
        env.reset(seed=2)
        steps[ctrl_cost] = [env.step(a) for a in actions]
    refund = envs["expected"].refund
    assert refund == envs["mean"].refund and gym.make(envs["expected"].spec).confounder == envs["expected"].confounder
    assert refund == pytest.approx(0.5 * 8 * _clipped_square_mean(0.5), abs=0.01)
    n = 0
    for (obs, r, term, trunc, info), (obs2, r2, term2, trunc2, info2) in zip(steps["nominal"], steps["expected"]):
        np.testing.assert_array_equal(obs, obs2)
        np.testing.assert_array_equal(info["u"], info2["u"])
        assert (term, trunc) == (term2, trunc2) and r2 == pytest.approx(r - refund, abs=1e-9)
        n += 1
        if term:
            break
    assert n > 20
    with pytest.raises(ValueError, match="ctrl_cost 'expected' needs additive noise; replace is not"):
        confounding.make("Ant-v4", confounding.Confounder("replace", prob=0.2, ctrl_cost="expected"))


def test_constructor_seed_decides_without_a_reset_seed():
    """Test that the seed given to the constructor fixes the stream when reset gets no seed of its own."""
    streams = []
    for seed in (4, 4, 5):
        env = ConfoundedAction(RecordingEnv(), kind="iid", seed=seed)
        env.reset()
        streams.append(np.array([env.step(np.zeros(2))[-1]["u"] for _ in range(5)]))
    np.testing.assert_array_equal(streams[0], streams[1])
    assert not np.allclose(streams[0], streams[2])
