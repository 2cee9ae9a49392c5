"""--history H: the agent's own last H transitions in its observation (confounding.History), outside the confounder,
so that it records nominal actions; cleared at episode starts; in every script; resumed exactly; its LQ gains."""
import subprocess
import sys
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import dosac_continuous_action as dosac
import experiment
import sac_continuous_action as sac
from confounding import LQ_ID, Confounder, History, make

from conftest import ROOT, TINY_FLAGS, read_summary, run_script, scalar_tags
from test_checkpoint import EXIT_INTERRUPTED, flags, interrupt, numbers


def blocks(obs, n, m, length):
    """obs split into (o_t, [(o_{t-k}, a_{t-k}, has_k) for k = 1..length])."""
    past = obs[n:].reshape(length, n + m + 1)
    return obs[:n], [(row[:n], row[n:n + m], row[-1]) for row in past]


def test_observation_space_grows_as_stated():
    """Test that H lags of (obs, action, mask) are appended: Hopper-v4 (11 obs, 3 actions) with H = 4 has
    11 + 4 * 15 = 71 dimensions, the bounds of each block are the obs', the action box's and [0, 1]."""
    env = make("Hopper-v4", Confounder("ar1", std=0.5, rho=0.8), seed=0, history=4)
    space = env.observation_space
    assert space.shape == (71,)
    base, box = gym.make("Hopper-v4"), env.action_space
    low = space.low[11:].reshape(4, 15)
    high = space.high[11:].reshape(4, 15)
    assert np.array_equal(low[:, :11], np.tile(base.observation_space.low, (4, 1)))
    assert np.array_equal(low[:, 11:14], np.tile(box.low, (4, 1))) and np.array_equal(high[:, 11:14], np.tile(box.high, (4, 1)))
    assert np.all(low[:, 14] == 0) and np.all(high[:, 14] == 1)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (71,) and space.contains(obs.astype(space.dtype))
    assert make("Hopper-v4", Confounder("none")).observation_space.shape == (11,)  # history 0: unchanged


def test_records_nominal_actions_not_executed_in_lag_order():
    """Test that the wrapper sits outside the confounder: the action it records is the one the agent chose, not
    the executed a + u (that would be the oracle), the observation beside it is the one the agent saw before that
    action, lag 1 is the latest, and a lag with no past yet is all zeros with its mask 0."""
    env = make("Pendulum-v1", Confounder("episodic", std=0.5, clip=False), seed=3, history=2)
    n, m = 3, 1
    obs0, _ = env.reset(seed=3)
    current, past = blocks(obs0, n, m, 2)
    assert all(np.all(o == 0) and np.all(a == 0) and has == 0 for o, a, has in past)
    a0, a1 = np.array([0.25], np.float32), np.array([-0.5], np.float32)
    obs1, *_, info1 = env.step(a0)
    obs2, *_, info2 = env.step(a1)
    assert not np.allclose(info2["executed_action"], a1)  # the bias is there: executed differs from nominal
    _, past = blocks(obs2, n, m, 2)
    assert np.allclose(past[0][1], a1) and np.allclose(past[1][1], a0)  # nominal, latest first
    assert np.allclose(past[0][0], obs1[:n]) and np.allclose(past[1][0], current)
    assert past[0][2] == 1 and past[1][2] == 1
    _, past1 = blocks(obs1, n, m, 2)
    assert past1[0][2] == 1 and past1[1][2] == 0 and np.all(past1[1][0] == 0)


