"""The known-answer environment ConfoundedLQ-v0 and its closed-form oracle (method notes, section 5)."""
import inspect

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import confounding
import experiment
from confounding import ConfoundedLQEnv


def rollout_returns(k, rho, episodes, beta=1.0, sigma=0.5, sigma_w=0.0, seed=0):
    """Episode returns of the linear policy a = -k s (a wide action box, so nothing is clipped)."""
    env = gym.wrappers.TimeLimit(ConfoundedLQEnv(beta=beta, sigma=sigma, rho=rho, sigma_w=sigma_w, action_bound=1e3),
                                 max_episode_steps=50)
    returns = []
    for i in range(episodes):
        s, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            s, r, terminated, truncated, _ = env.step(-k * s)
            total, done = total + r, terminated or truncated
        returns.append(total)
    return np.array(returns)


@pytest.mark.parametrize("k, rho, sigma_w", [(1.0, 0.8, 0.0), (1.8, 0.8, 0.0), (1.8, -0.8, 0.0), (1.3, 0.5, 0.3),
                                             (0.5, 1.0, 0.0), (1.3, 1.0, 0.2)])  # rho 1: the episodic bias
def test_closed_form_episode_return_matches_monte_carlo(k, rho, sigma_w):
    """Test that lq_return equals the mean return of a long Monte Carlo rollout within 4 standard errors."""
    returns = rollout_returns(k, rho, 1500, sigma_w=sigma_w)
    se = returns.std() / np.sqrt(len(returns))
    assert abs(returns.mean() - confounding.lq_return(k, rho, sigma_w=sigma_w)) < 4 * se


@pytest.mark.parametrize("k, rho, expected", [(1.0, 0.8, -0.25), (1.8, 0.8, -0.152), (1.8, 0.0, -0.694),
                                              (1.8, -0.8, -3.16)])
def test_stationary_reward_table(k, rho, expected):
    """Test the stationary per-step rewards of the method notes' table (beta 1, sigma 0.5, sigma_w 0)."""
    assert confounding.lq_stationary_reward(k, rho) == pytest.approx(expected, abs=0.005)


@pytest.mark.parametrize("k, rho", [(1.0, 0.8), (1.5, 0.5), (0.7, 0.0)])
def test_process_noise_adds_its_own_stationary_variance(k, rho):
    """Test that sigma_w adds exactly sigma_w^2 / (1 - (1 - k)^2) to E[s^2] (w is independent of u), and the
    policy's own noise sigma_a (beta = 1) the same with sigma_a in its place."""
    base = confounding.lq_stationary_reward(k, rho)
    gap = 0.09 / (1.0 - (1.0 - k) ** 2)
    assert confounding.lq_stationary_reward(k, rho, sigma_w=0.3) == pytest.approx(base - gap)
    assert confounding.lq_stationary_reward(k, rho, sigma_a=0.3) == pytest.approx(base - gap)
    assert confounding.lq_stationary_reward(k, rho, sigma_w=0.3, sigma_a=0.4) == pytest.approx(base - 0.25 / 0.09 * gap)


@pytest.mark.parametrize("rho, beta", [(0.5, 1.0), (0.8, 1.0), (0.8, 2.0), (-0.5, 1.0)])
def test_k_obs_deterministic_case(rho, beta):
    """Test that with sigma_w = 0 and a deterministic policy k_obs = (1 + rho) / beta."""
    assert confounding.lq_k_obs(rho, beta=beta) == pytest.approx((1 + rho) / beta, abs=1e-6)


def test_k_obs_with_process_noise():
    """Test the method notes' values with sigma_w = 0.3: 1.351 at rho = 0.5 and 1.529 at rho = 0.8."""
    assert confounding.lq_k_obs(0.5, sigma_w=0.3) == pytest.approx(1.351, abs=1e-3)
    assert confounding.lq_k_obs(0.8, sigma_w=0.3) == pytest.approx(1.529, abs=1e-3)


