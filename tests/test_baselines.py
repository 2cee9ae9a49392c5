"""Unit-level checks of what the baselines do differently from CleanRL: time-limit truncations bootstrap, and
PPO / RPO evaluate with frozen normalisation statistics on raw returns, saved and restored with the weights; and of
what they keep from it: PPO / RPO's agent and its initialisation, their running statistics."""
import importlib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import confounding
import experiment
from conftest import TINY_FLAGS, read_summary, run_script


class Walk(gym.Env):
    """obs = [t]; terminates when the action is positive, else a TimeLimit truncates it."""

    observation_space = gym.spaces.Box(-1e3, 1e3, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)], np.float32), 1.0, bool(action[0] > 0), False, {}


def walk_envs(limits=(10, 3, 3)):
    return gym.vector.SyncVectorEnv([lambda n=n: gym.wrappers.TimeLimit(Walk(), n) for n in limits],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


@pytest.mark.parametrize("script", ["sac_continuous_action", "dosac_continuous_action", "td3_continuous_action",
                                    "ddpg_continuous_action"])
def test_off_policy_truncation_stores_true_last_observation(script):
    """Test that a transition cut by the time limit stores its true last observation (to bootstrap from); a
    terminated one stores its last observation too."""
    final_observations = importlib.import_module(script).final_observations
    envs = walk_envs()
    obs, _ = envs.reset(seed=0)
    for _ in range(2):
        obs, *_ = envs.step(np.full((3, 1), -1.0, np.float32))
    # third step: env 0 terminates (positive action), envs 1 and 2 hit the limit of 3
    next_obs, _, terminations, truncations, infos = envs.step(np.array([[1.0], [-1.0], [-1.0]], np.float32))
    assert terminations.tolist() == [True, False, False] and truncations.tolist() == [False, True, True]
    np.testing.assert_array_equal(next_obs[:, 0], 0.0)  # SAME_STEP: already the reset observations
    np.testing.assert_array_equal(final_observations(next_obs, infos)[:, 0], 3.0)
    np.testing.assert_array_equal(next_obs[:, 0], 0.0)  # not modified in place
    # that each script stores done = terminations (a truncation bootstraps) is checked on the scripts themselves:
    # tests/test_correctness.py::test_time_limit_bootstraps_and_termination_does_not


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_on_policy_truncation_adds_discounted_value(script):
    """Test that PPO / RPO add gamma V(s_T) to the last reward of a truncated episode only, V taken at the true last
    observation, and leave terminations alone."""
    bootstrap_truncated = importlib.import_module(script).bootstrap_truncated
    envs = walk_envs()
    envs.reset(seed=0)
    for _ in range(2):
        envs.step(np.full((3, 1), -1.0, np.float32))
    _, rewards, terminations, truncations, infos = envs.step(np.array([[1.0], [-1.0], [-1.0]], np.float32))

    def value_fn(o):  # a stand-in critic: V(s) = 10 s
        return torch.as_tensor(10.0 * o)

    out = bootstrap_truncated(rewards, terminations, truncations, infos, value_fn, gamma=0.5)
    np.testing.assert_allclose(out, [1.0, 1.0 + 0.5 * 30.0, 1.0 + 0.5 * 30.0])
    np.testing.assert_array_equal(rewards, 1.0)  # the input is left as it was
    # a step in which no episode ends has no "_final_obs" at all (SAME_STEP autoreset): rewards pass unchanged
    _, rewards, terminations, truncations, infos = envs.step(np.full((3, 1), -1.0, np.float32))
    assert "_final_obs" not in infos
    np.testing.assert_array_equal(bootstrap_truncated(rewards, terminations, truncations, infos, value_fn, 0.5), 1.0)


def ppo_agent(script, env_id="Pendulum-v1"):
    module = importlib.import_module(script)
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id)])
    agent = module.Agent(envs, 0.5) if script.startswith("rpo") else module.Agent(envs)
    return module, agent


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_evaluation_uses_frozen_statistics_and_raw_returns(script):
    """Test that evaluating the PPO / RPO policy feeds the network inputs normalised with the training statistics,
    does not update those statistics, and reports the environment's raw returns."""
    _, agent = ppo_agent(script)
    agent.obs_rms.update(np.random.default_rng(0).normal([0.5, -0.2, 3.0], [0.1, 0.3, 2.0], size=(500, 3)))
    before = {k: v.clone() for k, v in agent.state_dict().items() if "rms" in k}
    seen = []
    agent.actor_mean[0].register_forward_hook(lambda m, inp, out: seen.append(inp[0].clone()))

    @torch.no_grad()
    def policy(x):  # as in the script
        return agent.actor_mean(agent.normalize(x)).numpy().clip(-2.0, 2.0)

    result = experiment.evaluate(policy, "Pendulum-v1", confounding.Confounder("none"), episodes=1, seed=0)
    for k, v in agent.state_dict().items():
        if "rms" in k:
            torch.testing.assert_close(v, before[k])
    # replay the same episode by hand: inputs are (obs - mean) / sqrt(var + 1e-8) clipped, rewards raw
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0 + experiment.EVAL_SEED_OFFSET)
    mean, var = agent.obs_rms.mean.numpy(), agent.obs_rms.var.numpy()
    np.testing.assert_allclose(seen[0].numpy()[0], np.clip((obs - mean) / np.sqrt(var + 1e-8), -10, 10), rtol=1e-5)
    total, done = 0.0, False
    while not done:
        obs, r, terminated, truncated, _ = env.step(policy(obs[None])[0])
        total, done = total + r, terminated or truncated
    assert result["returns"] == [pytest.approx(total)]
    assert total < -10  # Pendulum's raw scale, not a normalised one


