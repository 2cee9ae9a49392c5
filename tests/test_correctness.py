"""Defects found in review, each pinned by a test on the scripts' own code: what is learned, stored, bootstrapped
and evaluated."""
import importlib
import os
import subprocess
import sys
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import checkpoints
import confounding
import experiment
from conftest import env_spaces, last_scalar, read_summary, run_script

OFF_POLICY = ["sac_continuous_action.py", "dosac_continuous_action.py", "td3_continuous_action.py",
              "ddpg_continuous_action.py", "ace_continuous_action.py"]
# one-step episodes of reward 1 at gamma 0.5: Q -> 1 / (1 - gamma) = 2 if the time limit bootstraps, 1 if a
# termination; fast critics (lr 1e-2, tau 0.1) and no entropy bonus, so the value is reached in 600 updates
BOOTSTRAP_FLAGS = ["--total-timesteps", "700", "--learning-starts", "100", "--batch-size", "32", "--gamma", "0.5",
                   "--tau", "0.1", "--buffer-size", "1000", "--confounder", "none", "--eval-frequency", "0",
                   "--eval-episodes", "1"]
SCRIPT_FLAGS = {
    "sac_continuous_action.py": ["--q-lr", "1e-2", "--no-autotune", "--alpha", "0", "--hidden-dim", "32"],
    "dosac_continuous_action.py": ["--q-lr", "1e-2", "--no-autotune", "--alpha", "0", "--hidden-dim", "32"],
    "ace_continuous_action.py": ["--q-lr", "1e-2", "--no-autotune", "--alpha", "0", "--hidden-dim", "32",
                                 "--causal-method", "sink_lasso"],
    "td3_continuous_action.py": ["--learning-rate", "1e-2"],
    "ddpg_continuous_action.py": ["--learning-rate", "1e-2"],
}


@pytest.mark.parametrize("script", OFF_POLICY)
def test_time_limit_bootstraps_and_termination_does_not(script, toy_envs, workdir):
    """Test, on each off-policy script as a user runs it, that the critic learns Q = r / (1 - gamma) = 2 when every
    episode is cut by a time limit (the target bootstraps) and Q = r = 1 when every episode terminates."""
    values = {}
    for env_id in ("Truncated-v0", "Terminated-v0"):
        name = f"bootstrap_{env_id}_{script}"
        run_script(script, *BOOTSTRAP_FLAGS, *SCRIPT_FLAGS[script], "--env-id", f"toy_envs:{env_id}",
                   "--run-name", name, cwd=workdir, path=[toy_envs])
        values[env_id] = last_scalar(workdir, name, "losses/qf1_values")
    assert values["Truncated-v0"] == pytest.approx(2.0, abs=0.2), values
    assert values["Terminated-v0"] == pytest.approx(1.0, abs=0.1), values