def test_closed_forms_default_to_the_default_env_and_a_deterministic_policy():
    """Test that each closed form's defaults are ConfoundedLQ-v0's own (beta, sigma, sigma_w) and sigma_a = 0 (the
    deterministic policy a = -k s), so that a call without them describes the env a user makes with none."""
    env = inspect.signature(ConfoundedLQEnv).parameters
    for f in (confounding.lq_stationary_cov, confounding.lq_stationary_reward, confounding.lq_return,
              confounding.lq_slope, confounding.lq_k_obs):
        ours = inspect.signature(f).parameters
        assert {p: ours[p].default for p in ("beta", "sigma", "sigma_w")} == {p: env[p].default
                                                                             for p in ("beta", "sigma", "sigma_w")}
        assert ours["sigma_a"].default == 0.0, f.__name__
        # and a call leaving them out gives what a call naming the env's values gives (not only the signature says so)
        given = (1.5, 0.8) if "k" in ours else (0.8,)
        named = {p: env[p].default for p in ("beta", "sigma", "sigma_w")}
        np.testing.assert_array_equal(f(*given), f(*given, **named, sigma_a=0.0), err_msg=f.__name__)


def test_lq_env_defaults_spaces_refusals_and_dynamics():
    """Test ConfoundedLQ-v0's own defaults (beta 1, sigma 0.5, rho 0.8, sigma_w 0, one dimension, actions in [-3, 3],
    a moment window of 5000 steps) and float32 spaces and observations; that |rho| > 1, a negative sigma or sigma_w
    (each alone) and beta 0 are refused; that an action beyond the bound is clipped before u is added; and, in two
    dimensions with process noise, that the noise w and the confounder's innovation are independent N(0, 1) draws
    per dimension, scaled by sigma_w and sigma sqrt(1 - rho^2)."""
    env = ConfoundedLQEnv()
    assert (env.beta, env.sigma, env.rho, env.sigma_w) == (1.0, 0.5, 0.8, 0.0) and env._moments.shape == (5000, 2)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    assert env.action_space == gym.spaces.Box(-3.0, 3.0, (1,), np.float32)
    for kw, message in ((dict(rho=1.5), "ConfoundedLQ rho must satisfy |rho| <= 1, got 1.5"),
                        (dict(rho=-2.0), "ConfoundedLQ rho must satisfy |rho| <= 1, got -2.0"),
                        (dict(sigma=-0.1), "ConfoundedLQ sigma and sigma_w must be >= 0, got -0.1, 0.0"),
                        (dict(sigma_w=-0.1), "ConfoundedLQ sigma and sigma_w must be >= 0, got 0.5, -0.1"),
                        (dict(beta=0.0), "ConfoundedLQ beta must be non-zero")):
        with pytest.raises(ValueError) as refused:
            ConfoundedLQEnv(**kw)
        assert str(refused.value) == message
    obs, _ = env.reset(seed=0)
    s0, u0 = env.s.copy(), env.u.copy()
    obs, _, _, _, info = env.step(np.array([10.0], np.float32))
    assert obs.dtype == np.float32 and obs.shape == (1,)
    np.testing.assert_allclose(info["executed_action"], 3.0 + u0)
    np.testing.assert_allclose(env.s, s0 + 3.0 + u0)
    ring = ConfoundedLQEnv(moment_window=4)  # the moments of the last 4 steps' (s_t, u_t)
    ring.reset(seed=2)
    seen = []
    for _ in range(6):
        seen.append((float(ring.s @ ring.u), float(ring.s @ ring.s)))
        ring.step(np.zeros(1, np.float32))
    np.testing.assert_allclose(ring.moments, np.sum(seen[-4:], 0))

    env = ConfoundedLQEnv(sigma_w=0.5, dim=2, rho=0.6)
    assert env.observation_space.shape == env.action_space.shape == env.reset(seed=1)[0].shape == (2,)
    w, eps = [], []
    for _ in range(3000):
        s, u = env.s.copy(), env.u.copy()
        env.step(np.zeros(2, np.float32))
        w.append((env.s - s - u) / 0.5)
        eps.append((env.u - 0.6 * u) / (0.5 * np.sqrt(1 - 0.6**2)))
    for draws in (np.array(w), np.array(eps)):
        np.testing.assert_allclose(draws.mean(0), 0.0, atol=0.1)
        np.testing.assert_allclose(draws.std(0), 1.0, rtol=0.1)
        assert abs(np.corrcoef(draws.T)[0, 1]) < 0.1