def test_cleared_at_episode_starts_under_same_step_autoreset():
    """Test that in a SAME_STEP vector env the step that ends an episode returns the reset observation with an empty
    history, while infos["final_obs"] keeps the ending episode's history (its masks 1) for the bootstrap."""
    envs = gym.vector.SyncVectorEnv([lambda: make("Pendulum-v1", Confounder("ar1", std=0.3, rho=0.9), seed=0,
                                                  history=2, max_episode_steps=3)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    for t in range(3):
        obs, _, term, trunc, infos = envs.step(np.full((1, 1), 0.1 * (t + 1), np.float32))
    assert trunc[0] and infos["_final_obs"][0]
    _, past = blocks(obs[0], 3, 1, 2)
    assert all(np.all(o == 0) and np.all(a == 0) and has == 0 for o, a, has in past)  # a new episode
    _, final_past = blocks(infos["final_obs"][0], 3, 1, 2)
    assert [has for *_, has in final_past] == [1, 1]
    assert np.allclose([a for _, a, _ in final_past], [[0.3], [0.2]])
    obs, *_ = envs.step(np.full((1, 1), 0.7, np.float32))
    _, past = blocks(obs[0], 3, 1, 2)
    assert np.allclose(past[0][1], 0.7) and past[0][2] == 1 and past[1][2] == 0


def test_reset_pad_fills_an_empty_past_with_the_first_observation_and_a_zero_action():
    """Test that --history-pad reset fills each block of a past not yet lived with the episode's first observation,
    a zero action and mask 0, at reset and at a SAME_STEP autoreset, and that real transitions push it out lag by
    lag (mask 1); zero, the default, leaves zeros."""
    envs = gym.vector.SyncVectorEnv([lambda: make("Pendulum-v1", Confounder("ar1", std=0.3, rho=0.9), seed=0,
                                                  history=2, history_pad="reset", max_episode_steps=3)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def still(obs):
        o, past = blocks(obs, 3, 1, 2)
        return all(np.array_equal(p, o) and np.all(a == 0) and has == 0 for p, a, has in past)

    obs, _ = envs.reset(seed=0)
    first = obs[0, :3].copy()
    assert still(obs[0]) and np.any(first != 0)
    obs, *_ = envs.step(np.full((1, 1), 0.5, np.float32))
    _, past = blocks(obs[0], 3, 1, 2)
    assert np.array_equal(past[0][0], first) and np.allclose(past[0][1], 0.5) and past[0][2] == 1
    assert np.array_equal(past[1][0], first) and np.all(past[1][1] == 0) and past[1][2] == 0
    for _ in range(2):
        obs, _, _, trunc, infos = envs.step(np.full((1, 1), 0.1, np.float32))
    assert trunc[0] and still(obs[0]) and not np.array_equal(obs[0, :3], first)  # the next episode's own start
    assert [has for *_, has in blocks(infos["final_obs"][0], 3, 1, 2)[1]] == [1, 1]
    assert np.all(make("Pendulum-v1", Confounder("none"), seed=0, history=2).reset(seed=0)[0][3:] == 0)


@pytest.mark.parametrize("script", TINY_FLAGS)
def test_every_scripts_make_env_passes_the_history_pad_on(script):
    """Test that each script's own make_env builds the history with the padding it is given."""
    module = __import__(script[: -len(".py")])
    env = module.make_env("Pendulum-v1", 0, 0, False, "x", Confounder("none"), 1, "reset")()
    obs, _ = env.reset(seed=0)
    assert np.array_equal(obs[3:6], obs[:3]) and np.all(obs[6:] == 0)
    env.close()


class Options(gym.Env):
    """Records the options of each reset; float32 observations."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.options = options
        return np.full(2, 0.25, np.float32), {}

    def step(self, action):
        return np.full(2, 0.5, np.float32), 0.0, False, False, {}


def test_history_defaults_spec_dtypes_and_reset_options():
    """Test that History keeps one transition by default, records its length in the spec (gym.make(spec) rebuilds
    it), keeps a float32 env's observations, space and state float32 (float64 actions too) and a float64 env's float64,
    and passes reset's options on."""
    env = History(gym.make("Pendulum-v1"))
    assert env.length == 1 and env.observation_space.shape == (3 + 1 * (3 + 1 + 1),)
    env = History(gym.make("Pendulum-v1"), length=3)
    assert env.spec.additional_wrappers[-1].kwargs == {"length": 3, "pad": "zero"}
    assert gym.make(env.spec).observation_space.shape == env.observation_space.shape == (18,)
    assert gym.make(History(gym.make("Pendulum-v1"), length=2, pad="reset").spec).pad == "reset"
    wrapped = History(Options())
    obs, _ = wrapped.reset(seed=0, options={"x": 1})
    assert wrapped.env.options == {"x": 1}
    obs2 = wrapped.step(np.array([0.3]))[0]
    assert obs.dtype == obs2.dtype == wrapped.observation_space.dtype == wrapped.past.dtype == np.float32
    assert wrapped.last_obs.dtype == np.float32 and obs2 in wrapped.observation_space
    # a float64 env (MuJoCo's observations are) keeps float64: its space, its past and what it returns
    wide = History(gym.wrappers.TransformObservation(Options(), lambda o: o.astype(np.float64),
                                                     gym.spaces.Box(-1.0, 1.0, (2,), np.float64)))
    obs, _ = wide.reset(seed=0)
    assert obs.dtype == wide.observation_space.dtype == wide.past.dtype == np.float64
    assert wide.step(np.array([0.3]))[0] in wide.observation_space


def test_evaluation_sees_the_history_from_each_episodes_seed():
    """Test that evaluate gives the policy the history-wrapped observation when asked, and starts episode i from
    seed + EVAL_SEED_OFFSET + i."""
    firsts = []

    def policy(obs):
        assert obs.shape == (1, 3 + 5)
        if not obs[0, 3:].any():  # an episode's first step: no past yet
            firsts.append(obs[0, :3].copy())
        return np.zeros((1, 1), np.float32)

    experiment.evaluate(policy, "Pendulum-v1", Confounder("none"), episodes=2, seed=7, history=1)
    for i, first in enumerate(firsts):
        expected = gym.make("Pendulum-v1").reset(seed=7 + experiment.EVAL_SEED_OFFSET + i)[0]
        np.testing.assert_allclose(first, expected)
    assert len(firsts) == 2


def test_history_needs_a_flat_box_observation():
    """Test that an observation that is not a 1-D Box is refused with a clear message."""
    with pytest.raises(ValueError, match="1-D Box observation"):
        History(gym.make("CarRacing-v3", continuous=True), 1)


@pytest.mark.parametrize("script", TINY_FLAGS)
def test_every_script_trains_and_evaluates_with_history(script, tmp_path):
    """Test that every script builds its training envs with the history (its networks take the longer
    observation) and evaluates with it: a script that left it out of either would fail at the first evaluation."""
    run_script(script, *TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "episodic",
               "--confounder-std", "0.3", "--history", "2", "--run-name", "h", cwd=tmp_path)
    summary = read_summary(tmp_path, "h")
    assert summary["args"]["history"] == 2
    assert np.isfinite(summary["eval"]["clean"]["mean"]) and np.isfinite(summary["eval"]["confounded"]["mean"])


@pytest.mark.parametrize("script, extra", [("sac_continuous_action.py", []),
                                           ("sac_continuous_action.py", ["--model-loss", "1"]),
                                           ("sac_continuous_action.py",
                                            ["--model-loss", "1", "--history-pad", "reset"]),
                                           ("sac_continuous_action.py", ["--model-loss", "1", "--history-gru", "8"]),
                                           ("dosac_continuous_action.py", ["--model-loss", "1"])])
def test_history_run_resumes_to_identical_numbers(script, extra, tmp_path):
    """Test that a --history run stopped by SIGTERM resumes to the numbers of an uninterrupted one: the wrapper's
    past transitions are in the checkpoint (without them the resumed episode would see an empty history), and so
    are the critics' next-state heads of --model-loss (whose error is logged as losses/model_error) and the GRUs of
    --history-gru."""
    args = [*flags(script), "--history", "3", *extra]
    run_script(script, *args, "--run-name", "straight", cwd=tmp_path)
    assert ("losses/model_error" in scalar_tags(tmp_path, "straight")) == bool(extra)
    assert read_summary(tmp_path, "straight")["args"]["history_pad"] == ("reset" if "reset" in extra else "zero")
    rc, err = interrupt(script, args, "run", tmp_path)
    assert rc == EXIT_INTERRUPTED, err
    proc = run_script(script, *args, "--run-name", "run", cwd=tmp_path)
    assert "resuming from runs/run/checkpoint.pt" in proc.stderr
    assert numbers(read_summary(tmp_path, "run")) == numbers(read_summary(tmp_path, "straight"))


def test_history_gru_reads_each_transition_oldest_first():
    """Test that sac_continuous_action.py's HistoryEncoder feeds its GRU, for the History observation of step t, the
    transitions (o_{t-k}, a_{t-k}, mask, o_{t-k+1}) from k = H down to 1, a lag not yet lived with its mask 0, and
    returns o_t beside the GRU's last state; and that a network built with it reads the past through it."""
    env, length = History(gym.make("Pendulum-v1"), length=3), 3
    space = types.SimpleNamespace(single_observation_space=env.observation_space, single_action_space=env.action_space)
    obs, actions = [env.reset(seed=0)[0]], [np.array([0.1 * (t + 1)], np.float32) for t in range(4)]
    for a in actions:
        obs.append(env.step(a)[0])
    torch.manual_seed(0)
    encoder = sac.HistoryEncoder(space, length, 5)
    seen = []
    encoder.gru.register_forward_hook(lambda module, inputs, output: seen.append(inputs[0]))
    x = torch.as_tensor(np.stack([obs[4], obs[1]]))  # step 4: a full past; step 1: one lag lived
    out = encoder(x)
    raw = [o[:3] for o in obs]
    full = np.stack([np.concatenate([raw[t], actions[t], [1.0], raw[t + 1]]) for t in (1, 2, 3)])
    assert seen[0].shape == (2, 3, 2 * 3 + 1 + 1)
    assert np.allclose(seen[0][0].numpy(), full)
    assert np.allclose(seen[0][1, 2].numpy(), np.concatenate([raw[0], actions[0], [1.0], raw[1]]))
    assert np.all(seen[0][1, :2, 3:5].numpy() == 0.0)  # the lags not lived: no action, mask 0
    _, h = encoder.gru(seen[0])
    assert torch.equal(out, torch.cat([x[:, :3], h[-1]], 1))
    actor = sac.Actor(space, 16, length, 5)
    moved = x.clone()
    moved[:, 3 + 3] += 1.0  # a_{t-1} only
    assert actor.encoder is not None and not torch.allclose(actor(x)[0], actor(moved)[0])


def test_lq_rollout_gains_agree_with_the_grid_for_a_memoryless_agent():
    """Test that the gains along clean rollouts (an agent with history has no state grid) equal the grid gains of
    lq_gains for a memoryless linear policy and critic (a = -1.3 s; greedy a = -0.7 s), with or without history
    columns in the observation, and that a history agent's gains in lq_gains come from the rollouts."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(LQ_ID, rho=0.8, sigma=0.5)])
    envs.reset(seed=0)
    for _ in range(100):
        envs.step(np.zeros((1, 1), np.float32))
    policy = lambda x: -1.3 * x[:, :1]  # noqa: E731  (reads s_t only)
    critic = lambda x, a: -((x[:, :1] + a - 0.3 * x[:, :1]) ** 2)[:, 0]  # noqa: E731  (argmax a = -0.7 s)
    grid = experiment.lq_gains(policy, critic, envs)
    assert grid["gain_source"] == "grid"
    for history in (0, 3):
        k_hat, k_critic = experiment.lq_rollout_gains(policy, critic, history, seed=1)
        assert k_hat == pytest.approx(grid["k_hat"], abs=1e-5) and k_hat == pytest.approx(1.3, abs=1e-5)
        assert k_critic == pytest.approx(grid["k_critic"], abs=0.006)
    rolled = experiment.lq_gains(policy, critic, envs, history=3, seed=1)
    assert rolled["gain_source"] == "rollouts" and rolled["k_hat"] == pytest.approx(1.3, abs=1e-5)
    assert rolled["k_obs"] == grid["k_obs"]


def clean_rollouts(policy, history, seed):
    """The observations and actions of lq_rollout_gains' clean episodes, rolled out here by hand (50 steps each)."""
    env, observations, actions = make(LQ_ID, Confounder("none"), history=history), [], []
    for i in range(experiment.LQ_ROLLOUT_EPISODES):
        obs, _ = env.reset(seed=seed + experiment.EVAL_SEED_OFFSET + i)
        for _ in range(50):
            a = policy(obs[None])[0]
            observations.append(obs)
            actions.append(a[0])
            obs, *_ = env.step(a)
    return np.asarray(observations, np.float32), np.asarray(actions)


def test_lq_rollout_gain_is_the_slope_along_clean_rollouts():
    """Test that for a policy that also reads the past (a = -s_t - 0.5 a_{t-1}, a_{t-1} its own last action) the
    rollout gain is the least-squares slope of a_t on s_t over the visited states, computed here by hand."""
    def policy(x):
        return -x[:, :1] - 0.5 * x[:, 2:3]  # obs (s_t, s_{t-1}, a_{t-1}, has)

    observations, actions = clean_rollouts(policy, 1, seed=2)
    expected = -np.polyfit(observations[:, 0], actions, 1)[0]
    k_hat, _ = experiment.lq_rollout_gains(policy, None, 1, seed=2)
    assert k_hat == pytest.approx(expected, rel=1e-9) and abs(k_hat - 1.0) > 0.01


def test_lq_gains_of_a_history_agent_pass_its_history_seed_and_critic_on():
    """Test that lq_gains gives an agent with history the rollout gains of its own history length, seed and critic
    (a policy that reads its past: the gain depends on the states visited), that the defaults are no history and
    seed 0, and that the critic's greedy action is read at up to 200 states spread evenly over every visited one,
    the first and the last included."""
    def policy(x):
        return -0.1 * x[:, :1] - 0.5 * x[:, -1:]  # history 0: a = -0.6 s; history 1: the last column is the mask

    seen = []

    def critic(x, a):
        seen.append(np.asarray(x).copy())
        return -((x[:, :1] + a - 0.3 * x[:, :1]) ** 2)[:, 0]

    envs = gym.vector.SyncVectorEnv([lambda: gym.make(LQ_ID, rho=0.8, sigma=0.5)])
    envs.reset(seed=0)
    envs.step(np.zeros((1, 1), np.float32))
    gains = experiment.lq_gains(policy, critic, envs, history=1, seed=2)
    assert (gains["k_hat"], gains["k_critic"]) == experiment.lq_rollout_gains(policy, critic, 1, seed=2)
    assert gains["k_hat"] != experiment.lq_rollout_gains(policy, None, 1, seed=0)[0]
    assert experiment.lq_gains(policy, None, envs, history=1)["k_hat"] == experiment.lq_rollout_gains(policy, None, 1,
                                                                                                        seed=0)[0]
    assert experiment.lq_rollout_gains(policy, None, seed=2)[0] == pytest.approx(0.6, abs=1e-5)
    assert experiment.lq_rollout_gains(policy, None, 1)[0] == experiment.lq_rollout_gains(policy, None, 1, seed=0)[0]
    visited, _ = clean_rollouts(policy, 1, seed=2)
    seen.clear()
    experiment.lq_rollout_gains(policy, critic, 1, seed=2)
    states = seen[0][::experiment.LQ_ACTION_GRID]  # each state x the action grid
    assert len(states) == experiment.LQ_CRITIC_STATES < len(visited)
    np.testing.assert_array_equal(states[[0, -1]], visited[[0, -1]])
    assert len(np.unique(visited, axis=0)) == len(visited)  # no state twice: each picked one has one row
    rows = [int(np.flatnonzero((visited == s).all(1))[0]) for s in states]
    assert rows == sorted(rows) and max(np.diff(rows)) <= 3


def test_history_info_measures_what_the_history_reveals_of_u():
    """Test benchmark/history_info.py on ConfoundedLQ-v0 (s' = s + a + u, no other noise): under an episodic bias one
    past transition reveals u (u = s_t - s_{t-1} - a_{t-1}, so the MLP's held-out R^2 is near 1) where the state
    alone reveals part of it; under iid noise nothing reveals u_t, though the past reveals u_{t-1} exactly, so a
    target off by one step would show here."""
    from benchmark import history_info
    episodic = history_info.measure(LQ_ID, Confounder("episodic", std=0.5), 4000, [0, 1], updates=1000)
    assert [row["obs_dim"] for row in episodic] == [1, 4]
    assert 0.1 < episodic[0]["mlp_r2"] < 0.7 and episodic[1]["mlp_r2"] > 0.9
    iid = history_info.measure(LQ_ID, Confounder("iid", std=0.5), 4000, [1], updates=500)
    assert abs(iid[0]["linear_r2"]) < 0.05 and iid[0]["mlp_r2"] < 0.05
    # along a policy's own data: a = -s_t under the episodic bias gives s_{t+1} = u, so from an episode's second
    # step the state alone reveals u (R^2 about 0.9: the first steps, 1 in 50, reveal none; under random actions
    # at most 0.7); the policy sees the first policy_history lags of the observation
    seen = []

    def cancel(x):
        seen.append(x.shape[1])
        return -x[:, :1]

    own = history_info.measure(LQ_ID, Confounder("episodic", std=0.5), 4000, [0], updates=1000, policy=cancel)
    assert own[0]["linear_r2"] > 0.8 and own[0]["mlp_r2"] > 0.8 and set(seen) == {1}
    seen.clear()
    own = history_info.measure(LQ_ID, Confounder("episodic", std=0.5), 300, [0], updates=250, policy=cancel,
                               policy_history=2)
    assert set(seen) == {1 + 2 * 3}


def test_history_info_reads_a_saved_agent(tmp_path):
    """Test ``history_info.py --policy RUN`` end to end on a tiny saved ``--history 1`` ConfoundedLQ-v0 agent: the
    env, the noise and the history are the run's (its table has the run's H = 1 view and its std), the actor is the
    run's (``load_policy`` gives the saved actor's deterministic action, and a sampled one that differs); a run
    folder without a saved model is one line."""
    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", LQ_ID, "--history",
               "1", "--confounder", "episodic", "--confounder-std", "0.3", "--save-model", "--run-name", "agent",
               cwd=tmp_path)
    run = tmp_path / "runs" / "agent"
    sys.path.insert(0, str(ROOT / "benchmark"))
    import lq_history_gains
    policy, summary = lq_history_gains.load_policy(run)
    actor = sac.Actor(types.SimpleNamespace(single_observation_space=gym.spaces.Box(-np.inf, np.inf, (4,)),
                                            single_action_space=make(LQ_ID, Confounder("none")).action_space),
                      summary["args"]["hidden_dim"])
    actor.load_state_dict(torch.load(next(run.glob("*.cleanrl_model")), weights_only=True)[0])
    x = np.array([[0.5, 0.2, -0.1, 1.0]], dtype=np.float32)
    assert policy(x) == pytest.approx(actor.get_action(torch.as_tensor(x))[2].detach().numpy(), abs=1e-6)
    sampled, _ = lq_history_gains.load_policy(run, sample=True)
    assert not np.allclose(sampled(x), policy(x))
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "history_info.py"), "--policy", str(run),
                          "--steps", "400", "--updates", "250", "--histories", "0", "1"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"{LQ_ID}, episodic std 0.3, 400 agent's sampled steps" in out.stdout
    assert "| 0 | 1 |" in out.stdout and "| 1 | 4 |" in out.stdout
    (run / summary["model_path"].split("/")[-1]).unlink()
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "history_info.py"), "--policy", str(run)],
                         capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode != 0 and len(lines) == 1 and "--save-model" in lines[0], out.stderr