@pytest.mark.parametrize("script", ["ppo_continuous_action.py", "rpo_continuous_action.py"])
def test_saved_model_restores_normalisation_statistics(script, workdir):
    """Test that --save-model stores the observation statistics with the weights and loading restores them."""
    name = f"save_{script}"
    run_script(script, *TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--save-model", "--eval-frequency", "0",
               "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    _, agent = ppo_agent(Path(script).stem)
    fresh = agent.obs_rms.mean.clone()
    agent.load_state_dict(torch.load(workdir / summary["model_path"]))
    assert agent.obs_rms.count.item() == pytest.approx(summary["obs_rms"]["count"])
    assert agent.obs_rms.count.item() > 500  # every training step updated it: 512 steps and the first reset
    np.testing.assert_allclose(agent.obs_rms.mean.numpy(), summary["obs_rms"]["mean"])
    assert not torch.equal(agent.obs_rms.mean, fresh)


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_running_statistics_are_those_of_every_row_seen(script):
    """Test the running mean and variance (Chan et al.'s parallel update, gymnasium's NormalizeObservation's): after
    batches of different sizes, per-dimension means and population variances of all rows with the prior of count
    1e-4 at mean 0 and variance 1, in float64, and a scalar statistic (the returns') from a 1-D batch."""
    module = importlib.import_module(script)
    rms, rets = module.RunningMeanStd((3,)), module.RunningMeanStd(())
    rng = np.random.default_rng(0)
    batches = [rng.normal([5.0, -2.0, 0.0], [1.0, 3.0, 0.1], size=(n, 3)).astype(np.float32) for n in (7, 50, 1)]
    for b in batches:
        rms.update(b)
        rets.update(b[:, 0])
    x, eps = np.concatenate(batches).astype(np.float64), 1e-4
    n = len(x)
    mean = x.sum(0) / (n + eps)
    var = (eps + n * x.var(0) + x.mean(0) ** 2 * eps * n / (n + eps)) / (n + eps)
    assert all(t.dtype == torch.float64 for t in (rms.mean, rms.var, rms.count))
    assert rms.count.item() == pytest.approx(n + eps, rel=1e-12) and rets.count.item() == pytest.approx(n + eps)
    np.testing.assert_allclose(rms.mean.numpy(), mean, rtol=1e-10)
    np.testing.assert_allclose(rms.var.numpy(), var, rtol=1e-10)
    assert rets.mean.shape == () and rets.mean.item() == pytest.approx(mean[0], rel=1e-10)
    assert rets.var.item() == pytest.approx(var[0], rel=1e-10)


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_normalize_standardises_with_the_statistics_and_clips_at_10(script):
    """Test the network's input: (x - mean) / sqrt(var + 1e-8) per dimension, clipped to [-10, 10] (CleanRL's
    NormalizeObservation with TransformObservation's clip), finite where a dimension never varied (var 0), float32;
    and that the return statistics, scalar, are saved with the agent (its state_dict)."""
    module, agent = ppo_agent(script)  # Pendulum: 3-dimensional observations
    agent.obs_rms.mean.copy_(torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    agent.obs_rms.var.copy_(torch.tensor([4.0, 0.25, 0.0], dtype=torch.float64))
    x = np.array([[2.0, -2.5, 0.5], [30.0, -10.0, 0.5 + 1e-9], [-30.0, 4.0, 0.5 - 1e-2]], np.float32)
    out = agent.normalize(x)
    expected = ((x.astype(np.float64) - [1.0, -2.0, 0.5]) / np.sqrt(np.array([4.0, 0.25, 0.0]) + 1e-8)).clip(-10, 10)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-6)
    assert out[1, 0] == 10.0 and out[1, 1] == -10.0 and out[2, 0] == -10.0 and out[2, 2] == -10.0
    assert out[0].tolist() == pytest.approx([0.5, -1.0, 0.0])
    assert agent.state_dict()["return_rms.mean"].shape == () and "return_rms.var" in agent.state_dict()


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_agent_is_cleanrls_with_its_initialisation(script):
    """Test CleanRL's PPO agent: critic and actor mean obs-64-64-out with tanh, orthogonal weights of gain sqrt 2, 1
    for the value head and 0.01 for the mean head, zero biases, a state-independent log std of zeros (1, |A|); the
    value is the critic's, log-probability and entropy the diagonal Gaussian's, and RPO's update-time draw perturbs
    the mean by U(-alpha, alpha) (Rahman and Xue 2022)."""
    module, agent = ppo_agent(script, "Hopper-v4")  # 11-dimensional states, 3-dimensional actions
    for net, gains, outs in ((agent.critic, [2 ** 0.5, 2 ** 0.5, 1.0], [64, 64, 1]),
                             (agent.actor_mean, [2 ** 0.5, 2 ** 0.5, 0.01], [64, 64, 3])):
        linear = [m for m in net if isinstance(m, torch.nn.Linear)]
        assert [type(m) for m in net] == [torch.nn.Linear, torch.nn.Tanh] * 2 + [torch.nn.Linear]
        assert [(m.in_features, m.out_features) for m in linear] == list(zip([11, 64, 64], outs))
        for m, gain in zip(linear, gains):
            w = m.weight.detach()
            gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
            torch.testing.assert_close(gram, gain ** 2 * torch.eye(min(w.shape)), atol=1e-5 * gain ** 2, rtol=0)
            assert torch.all(m.bias == 0)
    assert agent.actor_logstd.shape == (1, 3) and torch.all(agent.actor_logstd == 0)
    agent.actor_logstd.data.fill_(-0.5)
    x = torch.randn(5, 11, generator=torch.Generator().manual_seed(0))
    action, logprob, entropy, value = agent.get_action_and_value(x)
    dist = torch.distributions.Normal(agent.actor_mean(x), torch.full((5, 3), np.exp(-0.5)))
    torch.testing.assert_close(value, agent.critic(x))
    torch.testing.assert_close(logprob, dist.log_prob(action).sum(1))
    torch.testing.assert_close(entropy, dist.entropy().sum(1))
    torch.manual_seed(1)
    _, logprob, _, _ = agent.get_action_and_value(x, action)
    if script.startswith("rpo"):
        torch.manual_seed(1)
        z = torch.empty(5, 3).uniform_(-0.5, 0.5)
        dist = torch.distributions.Normal(agent.actor_mean(x) + z, torch.full((5, 3), np.exp(-0.5)))
    torch.testing.assert_close(logprob, dist.log_prob(action).sum(1))