def test_policy_noise_lowers_the_slope_and_the_confounded_gain():
    """Test that the policy's own noise sigma_a adds (beta sigma_a)^2 / (1 - (1 - beta k)^2) to Var(s) and nothing
    to Cov(s, u), so the slope c falls by that ratio, and that k_obs is the fixed point k = 1/beta + c(k) with it."""
    k, rho, sigma_a = 1.5, 0.8, 0.4
    p = confounding.lq_stationary_cov(k, rho)
    gap = sigma_a**2 / (1.0 - (1.0 - k) ** 2)
    assert confounding.lq_slope(k, rho, sigma_a=sigma_a) == pytest.approx(p[0, 1] / (p[0, 0] + gap), rel=1e-9)
    k_obs = confounding.lq_k_obs(rho, sigma_a=sigma_a)
    assert k_obs == pytest.approx(1.0 + confounding.lq_slope(k_obs, rho, sigma_a=sigma_a), abs=1e-9)
    assert k_obs < confounding.lq_k_obs(rho) - 0.05


@pytest.mark.parametrize("k", [0.0, 2.0, -0.5, 2.5])
def test_stationary_covariance_refuses_gains_that_do_not_stabilise(k):
    """Test that |1 - beta k| >= 1 (the edge included: a random walk has no stationary law) is refused."""
    with pytest.raises(ValueError, match="does not stabilise"):
        confounding.lq_stationary_cov(k, 0.8)
    assert confounding.lq_stationary_cov(0.01, 0.8)[0, 0] > 0  # just inside


def test_data_slope_measured_by_env_matches_closed_form():
    """Test that the slope c of u on s that the env measures on its own data is lq_slope's (rho / beta at k_obs)
    in the stationary regime (one long run without resets: 50-step episodes from s_0 ~ N(0, 1) give less)."""
    env = ConfoundedLQEnv(rho=0.8, sigma=0.5, action_bound=1e3, moment_window=60000)
    s, _ = env.reset(seed=0)
    for _ in range(60000):
        s = env.step(-1.8 * s)[0]
    assert env.data_slope == pytest.approx(confounding.lq_slope(1.8, 0.8), abs=0.03)
    assert confounding.lq_slope(1.8, 0.8) == pytest.approx(0.8, abs=1e-9)


def test_data_slope_forgets_beyond_its_window():
    """Test that the measured slope covers the last moment_window steps only (not a random warm-up before)."""
    env = ConfoundedLQEnv(rho=0.8, sigma=0.5, action_bound=1e3, moment_window=1000)
    s, _ = env.reset(seed=0)
    for _ in range(3000):  # a warm-up of large random actions: a wide state with no relation to u
        s = env.step(env.np_random.uniform(-30, 30, size=1))[0]
    s, _ = env.reset()  # moments persist across resets
    for _ in range(1000):
        s = env.step(-1.8 * s)[0]
    assert env.data_slope == pytest.approx(0.8, abs=0.1)


def test_lambda_index():
    """Test that lambda is 0 at k_do, 1 at k_obs and nan when they coincide."""
    assert confounding.lq_lambda(1.0, 1.0, 1.8) == 0.0
    assert confounding.lq_lambda(1.8, 1.0, 1.8) == pytest.approx(1.0)
    assert np.isnan(confounding.lq_lambda(1.2, 1.0, 1.0))


def test_u_only_in_info_and_check_env():
    """Test that the observation is the state alone, u is reported in info, and gymnasium's checker passes."""
    env = gym.make("ConfoundedLQ-v0", rho=0.5, sigma=0.5)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1,)
    obs2, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["u"].shape == (1,)
    np.testing.assert_allclose(obs2, obs + info["u"], rtol=1e-5)  # beta = 1, a = 0, sigma_w = 0
    check_env(ConfoundedLQEnv(rho=0.5), skip_render_check=True)


