"""DoSAC's estimator on a linear-Gaussian model with a closed form (method notes, section 6), its replay buffer, and
smoke runs of every z source, K and backdoor action."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import confounding
import dosac_continuous_action as dosac
from conftest import TINY, assert_eval_finite, env_spaces, read_summary, run_script


def fit_reconstructor(n=20000, steps=3000, seed=0):
    """Data z ~ N(0, I_2), s = z1 + z2 + 0.5 e; returns s, z and a Reconstructor p_phi(z | s) fit by NLL."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, 2, generator=g)
    s = z.sum(1, keepdim=True) + 0.5 * torch.randn(n, 1, generator=g)
    torch.manual_seed(seed)
    recon = dosac.Reconstructor(env_spaces(1, gym.spaces.Box(-1.0, 1.0, (1,))), hidden_dim=64)
    opt = torch.optim.Adam(recon.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1.0 if i < steps * 2 // 3 else 0.1)
    for _ in range(steps):
        idx = torch.randint(0, n, (1024,), generator=g)
        loss = recon.nll(s[idx], z[idx], torch.ones(1024))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return s, z, recon


@pytest.fixture(scope="module")
def linear_gaussian():
    s, z, recon = fit_reconstructor()
    rb = dosac.ReplayBuffer(len(s), 1, 1, torch.device("cpu"), seed=0)
    # the buffer holds the real pasts: z = (s_{t-1}, a_{t-1}) = (z1, z2)
    rb.add(s.numpy(), s.numpy(), np.zeros((len(s), 1)), np.zeros(len(s)), np.zeros(len(s)),
           z[:, :1].numpy(), z[:, 1:].numpy(), np.ones(len(s)))
    return s, recon, rb


@pytest.mark.parametrize(
    "z_source, slope, variance",
    [("recon_self", 0.944, 0.646), ("recon_shuffled", 0.5, 1.09), ("buffer", 0.5, 1.09)],
)
def test_closed_form_mixture_moments(linear_gaussian, z_source, slope, variance):
    """Test that mixing a = 0.5 s + z2 + 0.3 e' over z from each source gives the closed-form slope and variance:
    recon_self the observational p(a | s) (flaw P1), recon_shuffled and buffer the interventional p(a | do(s))."""
    s, recon, rb = linear_gaussian
    torch.manual_seed(1)
    states = s[:10000]
    z = dosac.sample_z(z_source, recon, rb, states, 1)[0]  # (B, 2)
    a = 0.5 * states[:, 0] + z[:, 1] + 0.3 * torch.randn(len(states))
    fit_slope, intercept = np.polyfit(states[:, 0].numpy(), a.numpy(), 1)
    residual_var = float(np.var(a.numpy() - fit_slope * states[:, 0].numpy() - intercept))
    # standard errors at n = 10000: slope about 0.007, variance about 0.015; the rest is the fit of p_phi
    assert abs(fit_slope - slope) < 0.05, fit_slope
    assert abs(residual_var - variance) < 0.06, residual_var


def test_reconstructor_recovers_posterior(linear_gaussian):
    """Test that the NLL fit of p_phi(z | s) gives E[z_k | s] = s / 2.25 and Var(z_k | s) = 1 - 1 / 2.25
    within one standard deviation of s (1.5), where the data are dense."""
    s, recon, _ = linear_gaussian
    with torch.no_grad():
        mean, log_std = recon(torch.linspace(-1.5, 1.5, 7)[:, None])
    np.testing.assert_allclose(mean.numpy(), np.repeat(np.linspace(-1.5, 1.5, 7)[:, None] / 2.25, 2, 1), atol=0.08)
    variance = log_std.exp().pow(2).numpy()
    # a flexible fit of 20k samples wiggles pointwise by about 10%; on average over the grid it is tight
    np.testing.assert_allclose(variance, 1 - 1 / 2.25, atol=0.1)
    assert abs(variance.mean() - (1 - 1 / 2.25)) < 0.03


def test_k_sample_log_density_approaches_closed_form_from_above():
    """Test that with z ~ N(0,1), a | z ~ N(2z, 0.25) the (K+1)-sample estimate of E log pi(a) decreases with K
    toward the true -2.143 and stays above it (method notes: about -0.73, -1.98, -2.09 for K = 0, 16, 64)."""
    g = torch.Generator().manual_seed(0)
    n = 20000
    true = -0.5 * np.log(2 * np.pi * 4.25) - 0.5
    z0 = torch.randn(n, generator=g)
    a = 2 * z0 + 0.5 * torch.randn(n, generator=g)
    estimates = {}
    for k in (0, 4, 16, 64):
        zs = torch.cat([z0[None], torch.randn(k, n, generator=g)])  # (K+1, B), z_0 the generating sample
        log_probs = torch.distributions.Normal(2 * zs, 0.5).log_prob(a)  # (K+1, B)
        estimates[k] = float(dosac.mixture_log_prob(log_probs).mean())
    assert abs(estimates[0] - (-0.726)) < 0.03
    assert estimates[0] > estimates[4] > estimates[16] > estimates[64] > true
    assert abs(estimates[16] - (-1.98)) < 0.05 and abs(estimates[64] - (-2.09)) < 0.04


def test_actor_extra_z_matches_mixture_formula():
    """Test that InterventionalActor.get_action's K-sample log-density is the mixture over its own Gaussians."""
    torch.manual_seed(0)
    actor = dosac.InterventionalActor(env_spaces(3, gym.spaces.Box(-2.0, 2.0, (2,))), hidden_dim=16)
    obs, z0, extra = torch.randn(5, 3), torch.randn(5, 5), torch.randn(4, 5, 5)
    torch.manual_seed(1)
    action, log_pi, _ = actor.get_action(obs, z0, extra)
    x_t = torch.atanh((action / 2.0).clamp(-1 + 1e-6, 1 - 1e-6))
    zs = torch.cat([z0[None], extra])
    mean, log_std = actor(obs.expand(5, 5, 3), zs)
    lp = torch.distributions.Normal(mean, log_std.exp()).log_prob(x_t).sum(-1)
    expected = torch.logsumexp(lp, 0) - np.log(5) - torch.log(2.0 * (1 - torch.tanh(x_t) ** 2) + 1e-6).sum(-1)
    torch.testing.assert_close(log_pi[:, 0], expected, rtol=1e-4, atol=1e-4)


class CountingEnv(gym.Env):
    """obs = a unique id (env, episode, t); episodes terminate after a varying number of steps."""

    def __init__(self, index):
        self.index, self.episode, self.t = index, -1, 0
        self.observation_space = gym.spaces.Box(-1e6, 1e6, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1e5, 1e5, (1,), np.float32)

    def obs(self):
        return np.array([self.index * 10000 + self.episode * 100 + self.t], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self.obs(), {}

    def step(self, action):
        self.t += 1
        return self.obs(), 0.0, self.t >= 2 + (self.episode + self.index) % 5, False, {}


def test_replay_buffer_past_across_autoresets():
    """Test that each stored transition's previous (s, a) is the true one and episode starts are masked, with three
    envs under SAME_STEP autoreset, terminations and time-limit truncations."""
    envs = gym.vector.SyncVectorEnv(
        [lambda i=i: gym.wrappers.TimeLimit(CountingEnv(i), max_episode_steps=4) for i in range(3)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    rb = dosac.ReplayBuffer(1000, 1, 1, torch.device("cpu"), seed=0)
    scale = 1e5
    obs, _ = envs.reset(seed=0)
    prev_obs, prev_actions, has_prev = obs.copy(), np.zeros((3, 1), np.float32), np.zeros(3, np.float32)
    for _ in range(60):
        actions = obs + 0.5  # the action taken in a state is recognisable from it
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        rb.add(obs, next_obs, actions, rewards, terminations, prev_obs, prev_actions, has_prev)
        prev_obs, prev_actions, has_prev = dosac.next_past(obs, next_obs, actions / scale, terminations, truncations)
        obs = next_obs
    n = rb.pos
    t = rb.obs[:n, 0] % 100
    starts = t == 0
    assert starts.sum() > 10 and (~starts).sum() > 10
    np.testing.assert_array_equal(rb.has_prev[:n, 0], (~starts).astype(np.float32))
    np.testing.assert_array_equal(rb.prev_obs[:n, 0][~starts], rb.obs[:n, 0][~starts] - 1)
    np.testing.assert_allclose(rb.prev_actions[:n, 0][~starts] * scale, rb.obs[:n, 0][~starts] - 0.5, rtol=1e-6)
    np.testing.assert_array_equal(rb.prev_obs[:n, 0][starts], rb.obs[:n, 0][starts])
    np.testing.assert_array_equal(rb.prev_actions[:n, 0][starts], 0.0)
    past = rb.sample_past(500).numpy()  # (s_{t-1}, a_{t-1} / scale) of rows with a past only
    np.testing.assert_allclose(past[:, 1] * scale, past[:, 0] + 0.5, rtol=1e-6)


def test_reconstructor_log_std_spans_its_range():
    """Test that p_phi's log std is squashed onto [LOG_STD_MIN, LOG_STD_MAX]: the midpoint at a zero pre-activation,
    the bounds at saturation."""
    recon = dosac.Reconstructor(env_spaces(3, gym.spaces.Box(-1.0, 1.0, (2,))), hidden_dim=8)
    lo, hi = dosac.LOG_STD_MIN, dosac.LOG_STD_MAX
    for pre, expected in ((0.0, (lo + hi) / 2), (50.0, hi), (-50.0, lo)):
        with torch.no_grad():
            recon.fc_logstd.weight.zero_()
            recon.fc_logstd.bias.fill_(pre)
            _, log_std = recon(torch.randn(4, 3))
        torch.testing.assert_close(log_std, torch.full((4, 5), float(expected)))


def test_sample_obs_draws_filled_rows_from_the_stream_given():
    """Test that the states behind z ~ p(s~) (recon_shuffled) come from filled rows only, the generator passed
    deciding them and leaving the buffer's own stream where it was, as resuming needs."""
    rb = dosac.ReplayBuffer(10, 1, 1, torch.device("cpu"), seed=0)
    for t in (1, 2, 3):
        rb.add(np.array([[t]], np.float32), np.array([[t + 1]], np.float32), np.zeros((1, 1)), np.zeros(1),
               np.zeros(1), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1))
    s = rb.sample_obs(200)
    assert s.shape == (200, 1) and set(s[:, 0].tolist()) == {1.0, 2.0, 3.0}
    state = rb.rng.bit_generator.state
    drawn = rb.sample_obs(5, np.random.default_rng(7))
    np.testing.assert_array_equal(drawn.numpy(), rb.obs[np.random.default_rng(7).integers(0, 3, size=5)])
    assert rb.rng.bit_generator.state == state


def test_sample_past_draws_uniformly_from_rows_with_a_past():
    """Test that the real past z (z source buffer) is drawn uniformly over the rows that have one, each draw of the
    rejection sampler independent (half the rows are episode starts here), and that sample_z's buffer source gives
    these rows, n per state, and never the reconstructor's draws; and the reconstructor's sources' draws on
    states of more than one dimension, on the state itself or on the buffer's."""
    rb = dosac.ReplayBuffer(10, 1, 1, torch.device("cpu"), seed=0)
    for t in range(10):
        rb.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1),
               np.array([[t]], np.float32), np.array([[-t]], np.float32), np.array([(t + 1) % 2]))
    z = rb.sample_past(4000).numpy()
    assert z.shape == (4000, 2) and np.array_equal(z[:, 1], -z[:, 0])
    rows, counts = np.unique(z[:, 0], return_counts=True)
    assert rows.tolist() == [0, 2, 4, 6, 8]  # the first row among them
    np.testing.assert_allclose(counts / 4000, 0.2, atol=0.03)
    recon = dosac.Reconstructor(env_spaces(1, gym.spaces.Box(-1.0, 1.0, (1,))), hidden_dim=8)
    z = dosac.sample_z("buffer", recon, rb, torch.zeros(6, 1), 3)
    assert z.shape == (3, 6, 2) and set(z[..., 0].flatten().tolist()) <= {0, 2, 4, 6, 8}
    assert torch.equal(z[..., 1], -z[..., 0])
    # the reconstructor's sources on 3-D states: n draws a state, each of z_dim = 3 + 1; recon_shuffled's states are
    # the buffer's, drawn with the given generator
    rb3 = dosac.ReplayBuffer(10, 3, 1, torch.device("cpu"), seed=0)
    for t in range(10):
        rb3.add(np.full((1, 3), t, np.float32), np.zeros((1, 3)), np.zeros((1, 1)), np.zeros(1), np.zeros(1),
                np.zeros((1, 3)), np.zeros((1, 1)), np.ones(1))
    recon3 = dosac.Reconstructor(env_spaces(3, gym.spaces.Box(-1.0, 1.0, (1,))), hidden_dim=8)
    obs3 = torch.randn(6, 3)
    for z_source in ("recon_self", "recon_shuffled"):
        z = dosac.sample_z(z_source, recon3, rb3, obs3, 2, np.random.default_rng(5), torch.Generator().manual_seed(5))
        states = obs3.expand(2, 6, 3) if z_source == "recon_self" else \
            rb3.sample_obs(12, np.random.default_rng(5)).view(2, 6, 3)
        assert z.shape == (2, 6, 4)
        torch.testing.assert_close(z, recon3.sample(states, torch.Generator().manual_seed(5)))


SMOKE = [
    ("Hopper-v4", "recon_self", 4, "executed"),
    ("Hopper-v4", "recon_shuffled", 0, "nominal"),
    ("Hopper-v4", "buffer", 4, "nominal"),
    ("ConfoundedLQ-v0", "recon_self", 0, "executed"),
    ("ConfoundedLQ-v0", "recon_shuffled", 4, "executed"),
    ("ConfoundedLQ-v0", "buffer", 0, "nominal"),
]


@pytest.mark.parametrize("env_id, z_source, k, backdoor", SMOKE)
def test_dosac_variants_smoke(env_id, z_source, k, backdoor, workdir):
    """Test that every z source, K in {0, 4} and both backdoor actions train, evaluate and summarise, on MuJoCo and
    on the known-answer env (whose summary carries k_hat, k_do, k_obs, lambda and the closed forms)."""
    name = f"dosac_{env_id}_{z_source}_{k}_{backdoor}"
    flags = ["--confounder", "ar1", "--confounder-std", "0.5"] if env_id.startswith("Confounded") else []
    run_script("dosac_continuous_action.py", *TINY, *flags, "--env-id", env_id, "--z-source", z_source,
               "--n-pseudo-past", k, "--backdoor-action", backdoor, "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    assert_eval_finite(summary)
    if env_id.startswith("Confounded"):
        lq = summary["lq"]
        assert lq["k_do"] == 1.0 and lq["rho"] == 0.8 and lq["sigma"] == 0.5
        for key in ("k_hat", "k_obs", "data_slope", "lambda", "k_critic", "lambda_critic"):
            assert np.isfinite(lq[key]), key
        assert lq["lambda"] == pytest.approx(confounding.lq_lambda(lq["k_hat"], 1.0, lq["k_obs"]))
        for case, rho, sigma in (("clean", 0.0, 0.0), ("rho", 0.8, 0.5), ("minus_rho", -0.8, 0.5)):
            assert np.isfinite(lq["eval"][case]["mean"])
            closed = lq["eval"][case]["closed_form"]
            if abs(1.0 - lq["k_hat"]) < 1.0:  # a stabilising gain: the exact 50-step return of gain k_hat
                assert closed == pytest.approx(confounding.lq_return(lq["k_hat"], rho, 1.0, sigma, 0.0))
            else:
                assert np.isnan(closed)
        assert [p["step"] for p in summary["eval"]["periodic"]] == [250, 500]
        assert all(np.isfinite(p["k_hat"]) and np.isfinite(p["k_critic"]) for p in summary["eval"]["periodic"])


class LinearActor:
    """A stand-in actor whose deterministic action tanh(mean) x scale + bias is 0.5 s + z2 (the closed-form model's a
    without noise): its mean is atanh((0.5 s + z2) / scale), the scale wide enough for every value here."""
    action_scale, action_bias = torch.tensor([10.0]), torch.tensor([0.0])

    def __call__(self, x, z):
        return torch.atanh((0.5 * x[:, :1] + z[:, 1:2]) / self.action_scale), None


@pytest.mark.parametrize("z_source, slope", [("recon_self", 0.944), ("recon_shuffled", 0.5), ("buffer", 0.5)])
def test_deterministic_action_draws_z_as_training_does(linear_gaussian, z_source, slope):
    """Test that the evaluation's deterministic action uses z = E_phi[z | s] in paper mode (observational slope) and,
    in the marginal z sources, an average over draws of z independent of s (interventional slope 0.5), the same draws
    at every call and without touching the buffer's own generator."""
    s, recon, rb = linear_gaussian
    grid = torch.linspace(-1.5, 1.5, 31)[:, None]
    before = rb.rng.bit_generator.state
    actions = dosac.deterministic_action(LinearActor(), recon, rb, grid, z_source, 64, seed=1)
    fit = np.polyfit(grid[:, 0].numpy(), actions[:, 0].numpy(), 1)[0]
    assert abs(fit - slope) < (0.06 if z_source == "recon_self" else 1e-5), fit
    assert rb.rng.bit_generator.state == before
    again = dosac.deterministic_action(LinearActor(), recon, rb, grid.flip(0), z_source, 64, seed=1)
    torch.testing.assert_close(again.flip(0), actions)  # a fixed function of the state: same draws every call