@pytest.mark.parametrize("env_id", ["Foo-v0", "CartPole-v1"], ids=["unknown", "discrete"])
def test_history_info_rejects_bad_envs_in_one_line(env_id):
    """Test that benchmark/history_info.py answers an unknown env id or a discrete action space with one line and a
    non-zero exit, not a traceback."""
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "history_info.py"), "--env-id", env_id, "--steps", "200"],
                         capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode != 0 and len(lines) == 1 and lines[0].startswith("history_info.py: ")


def critics_for(obs_dim, hidden=64, model_dim=1, script=sac):
    """A script's actor and four critics (qf1, qf2 and their targets) for a 1-D action in [-1, 1]."""
    env = types.SimpleNamespace(single_observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,)),
                                single_action_space=gym.spaces.Box(-1.0, 1.0, (1,)))
    torch.manual_seed(0)
    actor = (script.Actor if script is sac else script.InterventionalActor)(env, hidden)
    return actor, [script.SoftQNetwork(env, hidden, model_dim) for _ in range(4)]


@pytest.mark.parametrize("script", [sac, dosac], ids=["sac", "dosac"])
def test_model_loss_adds_the_next_state_error_scaled_by_its_variance(script):
    """Test that --model-loss w adds w times both heads' mean squared error on the change of the state columns
    (o_{t+1} - o_t, the first state_dim of a --history observation) over the batch variance of that change, leaves
    the TD terms as they are, and that without it the loss is the two TD terms and no head is read; in SAC and in
    DoSAC (there with the next states' pseudo-pasts z, K = 0)."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    obs, next_obs = torch.randn(64, 4, generator=g), torch.randn(64, 4, generator=g)
    data = [obs, torch.rand(64, 1, generator=g) * 2 - 1, next_obs, torch.zeros(64, 1), torch.randn(64, 1, generator=g)]
    actor, qfs = critics_for(4, script=script)
    eps, alpha = torch.randn(64, 1, generator=g), torch.tensor(0.2)
    z_next = [] if script is sac else [torch.randn(1, 64, 5, generator=g)]  # z = (s_{t-1}, a_{t-1})
    plain = script.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, *z_next)
    assert plain[5] is None and torch.allclose(plain[0], plain[1] + plain[2])
    out = script.critic_loss(actor, *qfs, alpha, 0.99, *data, eps, *z_next, 0.5, 1)
    delta = next_obs[:, :1] - obs[:, :1]
    error = sum(F.mse_loss(q(obs, data[1], True)[1], delta) for q in qfs[:2]) / (2 * delta.var(0).mean())
    assert torch.allclose(out[5], error)
    assert torch.allclose(out[0], out[1] + out[2] + 0.5 * error)
    assert torch.allclose(out[1], plain[1]) and torch.allclose(out[2], plain[2])


def test_model_loss_makes_the_critic_features_infer_u_from_the_history():
    """Test that the next-state head, trained through the critics' own update, predicts o_{t+1} - o_t = a_t + u_t
    from a history that reveals an episodic u_t (x_t - x_{t-1} - a_{t-1}; the error falls near 0), and stays at the
    share of u the state alone leaves unexplained without it: the features learn u only through this loss."""
    def held_out_error(history):
        g = torch.Generator().manual_seed(1)
        n = 4000
        u, x_prev = 0.5 * torch.randn(n, 1, generator=g), torch.randn(n, 1, generator=g)
        a_prev, a = (2 * torch.rand(n, 1, generator=g) - 1 for _ in range(2))
        x = x_prev + a_prev + u
        obs = torch.cat([x, x_prev, a_prev, torch.ones(n, 1)], 1)[:, : 1 + 3 * history]
        next_obs = torch.cat([x + a + u, x, a, torch.ones(n, 1)], 1)[:, : 1 + 3 * history]
        data = [obs, a, next_obs, torch.zeros(n, 1), -x.pow(2)]
        actor, qfs = critics_for(obs.shape[1])
        opt = torch.optim.Adam([*qfs[0].parameters(), *qfs[1].parameters()], lr=1e-3)
        for _ in range(300):
            idx = torch.randint(3000, (256,), generator=g)
            sac.update_critics(actor, *qfs, opt, torch.tensor(0.2), 0.99, [d[idx] for d in data],
                               torch.randn(256, 1, generator=g), model=(1.0, 1))
        with torch.no_grad():
            return sac.critic_loss(actor, *qfs, torch.tensor(0.2), 0.99, *[d[3000:] for d in data],
                                   torch.randn(1000, 1, generator=g), 1.0, 1)[5].item()

    with_history, without = held_out_error(1), held_out_error(0)
    assert with_history < 0.05 < 0.3 < without, (with_history, without)


def test_lq_history_gains_split_the_first_step_from_a_full_history(tmp_path):
    """Test that benchmark/lq_history_gains.py reads the gain of a policy that infers u from its last transition
    where it is used: the optimal H = 1 policy under AR(1) rho 0.8, a = -(1 + rho) s_t + rho (s_{t-1} + a_{t-1}),
    acts as a = -s_t given a clean past (gain 1) and as a = -1.8 s_t at an episode's first step (an empty past of
    zeros; gain 1 there too, and over rollouts, where the empty past is a still one, --history-pad reset), and a
    memoryless a = -1.3 s has gain 1.3 in both; where a clean episode settles, and the policy on the still-past line
    that sets it; a run folder without a saved model is one line."""
    sys.path.insert(0, str(ROOT / "benchmark"))
    import lq_history_gains

    def optimal(x):
        return -1.8 * x[:, :1] + 0.8 * (x[:, 1:2] + x[:, 2:3])

    k = lq_history_gains.split_gains(optimal, history=1, episodes=50)
    assert k["full_history"] == pytest.approx(1.0, abs=1e-4) and k["first_step"] == pytest.approx(1.8, abs=1e-4)
    assert 1.0 < k["rollouts"] < 1.8  # the report's k_hat mixes the two
    k = lq_history_gains.split_gains(lambda x: -1.3 * x[:, :1], history=2, episodes=50)
    assert all(v == pytest.approx(1.3, abs=1e-4) for v in k.values())
    # gain 0.5: s_{t+1} = s_t / 2, so the first reward is -E[s_0^2] / 4 and the later ones sum to a third of it
    first, later, settled = lq_history_gains.return_split(lambda x: -0.5 * x[:, :1], history=1, episodes=400)
    assert later / first == pytest.approx(1 / 3, abs=1e-6) and first == pytest.approx(-0.25, rel=0.15)
    assert settled < 1e-9  # |s_40| = |s_0| / 2^40
    # on the still-past line the optimal policy acts -s (rest action 0, gain 1); a rest action of 0.2 with gain 1,
    # once the oldest lag's mask is 1, holds every clean episode at s = 0.2 from its third step
    assert lq_history_gains.still_line(optimal, history=1) == pytest.approx((0.0, 1.0), abs=1e-6)
    offset = lambda x: 0.2 * x[:, -1:] - x[:, :1]  # noqa: E731
    assert lq_history_gains.still_line(offset, history=2) == pytest.approx((0.2, 1.0), abs=1e-6)
    assert lq_history_gains.return_split(offset, history=2, episodes=20)[2] == pytest.approx(0.2, abs=1e-6)
    # a still past (--history-pad reset) implies u_{-1} = 0 here, so the same policy acts as gain 1 from the start
    k = lq_history_gains.split_gains(optimal, history=1, episodes=50, history_pad="reset")
    assert all(v == pytest.approx(1.0, abs=1e-4) for v in k.values())
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text('{"args": {"env_id": "ConfoundedLQ-v0", "history": 1}}')
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "lq_history_gains.py"), str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode != 0 and len(lines) == 1 and "--save-model" in lines[0], out.stderr