def test_make_maps_confounder_flags_onto_the_env():
    """Test that confounding.make gives ConfoundedLQ its own AR(1) from the flags, and refuses other kinds."""
    env = confounding.make("ConfoundedLQ-v0", confounding.Confounder("ar1", std=0.3, rho=0.6))
    assert (env.unwrapped.rho, env.unwrapped.sigma) == (0.6, 0.3)
    assert env.unwrapped.sigma == 0.3 and not isinstance(env, confounding.ConfoundedAction)
    assert confounding.make("ConfoundedLQ-v0", confounding.Confounder("none")).unwrapped.sigma == 0.0
    assert confounding.make("ConfoundedLQ-v0", confounding.Confounder("iid", rho=0.6)).unwrapped.rho == 0.0
    assert confounding.make("ConfoundedLQ-v0", confounding.Confounder("episodic", std=0.3)).unwrapped.rho == 1.0
    with pytest.raises(ValueError, match="carries its own zero-mean AR"):
        confounding.make("ConfoundedLQ-v0", confounding.Confounder("ma"))
    for refused in (confounding.Confounder("ar1", mean=0.5), confounding.Confounder("ar1", shared=True)):
        with pytest.raises(ValueError, match="carries its own zero-mean AR"):
            confounding.make("ConfoundedLQ-v0", refused)
    assert confounding.make("ConfoundedLQ-v0", confounding.Confounder("none"), beta=2.0).unwrapped.beta == 2.0


def test_episodic_lq_holds_the_bias_drawn_at_reset():
    """Test that rho = 1 (--confounder episodic) holds u_0 ~ N(0, sigma^2) all episode and draws it afresh at each
    reset (its closed-form return: test_closed_form_episode_return_matches_monte_carlo)."""
    env = confounding.make("ConfoundedLQ-v0", confounding.Confounder("episodic", std=0.5))
    first = []
    for episode in range(400):
        obs, _ = env.reset(seed=episode)
        us, done = [], False
        while not done:
            obs, _, term, trunc, info = env.step((-0.5 * obs).astype(np.float32))
            us.append(info["u"][0])
            done = term or trunc
        assert np.ptp(us) == 0.0 and len(us) == 50
        first.append(us[0])
    assert np.std(first) == pytest.approx(0.5, rel=0.15) and abs(np.mean(first)) < 0.1


def test_gains_of_a_known_policy_and_critic():
    """Test that lq_gains reads k_hat off the policy's slope and k_critic off argmax_a Q(s, a) over the state grid,
    with beta = 2: a = -1.3 s and Q = -(s + 2 a + 0.4 s)^2 (greedy a = -0.7 s) give 1.3 and 0.7, k_do = 1 / beta,
    k_obs = 1 / beta + c with c the data slope, lambda of each gain; and c is nan before any step."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("ConfoundedLQ-v0", rho=0.8, sigma=0.5, beta=2.0)])
    envs.reset(seed=0)
    policy, critic = (lambda x: -1.3 * x), (lambda s, a: -((s + 2.0 * a + 0.4 * s) ** 2)[:, 0])
    assert np.isnan(experiment.lq_gains(policy, critic, envs)["k_obs"])  # no data yet: no slope
    for _ in range(300):
        envs.step(np.zeros((1, 1), np.float32))
    gains = experiment.lq_gains(policy, critic, envs)
    c = envs.envs[0].unwrapped.data_slope
    assert gains["k_hat"] == pytest.approx(1.3, abs=1e-6)
    assert gains["k_critic"] == pytest.approx(0.7, abs=0.005)  # the action grid's step
    assert gains["k_do"] == 0.5 and gains["data_slope"] == pytest.approx(c) and c > 0
    assert gains["k_obs"] == pytest.approx(0.5 + c)
    assert gains["lambda"] == pytest.approx((1.3 - 0.5) / c)
    assert gains["lambda_critic"] == pytest.approx((gains["k_critic"] - 0.5) / c)
    without_critic = experiment.lq_gains(policy, None, envs)
    assert without_critic["k_critic"] is None and without_critic["lambda_critic"] is None
