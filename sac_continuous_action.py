# Soft Actor-Critic after CleanRL's sac_continuous_action.py (https://docs.cleanrl.dev/rl-algorithms/sac/),
# brought to gymnasium >= 1.1 and to this project's confounder and evaluation protocol.
"""SAC (Haarnoja et al. 2018, with the automatic entropy tuning of the 2019 version), the baseline DoSAC extends.

Differs from CleanRL's script in: gymnasium 1.x SAME_STEP autoreset (true final observations, truncations
bootstrap), ``--num-envs``, an action confounder during training, and evaluation clean / confounded / across noise
scales written to ``runs/{run_name}/summary.json``.

    python sac_continuous_action.py --env-id Hopper-v4 --total-timesteps 100000
"""
import math
import os
import random
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from torch.utils.tensorboard import SummaryWriter

import checkpoints
import confounding
import experiment
import instruments


@dataclass
class Args(experiment.RunArgs, experiment.PrecisionArgs):
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    compile: bool = False
    """torch.compile the critic and actor losses (the first updates compile: summary.json's compile_seconds)"""
    precision: str = "auto"
    """fp32, bf16 or auto (experiment.PrecisionArgs); this script's default is auto, bf16 where the device has bf16
    matrix units and fp32 elsewhere, since bf16 showed no loss of return over 8 seeds on Hopper-v4 and HalfCheetah-v4
    (results/bf16_parity; docs/speed.md)"""

    # Algorithm specific arguments
    env_id: str = "Hopper-v4"
    """the environment id of the task"""
    total_timesteps: int = 1000000
    """total environment steps of the experiments (all envs together)"""
    num_envs: int = 1
    """the number of parallel game environments (one gradient update per vector step)"""
    buffer_size: int = int(1e6)
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """the batch size of sample from the reply memory"""
    learning_starts: int = 5000
    """timestep to start learning (uniform random actions before)"""
    policy_lr: float = 3e-4
    """the learning rate of the policy network optimizer (CleanRL's; the DoSAC paper uses 1e-3)"""
    q_lr: float = 1e-3
    """the learning rate of the Q network network optimizer"""
    hidden_dim: int = 256
    """width of the two hidden layers of actor and critics (CleanRL's; the DoSAC paper uses 512)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed)"""
    target_network_frequency: int = 1  # Denis Yarats' implementation delays this by 2.
    """the frequency of updates for the target nerworks"""
    alpha: float = 0.2
    """Entropy regularization coefficient."""
    autotune: bool = True
    """automatic tuning of the entropy coefficient"""

    # What the critics learn from (docs/dosac.md, "Where the bias lives")
    critic_action: str = "nominal"
    """the action the critics learn from: the agent's nominal a; the executed a + u (info["executed_action"]; an
    oracle on a simulator, exact where the actuator's output is measured: docs/dosac.md, "Where the bias lives"); or iv, an
    estimate of a + u with u hidden, the agent's own exploration draws as instruments (instruments.py)"""
    bootstrap_noise: bool = False
    """--critic-action executed under iid, ar1 or episodic noise: bootstrap from Q(s', pi(s') + u'), u' a draw of
    the next step's noise given this one's (confounding.Confounder.next_draws; clipped as the env clips a + u), so
    that the critic values the future as executed under the noise; off, it bootstraps at the noise-free pi(s') as
    SAC's target does (docs/results.md, Ant)"""
    bootstrap_marginal: bool = False
    """--bootstrap-noise: draw u' from the noise's stationary marginal (Confounder.marginal_draws), not given this
    step's u: a control under ar1 or episodic noise for what the draw's dependence on u does (under iid the same)"""
    iv_lags: int = 0
    """--critic-action iv: the earlier draws d_{t-1} .. d_{t-L} among the instruments (0: ceil(obs_dim/act_dim) + 1)"""
    iv_frequency: int = 1000
    """--critic-action iv: steps between refits of the two-stage least squares (its moments span the whole run)"""
    model_loss: float = 0.0
    """weight of an auxiliary loss on the critics: a linear head on their hidden features predicts the next state's
    change o_{t+1} - o_t, so that the features must infer u from what the agent saw (--history), which the TD
    target alone hardly teaches (docs/confounders.md); 0: off, as in CleanRL's SAC"""
    history_gru: int = 0
    """--history: units of a GRU that reads the past transitions, oldest first, its last state beside o_t in each
    network's input, one set of weights for every lag (HistoryEncoder); 0: the flat past is the input, as frame
    stacking"""