def test_custom_env_id_from_a_users_module(toy_envs, workdir):
    """Test that an id written module:Env-v0 (gym.make imports the module) passes the bad-input check and trains."""
    run_script("sac_continuous_action.py", *BOOTSTRAP_FLAGS[:4], "--batch-size", "16", "--confounder", "iid",
               "--eval-episodes", "1", "--env-id", "toy_envs:Truncated-v0", "--run-name", "custom", cwd=workdir,
               path=[toy_envs])
    summary = read_summary(workdir, "custom")
    assert summary["eval"]["clean"]["returns"] == [1.0] and summary["args"]["env_id"] == "toy_envs:Truncated-v0"
    proc = run_script("sac_continuous_action.py", "--env-id", "no_such_module:Env-v0", cwd=workdir, check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("error: --env-id 'no_such_module:Env-v0' is not a gymnasium")


class Recorder(gym.Env):
    """Records every action it receives; reward -|a|^2 (a control cost on the action as given, as MuJoCo's)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(np.array([-1.0, -0.5], np.float32), np.array([1.0, 0.5], np.float32))
    received = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        Recorder.received.append(np.array(action))
        return np.zeros(2, np.float32), -float(np.sum(np.square(action))), False, False, {}


gym.register("RecorderTest-v0", entry_point=Recorder, max_episode_steps=4)


@pytest.mark.parametrize("kind", ["none", "iid"])
def test_evaluate_clips_every_policy_to_the_action_box(kind):
    """Test that evaluate sends the env no action outside its box, whatever the policy returns (PPO's mean action is
    unbounded), so the clean and the confounded evaluation charge the same control cost."""
    Recorder.received.clear()
    out = experiment.evaluate(lambda x: np.array([[5.0, -3.0]]), "RecorderTest-v0", confounding.Confounder(kind, std=0.1),
                               episodes=2, seed=0)
    sent = np.array(Recorder.received)
    assert len(sent) == 8 and np.all(np.abs(sent[:, 0]) <= 1.0) and np.all(np.abs(sent[:, 1]) <= 0.5)
    if kind == "none":
        np.testing.assert_array_equal(sent, np.tile([1.0, -0.5], (8, 1)))
        assert out["returns"] == [pytest.approx(-4 * 1.25)] * 2
    assert out["lengths"] == [4, 4] and out["mean"] == pytest.approx(np.mean(out["returns"]))
    assert out["std"] == pytest.approx(np.std(out["returns"]))


@pytest.mark.parametrize("script", ["td3_continuous_action", "ddpg_continuous_action"])
def test_exploration_noise_is_drawn_per_env(script):
    """Test that TD3 / DDPG draw an independent exploration noise for each env and dimension, of the given scale."""
    module = importlib.import_module(script)
    torch.manual_seed(0)
    scale = torch.tensor([0.1, 0.5])
    noisy = module.add_exploration_noise(torch.zeros(4000, 2), scale)
    assert not torch.equal(noisy[0], noisy[1])
    torch.testing.assert_close(noisy.std(0), scale, rtol=0.05, atol=0.0)
    assert abs(float(torch.corrcoef(noisy.T)[0, 1])) < 0.05


@pytest.mark.parametrize("script", ["ppo_continuous_action", "rpo_continuous_action"])
def test_reward_normalisation_return_follows_gymnasium(script):
    """Test that the running return behind reward normalisation is gymnasium's NormalizeReward one:
    returns * gamma * (1 - terminated) + r, so a truncation does not reset it and a termination does."""
    running_return = importlib.import_module(script).running_return
    returns = np.array([2.0, 2.0, 2.0])
    out = running_return(returns, np.array([1.0, 1.0, 1.0]), np.array([False, True, False]), 0.5)
    np.testing.assert_allclose(out, [2.0, 1.0, 2.0])
    wrapper = gym.wrappers.vector.NormalizeReward(gym.make_vec("Pendulum-v1", 1), gamma=0.5)
    wrapper.reset(seed=0)
    for _ in range(3):
        wrapper.step(np.zeros((1, 1), np.float32))
    # gymnasium's own accumulator after three steps of Pendulum matches ours fed the same rewards
    env = gym.make_vec("Pendulum-v1", 1)
    env.reset(seed=0)
    ours = np.zeros(1)
    for _ in range(3):
        _, r, term, _, _ = env.step(np.zeros((1, 1), np.float32))
        ours = running_return(ours, r, term, 0.5)
    np.testing.assert_allclose(ours, wrapper.accumulated_reward)


def _dead_pid():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_checkpointer_removes_orphaned_temporary_files(tmp_path):
    """Test that a Checkpointer removes the temporary files of dead processes, and keeps a live one's (the live
    process untouched: the check sends no signal) and others; remove_orphans returns what it removed."""
    run_dir = tmp_path / "runs" / "r"
    run_dir.mkdir(parents=True)
    # the live process takes SIGHUP's default action (a run under nohup passes SIG_IGN down), then says it is ready
    live = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGHUP, signal.SIG_DFL); "
                             "print('ready', flush=True); time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline() == "ready\n"
        dead = _dead_pid()
        names = [f"checkpoint.pt.tmp{dead}", f"checkpoint.pt.sum.tmp{dead}", f"summary.json.tmp{dead}",
                 f"checkpoint.pt.tmp{live.pid}", "notes.tmp123", "checkpoint.pt", "checkpoint.pt.tmpx1"]
        for n in names:
            (run_dir / n).write_text("x")
        args = SimpleNamespace(checkpoint_frequency=0)
        ckpt = checkpoints.Checkpointer(str(run_dir), args, "sac_continuous_action.py")
        assert sorted(os.listdir(run_dir)) == sorted(names[3:])
        assert ckpt.remove_orphans() == []
        with pytest.raises(subprocess.TimeoutExpired):  # still running a second later
            live.wait(timeout=1)
        (run_dir / f"summary.json.tmp{dead}").write_text("x")
        assert ckpt.remove_orphans() == [f"summary.json.tmp{dead}"]
    finally:
        live.kill()
        live.wait()
        live.stdout.close()


def test_no_stray_files_tracked():
    """Test that git tracks no temporary file or folder (a killed benchmark once left tmp*/checkpoint.pt.tmp*)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip("not a git checkout")
    stray = [f for f in proc.stdout.splitlines() if ".tmp" in f or f.split("/")[0].startswith("tmp")]
    assert stray == []


def test_clean_and_confounded_evaluations_start_from_the_same_states():
    """Test that evaluation episode i starts from the same state clean and confounded (seed + 10000 + i for both)."""
    starts = {}
    for kind in ("none", "ar1"):
        seen = []
        experiment.evaluate(lambda x: seen.append(x.copy()) or np.zeros((1, 1)), "Pendulum-v1",
                             confounding.Confounder(kind, std=0.5, rho=0.5), episodes=3, seed=7)
        starts[kind] = np.concatenate(seen[::200])  # Pendulum's episodes last 200 steps
    np.testing.assert_array_equal(starts["none"], starts["ar1"])
    assert len(np.unique(starts["none"][:, 0])) == 3  # and the episodes differ from each other


@pytest.mark.parametrize("script", ["ppo_continuous_action.py", "rpo_continuous_action.py"])
def test_on_policy_time_limit_bootstraps_unless_told_not_to(script, toy_envs, workdir, monkeypatch):
    """Test, on PPO and RPO as a user runs them, that the value of a state whose every episode a time limit cuts
    after one step learns r / (1 - gamma) = 2 r (the script adds gamma V(s_T) to the last reward), and r with
    --no-bootstrap-truncation (CleanRL's behaviour); r is the normalised reward, the same in both runs. Eight
    rollouts reach a ratio of 2.014 (16 reached 2.0003, four 1.864), well inside the 15%."""
    monkeypatch.syspath_prepend(str(toy_envs))
    values = {}
    for flag in ("--bootstrap-truncation", "--no-bootstrap-truncation"):
        name = f"ppo_bootstrap_{flag}_{script}"
        run_script(script, "--env-id", "toy_envs:Truncated-v0", "--confounder", "none", "--total-timesteps", "1024",
                   "--num-steps", "128", "--num-minibatches", "2", "--update-epochs", "4", "--learning-rate", "0.01",
                   "--gamma", "0.5", "--no-clip-vloss", "--eval-frequency", "0", "--eval-episodes", "1", flag,
                   "--save-model", "--run-name", name, cwd=workdir, path=[toy_envs])
        summary = read_summary(workdir, name)
        module = importlib.import_module(script[:-3])
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("toy_envs:Truncated-v0")])
        agent = module.Agent(envs, 0.5) if script.startswith("rpo") else module.Agent(envs)
        agent.load_state_dict(torch.load(workdir / summary["model_path"]))
        with torch.no_grad():
            values[flag] = float(agent.get_value(agent.normalize(np.zeros((1, 1), np.float32))))
    ratio = values["--bootstrap-truncation"] / values["--no-bootstrap-truncation"]
    assert ratio == pytest.approx(2.0, rel=0.15), values


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg", "ace", "dosac"])
def test_replay_buffer_stores_wraps_samples_and_restores(algo):
    """Test the off-policy scripts' own ReplayBuffer: each env's row lands in order, the ring wraps and marks itself
    full, sampling draws only filled rows, as the seed decides, and returns (obs, actions, next_obs, dones, rewards)
    row-aligned in (batch, dim) float32 shapes (DoSAC's with each row's past (s_{t-1}, a_{t-1}, has_prev)), the
    state_dict holds the filled rows only, and a round trip restores rows, position and the sampling stream."""
    module = importlib.import_module(f"{algo}_continuous_action")
    rb, twin, other = (module.ReplayBuffer(5, 2, 1, torch.device("cpu"), seed=s) for s in (0, 0, 1))

    past = algo == "dosac"

    def rows(t):  # row t: obs (t, -t), action t/10, next_obs (t + 1, -t - 1), reward 10 t, done t odd
        row = (np.array([[t, -t]], np.float32), np.array([[t + 1, -t - 1]], np.float32), np.array([[t / 10]]),
               np.array([10.0 * t]), np.array([t % 2 == 1]))
        # DoSAC's past: obs (t - 1, 1 - t), action (t - 1) / 10, has_prev t > 0
        return row + ((np.array([[t - 1, 1 - t]]), np.array([[(t - 1) / 10]]), np.array([t > 0])) if past else ())

    for t in range(3):
        for buffer in (rb, twin, other):
            buffer.add(*rows(t))
    assert (rb.pos, rb.full) == (3, False)
    assert all(len(v) == 3 for v in rb.state_dict()["arrays"].values())  # the filled rows only
    batch, same, another = rb.sample(7), twin.sample(7), other.sample(7)
    assert [tuple(x.shape) for x in batch] == [(7, 2), (7, 1), (7, 2), (7, 1), (7, 1)] + [(7, 2), (7, 1), (7, 1)] * past
    assert all(x.dtype == torch.float32 for x in batch)
    assert torch.equal(batch[0], same[0]) and not torch.equal(batch[0], another[0])  # the seed decides the draws
    obs, act, next_obs, dones, rew, *before = rb.sample(200)
    t = obs[:, 0]
    assert set(t.tolist()) == {0.0, 1.0, 2.0}  # only the filled rows
    torch.testing.assert_close(obs[:, 1], -t)
    torch.testing.assert_close(act[:, 0], t / 10)
    torch.testing.assert_close(next_obs[:, 0], t + 1)
    torch.testing.assert_close(rew[:, 0], 10 * t)
    torch.testing.assert_close(dones[:, 0], (t % 2 == 1).float())
    if past:
        torch.testing.assert_close(before[0], torch.stack([t - 1, 1 - t], 1))
        torch.testing.assert_close(before[1][:, 0], (t - 1) / 10)
        torch.testing.assert_close(before[2][:, 0], (t > 0).float())
    rb.add(*(np.concatenate(x) for x in zip(*[rows(t) for t in (3, 4, 5)])))  # three envs in one step: wraps
    assert (rb.pos, rb.full) == (1, True) and rb.obs[0, 0] == 5.0
    assert set(rb.sample(300)[0][:, 0].tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}
    copy = module.ReplayBuffer(5, 2, 1, torch.device("cpu"), seed=1)
    copy.load_state_dict(rb.state_dict())
    assert (copy.pos, copy.full) == (rb.pos, rb.full)
    for a, b in zip(copy.sample(50), rb.sample(50)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("algo", ["td3", "ddpg", "ace", "sac", "dosac"])
def test_actor_squashes_onto_an_asymmetric_box(algo):
    """Test that the actor's tanh output spans the action box [low, high] (low -1, 0; high 3, 2): the midpoint at a
    zero pre-activation, the bounds at saturation (SAC's, DoSAC's and ACE's: the deterministic action get_action
    returns); ACE's log std spans [LOG_STD_MIN, LOG_STD_MAX] the same way and its sampled action lies about its mean
    at the smallest std."""
    module = importlib.import_module(f"{algo}_continuous_action")
    low, high = np.array([-1.0, 0.0], np.float32), np.array([3.0, 2.0], np.float32)
    envs = env_spaces(3, gym.spaces.Box(low, high))
    actor = module.InterventionalActor(envs) if algo == "dosac" else module.Actor(envs)
    head = actor.fc_mu if algo in ("td3", "ddpg") else actor.fc_mean
    x = torch.randn(4, 3)
    outputs = {}
    for pre in (0.0, 50.0, -50.0):
        with torch.no_grad():
            head.weight.zero_()
            head.bias.copy_(torch.tensor([pre, -pre]))
            if algo == "ace":
                actor.fc_logstd.weight.zero_()
                actor.fc_logstd.bias.fill_(pre)
                action, _, mean = actor.get_action(x, torch.ones(2))
                _, log_std = actor(x)
                outputs[pre] = mean, log_std
            elif algo in ("sac", "dosac"):  # DoSAC's actor also reads a pseudo-past z
                z = (torch.randn(4, module.z_dim(envs)),) if algo == "dosac" else ()
                outputs[pre] = actor.get_action(x, *z)[2], None
            else:
                outputs[pre] = actor(x), None
    torch.testing.assert_close(outputs[0.0][0], torch.tensor([[1.0, 1.0]]).expand(4, 2))
    torch.testing.assert_close(outputs[50.0][0], torch.tensor([[3.0, 0.0]]).expand(4, 2))
    torch.testing.assert_close(outputs[-50.0][0], torch.tensor([[-1.0, 2.0]]).expand(4, 2))
    if algo == "ace":
        lo, hi = module.LOG_STD_MIN, module.LOG_STD_MAX
        for pre, expected in ((0.0, (lo + hi) / 2), (50.0, hi), (-50.0, lo)):
            torch.testing.assert_close(outputs[pre][1], torch.full((4, 2), float(expected)))
        assert (action - mean).abs().max() < 0.1 and torch.all(action >= torch.from_numpy(low))  # std e^-5


def test_bootstrap_noise_targets_the_next_action_as_executed_under_a_fresh_draw():
    """Test that --bootstrap-noise's target reads the target critics at clip(pi(s') + u') with pi's own log-density
    in the entropy term, that u' = 0 gives SAC's target at pi(s'), and that a u' past the box puts every next
    action on its bound."""
    import torch.nn.functional as F
    from test_history import critics_for

    import sac_continuous_action as sac

    g = torch.Generator().manual_seed(0)
    obs, next_obs = torch.randn(64, 3, generator=g), torch.randn(64, 3, generator=g)
    data = [obs, torch.rand(64, 1, generator=g) * 2 - 1, next_obs, torch.zeros(64, 1), torch.randn(64, 1, generator=g)]
    actor, qfs = critics_for(3, model_dim=0)
    eps, alpha, low, high = torch.randn(64, 1, generator=g), torch.tensor(0.2), torch.tensor([-1.0]), torch.tensor([1.0])

    def by_hand(u):
        with torch.no_grad():
            a, log_pi, _ = actor.get_action(next_obs, eps)
            a = torch.clamp(a + u, low, high)
            target = data[4].view(-1) + 0.99 * (torch.min(qfs[2](next_obs, a), qfs[3](next_obs, a)).view(-1)
                                                 - alpha * log_pi.view(-1))
        return F.mse_loss(qfs[0](obs, data[1]).view(-1), target)

    plain = sac.critic_loss(actor, *qfs, alpha, 0.99, *data, eps)
    zero = sac.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, 0.0, 0, torch.zeros(64, 1), low, high)
    assert torch.allclose(zero[1], plain[1]) and torch.allclose(plain[1], by_hand(0.0))
    u = 0.5 * torch.randn(64, 1, generator=g)
    noisy = sac.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, 0.0, 0, u, low, high)
    assert torch.allclose(noisy[1], by_hand(u)) and not torch.allclose(noisy[1], plain[1])
    past = sac.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, 0.0, 0, torch.full((64, 1), 5.0), low, high)
    assert torch.allclose(past[1], by_hand(5.0))
    unclipped = sac.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, 0.0, 0, torch.full((64, 1), 5.0))
    assert not torch.allclose(unclipped[1], past[1])  # no bounds (an unclipped confounder): the sum as it is