def make_env(env_id, seed, idx, capture_video, run_name, confounder, history=0, history_pad="zero"):
    def thunk():
        if capture_video and idx == 0:
            env = confounding.make(env_id, confounder, seed, history, history_pad, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = confounding.make(env_id, confounder, seed, history, history_pad)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env.action_space.seed(seed)
        return env

    return thunk


# ALGO LOGIC: initialize agent here:
class HistoryEncoder(nn.Module):
    """--history-gru: x = [o_t, (o_{t-1}, a_{t-1}, 1), ..., (o_{t-H}, a_{t-H}, 1)] (confounding.History) to
    [o_t, h], h the last state of a GRU (Cho et al. 2014) run over the transitions oldest first, a step
    (o_{t-k}, a_{t-k}, mask, o_{t-k+1}): with noise-free dynamics a transition reveals its u, so one set of weights
    reads u's memory off any number of them, where a flat past gives each lag weights of its own (RMA's adaptation
    module reads its history with a 1-D convolution, Kumar et al. 2021)."""

    def __init__(self, env, history, units):
        super().__init__()
        obs_dim, act_dim = (int(np.prod(space.shape)) for space in (env.single_observation_space, env.single_action_space))
        self.n, self.history = confounding.state_dim(obs_dim, act_dim, history), history
        self.gru = nn.GRU(2 * self.n + act_dim + 1, units, batch_first=True)
        self.out_dim = self.n + units

    def forward(self, x):
        o = x[:, :self.n]
        past = x[:, self.n:].reshape(len(x), self.history, -1)  # row k-1: (o_{t-k}, a_{t-k}, mask)
        after = torch.cat([o[:, None], past[:, :-1, :self.n]], 1)  # o_{t-k+1}: o_t, then o_{t-1}, ...
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the recurrence stays fp32
            _, h = self.gru(torch.cat([past, after], 2).float().flip(1))
        return torch.cat([o, h[-1]], 1)


class SoftQNetwork(nn.Module):
    def __init__(self, env, hidden_dim=256, model_dim=0, history=0, gru=0):
        super().__init__()
        self.encoder = HistoryEncoder(env, history, gru) if gru else None
        n_obs = self.encoder.out_dim if gru else np.array(env.single_observation_space.shape).prod()
        n_in = n_obs + np.prod(env.single_action_space.shape)
        self.fc1 = nn.Linear(n_in, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, 1)
        self.fc_model = nn.Linear(hidden_dim, model_dim) if model_dim else None  # --model-loss: o_{t+1} - o_t

    def forward(self, x, a, model=False):
        """Q(x, a); with ``model`` also the next-state head's prediction from the same features."""
        x = torch.cat([x if self.encoder is None else self.encoder(x), a], 1)
        x = F.relu(self.fc1(x), inplace=True)  # in place: a Linear's backward does not need its output
        x = F.relu(self.fc2(x), inplace=True)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the output layers stay fp32
            q = self.fc3(x.float())
            return (q, self.fc_model(x.float())) if model else q


LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    def __init__(self, env, hidden_dim=256, history=0, gru=0):
        super().__init__()
        self.encoder = HistoryEncoder(env, history, gru) if gru else None
        self.fc1 = nn.Linear(self.encoder.out_dim if gru else np.array(env.single_observation_space.shape).prod(),
                             hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mean = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        self.fc_logstd = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        # action rescaling
        high, low = env.single_action_space.high, env.single_action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        x = x if self.encoder is None else self.encoder(x)
        x = F.relu(self.fc1(x), inplace=True)
        x = F.relu(self.fc2(x), inplace=True)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the heads and log-density stay fp32
            x = x.float()
            mean = self.fc_mean(x)
            log_std = self.fc_logstd(x)
        log_std = torch.tanh(log_std)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # From SpinUp / Denis Yarats
        return mean, log_std

    def get_action(self, x, eps=None):
        """eps: the N(0, 1) draw (B, act_dim), drawn here when not given."""
        mean, log_std = self(x)
        std = log_std.exp()
        eps = torch.randn_like(mean) if eps is None else eps
        x_t = mean + std * eps  # for reparameterization trick, = Normal(mean, std).rsample()
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)  # = Normal(mean, std).log_prob(x_t)
        # Enforcing Action Bound
        log_prob -= torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        log_prob = log_prob.sum(1, keepdim=True)
        mean = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob, mean


class ReplayBuffer:
    """Transitions in preallocated arrays; uniform sampling from the buffer's own seeded generator."""

    def __init__(self, size, obs_dim, act_dim, device, seed, u_dim=0):
        self.size, self.device, self.pos, self.full = size, device, 0, False
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros((size, act_dim), dtype=np.float32)
        self.rewards = np.zeros((size, 1), dtype=np.float32)
        self.dones = np.zeros((size, 1), dtype=np.float32)
        self.u = np.zeros((size, u_dim), dtype=np.float32)  # --bootstrap-noise: each step's noise (info["u"])
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, actions, rewards, dones, u=None):
        for i in range(len(obs)):  # one row per env
            self.obs[self.pos], self.next_obs[self.pos], self.actions[self.pos] = obs[i], next_obs[i], actions[i]
            self.rewards[self.pos], self.dones[self.pos] = rewards[i], dones[i]
            if u is not None:
                self.u[self.pos] = u[i]
            self.pos = (self.pos + 1) % self.size
            self.full = self.full or self.pos == 0

    def state_dict(self):
        """The filled rows as tensors sharing the arrays' memory (torch.save then writes them without a copy)."""
        n = self.size if self.full else self.pos
        arrays = {k: torch.from_numpy(v[:n]) for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        return {"arrays": arrays, "pos": self.pos, "full": self.full, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state):
        for k, v in state["arrays"].items():
            getattr(self, k)[: len(v)] = v.numpy()
        self.pos, self.full, self.rng.bit_generator.state = state["pos"], state["full"], state["rng"]

    def sample(self, batch_size):
        idx = self.rng.integers(0, self.size if self.full else self.pos, size=batch_size)
        arrays = (self.obs, self.actions, self.next_obs, self.dones, self.rewards) + ((self.u,) if self.u.size else ())
        return [torch.from_numpy(a[idx]).to(self.device) for a in arrays]  # with u last where it is kept


def critic_loss(actor, qf1, qf2, qf1_target, qf2_target, alpha, gamma, b_obs, b_actions, b_next_obs, b_dones,
                b_rewards, eps, model_loss=0.0, state_dim=0, next_u=None, low=None, high=None):
    """Soft Bellman residuals of both critics; eps is the N(0, 1) draw of the next actions. With ``model_loss``
    the loss adds that weight times both next-state heads' squared error on o_{t+1} - o_t (the first ``state_dim``
    columns), divided by the batch's variance of it (so 1 is no better than its mean); that error is returned.
    With ``next_u`` (--bootstrap-noise) the target's next action is pi(s') + next_u, clipped to [low, high]."""
    if model_loss:
        delta = b_next_obs[:, :state_dim] - b_obs[:, :state_dim]  # a terminal row's next_obs is its true last one
        (qf1_a_values, model1), (qf2_a_values, model2) = qf1(b_obs, b_actions, True), qf2(b_obs, b_actions, True)
        scale = delta.var(0).mean().clamp_min(1e-8)
        model_error = (F.mse_loss(model1, delta) + F.mse_loss(model2, delta)) / (2 * scale)
    else:
        qf1_a_values, qf2_a_values, model_error = qf1(b_obs, b_actions), qf2(b_obs, b_actions), None
    with torch.no_grad():
        next_state_actions, next_state_log_pi, _ = actor.get_action(b_next_obs, eps)
        if next_u is not None:  # the next action as the env would execute it under a draw of the next noise
            next_state_actions = next_state_actions + next_u
            if low is not None:
                next_state_actions = torch.clamp(next_state_actions, low, high)
        qf1_next_target = qf1_target(b_next_obs, next_state_actions)
        qf2_next_target = qf2_target(b_next_obs, next_state_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - alpha * next_state_log_pi
        next_q_value = b_rewards.flatten() + (1 - b_dones.flatten()) * gamma * (min_qf_next_target).view(-1)

    qf1_a_values, qf2_a_values = qf1_a_values.view(-1), qf2_a_values.view(-1)
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
    qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
    qf_loss = qf1_loss + qf2_loss + (model_loss * model_error if model_loss else 0.0)
    return qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values, model_error


def actor_loss_fn(actor, qf1, qf2, alpha, b_obs, eps):
    """SAC's policy loss E[alpha log pi(a|s) - min Q(s, a)], a = actor's sample; also log pi (detached)."""
    pi, log_pi, _ = actor.get_action(b_obs, eps)
    qf1_pi = qf1(b_obs, pi)
    qf2_pi = qf2(b_obs, pi)
    min_qf_pi = torch.min(qf1_pi, qf2_pi)
    return ((alpha * log_pi) - min_qf_pi).mean(), log_pi.detach()


def update_critics(actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, gamma, data, eps, bf16=False,
                   model=(0.0, 0), next_u=()):
    """One critic step (LeanRL's update_main): both critics' soft Bellman residuals (``critic_loss``), backward, Adam;
    data = (obs, actions, next_obs, dones, rewards); model = (--model-loss, state_dim); next_u = (u', low, high) with
    --bootstrap-noise, else (). bf16: the loss's hidden layers in bf16 under autocast (fp32 weights, heads, losses
    and targets; each weight cast once per step). Returns the loss terms, Q-values and the next-state error (None
    without --model-loss)."""
    with torch.autocast(eps.device.type, torch.bfloat16, enabled=bf16):  # the backward runs outside, as torch advises
        out = critic_loss(actor, qf1, qf2, qf1_target, qf2_target, alpha, gamma, *data, eps, *model, *next_u)
    q_optimizer.zero_grad()
    out[0].backward()
    q_optimizer.step()
    return out


def update_actor(actor, qf1, qf2, actor_optimizer, alpha, b_obs, eps, tune=None, bf16=False):
    """One actor step (LeanRL's update_pol) with the critics frozen (the loss needs dQ/da only, not the critics'
    weight gradients); then, with tune = (log_alpha, a_optimizer, target_entropy), one alpha step on this actor
    step's log pi (SB3's order; CleanRL draws it again after the step). Returns actor_loss, log_pi, alpha_loss and
    the new alpha. bf16: as in update_critics."""
    q_params = [*qf1.parameters(), *qf2.parameters()]
    for p in q_params:
        p.requires_grad_(False)
    with torch.autocast(eps.device.type, torch.bfloat16, enabled=bf16):
        actor_loss, log_pi = actor_loss_fn(actor, qf1, qf2, alpha, b_obs, eps)
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    for p in q_params:
        p.requires_grad_(True)
    alpha_loss = None
    if tune is not None:
        log_alpha, a_optimizer, target_entropy = tune
        alpha_loss = (-log_alpha.exp() * (log_pi + target_entropy)).mean()
        a_optimizer.zero_grad()
        alpha_loss.backward()
        a_optimizer.step()
        alpha = log_alpha.exp().detach()  # a tensor: no host sync per update
    return actor_loss, log_pi, alpha_loss, alpha


def update_targets(q_target_params, q_params, tau):
    """Polyak averaging in one fused step: target + tau (param - target) = tau param + (1 - tau) target."""
    with torch.no_grad():
        torch._foreach_lerp_(q_target_params, q_params, tau)


def final_observations(next_obs, infos):
    """next_obs with each ending env's true last observation, which SAME_STEP autoreset puts in infos["final_obs"]."""
    real_next_obs = next_obs.copy()
    for idx in np.flatnonzero(infos.get("_final_obs", ())):
        real_next_obs[idx] = infos["final_obs"][idx]
    return real_next_obs


if __name__ == "__main__":
    args = tyro.cli(Args)
    markov_oracle = args.critic_action == "executed" and args.confounder in confounding.MARKOV_KINDS and (
        args.env_id != confounding.LQ_ID)
    experiment.check_args(args, require=[(not args.bootstrap_noise or markov_oracle, (
        f"--bootstrap-noise needs --critic-action executed and --confounder {', '.join(confounding.MARKOV_KINDS)} on "
        "a wrapped env (the noises whose next draw depends on this step's u alone)")),
        (args.bootstrap_noise or not args.bootstrap_marginal, "--bootstrap-marginal needs --bootstrap-noise"),
        (args.history or not args.history_gru, "--history-gru needs --history H >= 1 (the past it reads)")],
        minimum={"history_gru": 0})
    run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = f"runs/{run_name}"
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, monitor_gym=True, save_code=True)
    ckpt = checkpoints.Checkpointer(run_dir, args, __file__)
    resume_state = ckpt.load()  # None: a fresh start
    # resuming, hide the events an interrupted run wrote after its checkpoint
    writer = SummaryWriter(run_dir, purge_step=resume_state["loop"]["global_step"] if resume_state else None)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
    )

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)

    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    bf16 = args.precision == "bf16"  # bf16 matmuls in the updates (experiment.PrecisionArgs)

    # env setup: SAME_STEP autoreset puts the true last observation of an ending step in infos["final_obs"]
    confounder = experiment.confounder_from_args(args)
    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env_id, args.seed + i, i, args.capture_video, run_name, confounder, args.history,
                  args.history_pad)
         for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    assert isinstance(envs.single_action_space, gym.spaces.Box), "only continuous action space is supported"
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))

    state_dim = confounding.state_dim(obs_dim, act_dim, args.history)  # o_t, without the history's columns
    model_dim = state_dim if args.model_loss else 0

    past = (args.history, args.history_gru)  # --history-gru: each network's own HistoryEncoder
    actor = Actor(envs, args.hidden_dim, *past).to(device)
    qf1 = SoftQNetwork(envs, args.hidden_dim, model_dim, *past).to(device)
    qf2 = SoftQNetwork(envs, args.hidden_dim, model_dim, *past).to(device)
    qf1_target = SoftQNetwork(envs, args.hidden_dim, model_dim, *past).to(device)
    qf2_target = SoftQNetwork(envs, args.hidden_dim, model_dim, *past).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_params = list(qf1.parameters()) + list(qf2.parameters())  # a list: it is iterated more than once
    q_target_params = list(qf1_target.parameters()) + list(qf2_target.parameters())
    q_optimizer = optim.Adam(q_params, lr=args.q_lr, fused=True)  # fused: one kernel for all parameters
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.policy_lr, fused=True)

    # Automatic entropy tuning
    if args.autotune:
        target_entropy = -torch.prod(torch.Tensor(envs.single_action_space.shape).to(device)).item()
        log_alpha = torch.zeros(1, requires_grad=True, device=device)
        alpha = log_alpha.exp().detach()  # a tensor: no host sync per update
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr, fused=True)
    else:
        alpha = torch.tensor(args.alpha, device=device)
    if args.compile:
        critic_loss, actor_loss_fn = torch.compile(critic_loss), torch.compile(actor_loss_fn)

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.seed, act_dim if args.bootstrap_noise else 0)
    iv = instruments.ExecutedActionIV(obs_dim, act_dim, args.num_envs, args.iv_lags, *confounding.executed_bounds(
        args.env_id, confounder, envs.single_action_space), device) if args.critic_action == "iv" else None
    if args.bootstrap_noise:  # the bounds the env clips a + u to, and the standard normal source of u'
        def randn(size):
            return torch.randn(size, device=device)
        bounds = [None if b is None else torch.as_tensor(b, dtype=torch.float32, device=device)
                  for b in confounding.executed_bounds(args.env_id, confounder, envs.single_action_space)]

    @torch.no_grad()
    def policy(x):  # the deterministic action tanh(mean), used by every evaluation: no draw, so no training stream moves
        mean, _ = actor(torch.as_tensor(x, dtype=torch.float32, device=device))
        return (torch.tanh(mean) * actor.action_scale + actor.action_bias).cpu().numpy()

    @torch.no_grad()
    def critic(x, a):  # min of the twin critics: the LQ report's argmax_a Q(s, a)
        x, a = (torch.as_tensor(v, dtype=torch.float32, device=device) for v in (x, a))
        return torch.min(qf1(x, a), qf2(x, a)).view(-1).cpu().numpy()

    objects = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
               "q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "rb": rb}
    if args.autotune:
        objects |= {"log_alpha": log_alpha, "a_optimizer": a_optimizer}
    if iv is not None:
        objects["iv"] = iv
    start_time = time.time()
    progress = experiment.Progress(args.total_timesteps, enabled=None if args.progress else False)
    eval_history, train_returns, learning_start_time = [], [], None
    global_step, actor_loss, alpha_loss = 0, torch.tensor(float("nan")), torch.tensor(float("nan"))
    compile_seconds = None

    # TRY NOT TO MODIFY: start the game
    obs, _ = envs.reset(seed=args.seed)
    start_iteration, elapsed_before = 0, 0.0
    if resume_state:
        loop = ckpt.restore(objects, envs, resume_state)
        start_iteration, elapsed_before, obs = loop["iteration"], loop["elapsed"], loop["obs"]
        train_returns, eval_history = loop["train_returns"], loop["eval_history"]
        if args.autotune:
            alpha = log_alpha.exp().detach()
    for iteration in range(start_iteration, args.total_timesteps // args.num_envs):
        global_step = iteration * args.num_envs
        # ALGO LOGIC: put action logic here
        if global_step < args.learning_starts:
            actions = np.array([envs.single_action_space.sample() for _ in range(envs.num_envs)])
        else:
            with torch.no_grad():
                eps = torch.randn(envs.num_envs, act_dim, device=device)  # the draw behind the action
                actions, _, _ = actor.get_action(torch.Tensor(obs).to(device), eps)
            actions = actions.cpu().numpy()

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        if "final_info" in infos and "episode" in infos["final_info"]:
            for i in np.flatnonzero(infos["final_info"]["_episode"]):
                episodic_return = float(infos["final_info"]["episode"]["r"][i])
                train_returns.append(episodic_return)
                writer.add_scalar("charts/episodic_return", episodic_return, global_step)
                writer.add_scalar("charts/episodic_length", infos["final_info"]["episode"]["l"][i], global_step)

        # TRY NOT TO MODIFY: a truncated episode bootstraps from its true last observation (done = terminations)
        real_next_obs = final_observations(next_obs, infos)
        # the critics learn from the nominal action, or from the executed a + u with --critic-action executed
        critic_actions = confounding.executed_actions(actions, infos) if args.critic_action == "executed" else actions
        rb.add(obs, real_next_obs, critic_actions, rewards, terminations,
               confounding.step_infos(infos, "u", np.zeros_like(actions)) if args.bootstrap_noise else None)
        if iv is not None:  # --critic-action iv: this step's 2SLS moments, its exploration draws the instruments
            draws = eps.cpu().numpy() if global_step >= args.learning_starts else (  # random: the action in [-1, 1]
                actions - actor.action_bias.cpu().numpy()) / actor.action_scale.cpu().numpy()
            iv.observe(obs, actions, real_next_obs, draws, terminations | truncations)
            if not iv.fitted or (global_step + args.num_envs) // args.iv_frequency > global_step // args.iv_frequency:
                iv.fit()

        # TRY NOT TO MODIFY: CRUCIAL step easy to overlook
        obs = next_obs

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            learning_start_time = learning_start_time or (time.time(), global_step)
            update_start = time.time()
            data = rb.sample(args.batch_size)
            b_obs, b_u = data[0], data.pop() if args.bootstrap_noise else None
            if iv is not None:  # the critics learn from the estimated executed action
                nominal, data[1] = data[1], iv.executed(data[0], data[1], data[2])
            qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values, model_error = update_critics(
                actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, args.gamma, data,
                torch.randn(args.batch_size, act_dim, device=device), bf16, (args.model_loss, state_dim),
                (confounder.marginal_draws(args.batch_size, (act_dim,), randn) if args.bootstrap_marginal
                 else confounder.next_draws(b_u, randn), *bounds) if args.bootstrap_noise else ())

            if iteration % args.policy_frequency == 0:  # TD 3 Delayed update support
                for _ in range(
                    args.policy_frequency
                ):  # compensate for the delay by doing 'actor_update_interval' instead of 1
                    actor_loss, log_pi, alpha_loss, alpha = update_actor(
                        actor, qf1, qf2, actor_optimizer, alpha, b_obs, torch.randn(args.batch_size, act_dim, device=device),
                        (log_alpha, a_optimizer, target_entropy) if args.autotune else None, bf16)

            # update the target networks
            if iteration % args.target_network_frequency == 0:
                update_targets(q_target_params, q_params, args.tau)
            if compile_seconds is None and args.compile and iteration % args.policy_frequency == 0:
                compile_seconds = time.time() - update_start  # the first full update compiles both losses

            if iteration % 100 == 0:
                writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), global_step)
                writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                writer.add_scalar("losses/qf_loss", (qf1_loss + qf2_loss).item() / 2.0, global_step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                writer.add_scalar("losses/alpha", alpha.item(), global_step)
                writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
                if args.autotune:
                    writer.add_scalar("losses/alpha_loss", alpha_loss.item(), global_step)
                if iv is not None:  # the spread of the estimated u = a~ - a (the confounder's std, when exact)
                    writer.add_scalar("losses/iv_u_std", (data[1] - nominal).std().item(), global_step)
                if model_error is not None:  # --model-loss: the heads' error, as a share of the change's variance
                    writer.add_scalar("losses/model_error", model_error.item(), global_step)

        if args.eval_frequency and (global_step + args.num_envs) // args.eval_frequency > global_step // args.eval_frequency:
            experiment.periodic_evaluation(policy, args, writer, global_step + args.num_envs, eval_history,
                                            critic, envs)
        progress.update(global_step + args.num_envs, train_returns[-1] if train_returns else None)
        if ckpt.due(global_step + args.num_envs):  # at the end of a step: what it captures resumes exactly
            ckpt.save(ckpt.capture(objects, envs, iteration=iteration + 1, global_step=global_step + args.num_envs,
                                   obs=obs, train_returns=train_returns, eval_history=eval_history, 
                                   elapsed=elapsed_before + time.time() - start_time), global_step + args.num_envs)
            if ckpt.stop_requested:
                progress.close()
                writer.close()
                envs.close()
                sys.exit(checkpoints.EXIT_INTERRUPTED)

    global_step = args.total_timesteps // args.num_envs * args.num_envs
    progress.close()
    wall_time = elapsed_before + time.time() - start_time
    fields = {
        "global_step": global_step,
        "device": str(next(actor.parameters()).device),  # where the networks (and the batches they took) lived
        "wall_time": wall_time,
        "checkpoints": ckpt.report(),
        "sps": global_step / wall_time,
        "sps_learning": (global_step - learning_start_time[1]) / (time.time() - learning_start_time[0])
        if learning_start_time else None,
        "train": {"episodes": len(train_returns), "last_returns": train_returns[-10:],
                  "mean_last_returns": float(np.mean(train_returns[-10:])) if train_returns else None},
        "compile_seconds": compile_seconds,
    }
    if iv is not None:  # the fitted dynamics s' = A s + B a + c (ConfoundedLQ-v0: A = 1, B = beta when unbiased)
        fields["iv"] = {"lags": iv.lags, "rows": iv.count, "state_matrix": iv.state_matrix,
                        "action_matrix": iv.action_matrix}
    # a late failure must not lose the run: weights first, then the evaluation, and the summary either way
    if args.save_model:
        model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
        torch.save((actor.state_dict(), qf1.state_dict(), qf2.state_dict()), model_path)
        print(f"model saved to {model_path}")
        fields["model_path"] = model_path
    try:
        fields["eval"] = experiment.final_evaluation(policy, args) | {"periodic": eval_history}
        if args.env_id == confounding.LQ_ID:
            fields["lq"] = experiment.lq_report(policy, args, envs, critic)
    finally:
        path = experiment.write_summary(run_dir, args, **fields)
        ckpt.remove()  # complete: the summary holds the results
        envs.close()
        writer.close()
    print(f"clean {fields['eval']['clean']['mean']:.1f}  confounded {fields['eval']['confounded']['mean']:.1f}  "
          f"({global_step} steps, {fields['sps']:.0f} steps/s); summary: {path}")