BOOT_FLAGS = ["--env-id", "Hopper-v4", "--learning-starts", "200", "--batch-size", "32", "--confounder-std", "0.5",
              "--critic-action", "executed", "--eval-frequency", "0", "--eval-episodes", "1"]


@pytest.mark.parametrize("confounder", ["iid", "ar1"])
def test_bootstrap_noise_run_draws_the_next_noise(confounder, workdir):
    """Test that an oracle run with --bootstrap-noise trains (under the env's clipping, on Hopper) to other numbers
    than the same run without it, and repeats its own numbers: the draws of u' come from the run's seeded stream.
    With --bootstrap-marginal, u' from the noise's marginal, it repeats them under iid (the same draws) and not
    under AR(1), where the draw given u is another."""
    flags = ["sac_continuous_action.py", *BOOT_FLAGS, "--total-timesteps", "400", "--confounder", confounder]
    returns = {}
    for name, extra in (("plain", []), ("noisy", ["--bootstrap-noise"]), ("again", ["--bootstrap-noise"]),
                        ("marginal", ["--bootstrap-noise", "--bootstrap-marginal"])):
        run_script(*flags, *extra, "--run-name", f"{name}_{confounder}", cwd=workdir)
        returns[name] = read_summary(workdir, f"{name}_{confounder}")["eval"]["clean"]["returns"]
    assert returns["noisy"] == returns["again"] != returns["plain"]
    assert (returns["marginal"] == returns["noisy"]) == (confounder == "iid") and returns["marginal"] != returns["plain"]


def test_bootstrap_noise_draws_the_next_noise_from_the_stored_one(workdir):
    """Test that under AR(1) --bootstrap-noise draws u' from the u stored with each row: at std 0 and mean 0.3 every
    u is 0.3, and so is mu + rho (u - mu), so the run repeats the iid one at std 0 to the last digit (each draws one
    standard normal a component and an update); from zeros or the executed action it would read other values."""
    returns = []
    for confounder in ("iid", "ar1"):
        run_script("sac_continuous_action.py", *BOOT_FLAGS, "--total-timesteps", "400", "--confounder", confounder,
                   "--confounder-std", "0", "--confounder-mean", "0.3", "--confounder-rho", "0.95",
                   "--bootstrap-noise", "--run-name", f"still_{confounder}", cwd=workdir)
        returns.append(read_summary(workdir, f"still_{confounder}")["eval"]["clean"]["returns"])
    assert returns[0] == returns[1]


def test_bootstrap_noise_keeps_each_steps_noise_in_the_buffer(workdir):
    """Test that an AR(1) oracle run with --bootstrap-noise keeps in its replay buffer (and so in its checkpoint)
    the u the env added at each step, the u its next noise is drawn from: within an episode (no termination
    between two rows) consecutive rows correlate as rho 0.95 does, where the nominal or executed actions of the
    random first steps, or zeros, would not."""
    from test_checkpoint import interrupt

    args = [*BOOT_FLAGS, "--total-timesteps", "3000", "--confounder", "ar1", "--confounder-rho", "0.95",
            "--bootstrap-noise", "--checkpoint-frequency", "300"]
    rc, err = interrupt("sac_continuous_action.py", args, "kept_u", workdir)
    assert rc == 75, err
    arrays = torch.load(workdir / "runs/kept_u/checkpoint.pt", weights_only=False)["state"]["objects"]["rb"]["arrays"]
    u, dones = arrays["u"].numpy(), arrays["dones"].numpy()[:, 0]
    assert u.shape == (len(dones), 3) and len(dones) >= 300
    within = dones[:-1] == 0
    for d in range(3):
        assert np.corrcoef(u[:-1, d][within], u[1:, d][within])[0, 1] > 0.85
        assert 0.25 < u[:, d].std() < 0.75  # the marginal std 0.5, from few episodes' worth of draws
