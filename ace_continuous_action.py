# ACE after the paper (Ji et al., ICML 2024, "Off-Policy Actor-Critic with Causality-Aware Entropy Regularization")
# and its official code's defaults, on this project's sac_continuous_action.py.
"""ACE, the DoSAC paper's causal baseline: SAC whose entropy terms weight each action dimension by its causal effect
on the reward, plus a gradient-dormancy-guided soft reset of the networks.

Differs from ``sac_continuous_action.py`` in: every ``--causal-sample-interval`` steps a causal discovery on the
most recent ``--causal-sample-size`` transitions of [s, a, r] gives the reward's coefficients on the action
dimensions, w = |A| softmax(coefficients), which weight the per-dimension log-probabilities (tanh correction
included) in the actor, critic-target and alpha losses; every ``--reset-interval`` updates, the networks move
toward a fresh initialisation by a factor set by the policy's gradient dormancy; ACE's defaults (3 x 1024, lr
3e-4, batch 512, 10k random steps), or the DoSAC paper's architecture with ``--dosac-arch``.

    python ace_continuous_action.py --env-id Hopper-v4 --causal-method sink_lasso --total-timesteps 100000
"""
import copy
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


@dataclass
class Args(experiment.RunArgs, experiment.PrecisionArgs):
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""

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
    batch_size: int = 512
    """the batch size of sample from the reply memory (ACE's)"""
    learning_starts: int = 10000
    """timestep to start learning (uniform random actions before)"""
    policy_lr: float = 3e-4
    """the learning rate of the policy network optimizer (ACE's)"""
    q_lr: float = 3e-4
    """the learning rate of the Q network network optimizer (ACE's)"""
    hidden_dim: int = 1024
    """width of the hidden layers of actor and critics (ACE's)"""
    num_layers: int = 3
    """number of hidden layers of actor and critics (ACE's)"""
    policy_frequency: int = 2
    """the frequency of training policy and alpha (delayed; ACE's 2)"""
    target_network_frequency: int = 2
    """the frequency of updates for the target nerworks (ACE's 2)"""
    alpha: float = 0.2
    """Entropy regularization coefficient."""
    autotune: bool = True
    """automatic tuning of the entropy coefficient"""

    # ACE specific arguments
    causal_method: str = "directlingam"
    """directlingam (ACE's; `pip install -e .[ace]`), or sink_lasso: least squares of r on [s, a], exact when the
    reward is last in the causal order (DirectLiNGAM is infeasible on Humanoid's 376 dimensions)"""
    causal_sample_interval: int = 10000
    """steps between two causal discoveries (ACE's 10k)"""
    causal_sample_size: int = 10000
    """the most recent transitions each discovery uses (ACE's 10k)"""
    reset_interval: int = 100000
    """gradient updates between two dormancy-guided soft resets (ACE's 100k)"""
    dormant_threshold: float = 0.05
    """a neuron is dormant when its gradient norm is below this fraction of its layer's mean (ACE's)"""
    dosac_arch: bool = False
    """the DoSAC paper's architecture instead of ACE's: 2 x 512, lr 1e-3, batch 256 (overrides those flags)"""

    # What the critics learn from (docs/dosac.md, "Where the bias lives")
    critic_action: str = "nominal"
    """the action the critics learn from: the agent's nominal a, or the executed a + u (info["executed_action"]; an
    oracle on a simulator, exact where the actuator's output is measured: docs/dosac.md, "Where the bias lives")"""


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
def mlp(n_in, hidden_dim, num_layers):
    """num_layers hidden Linear + ReLU layers (ACE uses 3 of 1024)."""
    layers, width = [], n_in
    for _ in range(num_layers):
        layers += [nn.Linear(int(width), hidden_dim), nn.ReLU()]
        width = hidden_dim
    return nn.Sequential(*layers)


class SoftQNetwork(nn.Module):
    def __init__(self, env, hidden_dim=256, num_layers=2):
        super().__init__()
        n_in = np.array(env.single_observation_space.shape).prod() + np.prod(env.single_action_space.shape)
        self.trunk = mlp(n_in, hidden_dim, num_layers)
        self.fc_out = nn.Linear(hidden_dim, 1)

    def forward(self, x, a):
        x = self.trunk(torch.cat([x, a], 1))
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the output layer stays fp32
            return self.fc_out(x.float())


LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    def __init__(self, env, hidden_dim=256, num_layers=2):
        super().__init__()
        self.trunk = mlp(np.array(env.single_observation_space.shape).prod(), hidden_dim, num_layers)
        self.fc_mean = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        self.fc_logstd = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        # action rescaling
        high, low = env.single_action_space.high, env.single_action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        x = self.trunk(x)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the heads and log-density stay fp32
            x = x.float()
            mean = self.fc_mean(x)
            log_std = self.fc_logstd(x)
        log_std = torch.tanh(log_std)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # From SpinUp / Denis Yarats
        return mean, log_std

    def get_action(self, x, weights):
        """The action, its causality-weighted log-probability sum_d w_d log pi_d(a_d | s) (B, 1), and tanh(mean)."""
        mean, log_std = self(x)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std)
        x_t = normal.rsample()  # for reparameterization trick (mean + std * N(0,1))
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = normal.log_prob(x_t)
        # Enforcing Action Bound
        log_prob -= torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        log_prob = (weights * log_prob).sum(1, keepdim=True)  # ACE: each dimension weighted by its causal effect
        mean = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob, mean


def causal_weights(states, actions, rewards, method, seed=0):
    """ACE's weights from [s, a, r] rows: the reward's causal coefficients b on the action dimensions, then
    |A| softmax(b) (positive, summing to |A|; all ones when every b is equal)."""
    data = np.concatenate([states, actions, rewards.reshape(-1, 1)], 1).astype(np.float64)
    n_s, n_a = states.shape[1], actions.shape[1]
    if method == "directlingam":
        import lingam

        model = lingam.DirectLiNGAM(random_state=seed)
        model.fit(data)
        b = model.adjacency_matrix_[-1, n_s:n_s + n_a]  # row: the reward; columns: its direct causes
    else:  # sink_lasso: with r last in the causal order, its row is the regression of r on all the rest
        x = data[:, :-1] - data[:, :-1].mean(0)
        coef = np.linalg.lstsq(x, data[:, -1] - data[:, -1].mean(), rcond=None)[0]
        b = coef[n_s:n_s + n_a]
    e = np.exp(b - b.max())
    return n_a * e / e.sum()


def dormant_ratio(module, threshold=0.05):
    """Gradient dormancy: the fraction of hidden neurons whose gradient norm (over their incoming weights and bias)
    is below threshold x their layer's mean, over the Linear layers of module's trunk."""
    dormant, total = 0, 0
    for layer in module.trunk:
        if isinstance(layer, nn.Linear) and layer.weight.grad is not None:
            score = layer.weight.grad.pow(2).sum(1)
            if layer.bias.grad is not None:
                score = score + layer.bias.grad.pow(2)
            score = score.sqrt()
            dormant += int((score < threshold * score.mean()).sum())
            total += score.numel()
    return dormant / total if total else float("nan")  # nan before the first actor update


@torch.no_grad()
def soft_reset(nets, optimizers, factor, seed):
    """ACE's reset: theta <- factor theta + (1 - factor) theta_0 for every net, theta_0 a fresh initialisation of
    the same architecture (drawn from torch.Generator seeded by seed), then every optimizer's state cleared."""
    generator = torch.Generator().manual_seed(seed)
    for net in nets:
        fresh = copy.deepcopy(net)
        for layer in fresh.modules():
            if isinstance(layer, nn.Linear):  # nn.Linear's own init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=generator) * 2 * bound - bound)
                layer.bias.copy_(torch.rand(layer.bias.shape, generator=generator) * 2 * bound - bound)
        for p, p0 in zip(net.parameters(), fresh.parameters()):
            p.lerp_(p0, 1.0 - factor)  # = factor p + (1 - factor) p0
    for opt in optimizers:
        opt.state.clear()


def lingam_available():
    try:
        import lingam  # noqa: F401
    except ImportError:
        return False
    return True


class ReplayBuffer:
    """Transitions in preallocated arrays; uniform sampling from the buffer's own seeded generator."""

    def __init__(self, size, obs_dim, act_dim, device, seed):
        self.size, self.device, self.pos, self.full = size, device, 0, False
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros((size, act_dim), dtype=np.float32)
        self.rewards = np.zeros((size, 1), dtype=np.float32)
        self.dones = np.zeros((size, 1), dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, actions, rewards, dones):
        for i in range(len(obs)):  # one row per env
            self.obs[self.pos], self.next_obs[self.pos], self.actions[self.pos] = obs[i], next_obs[i], actions[i]
            self.rewards[self.pos], self.dones[self.pos] = rewards[i], dones[i]
            self.pos = (self.pos + 1) % self.size
            self.full = self.full or self.pos == 0

    def recent(self, n):
        """The last n transitions added (obs, actions, rewards), oldest first."""
        count = self.size if self.full else self.pos
        idx = (self.pos - 1 - np.arange(min(n, count))[::-1]) % self.size
        return self.obs[idx], self.actions[idx], self.rewards[idx, 0]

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
        return [torch.from_numpy(a[idx]).to(self.device) for a in (self.obs, self.actions, self.next_obs,
                                                                  self.dones, self.rewards)]


def update_critics(actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, gamma, weights, data, bf16=False):
    """One step of both critics on the soft Bellman target with ACE's causality-weighted entropy; data = (obs,
    actions, next_obs, dones, rewards). bf16: the hidden layers in bf16 under autocast (fp32 weights, heads, targets,
    losses and log-densities). Returns the loss terms and Q-values for logging."""
    b_obs, b_actions, b_next_obs, b_dones, b_rewards = data
    with torch.no_grad(), torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):
        next_state_actions, next_state_log_pi, _ = actor.get_action(b_next_obs, weights)
        qf1_next_target = qf1_target(b_next_obs, next_state_actions)
        qf2_next_target = qf2_target(b_next_obs, next_state_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - alpha * next_state_log_pi
        next_q_value = b_rewards.flatten() + (1 - b_dones.flatten()) * gamma * (min_qf_next_target).view(-1)

    with torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):  # the backward runs outside, as torch advises
        qf1_a_values = qf1(b_obs, b_actions).view(-1)
        qf2_a_values = qf2(b_obs, b_actions).view(-1)
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
    qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
    qf_loss = qf1_loss + qf2_loss

    # optimize the model
    q_optimizer.zero_grad()
    qf_loss.backward()
    q_optimizer.step()
    return qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values


def update_actor(actor, qf1, qf2, actor_optimizer, alpha, weights, b_obs, tune=None, bf16=False):
    """One actor step on E[alpha sum_d w_d log pi_d - min Q]; then, with tune = (log_alpha, a_optimizer,
    target_entropy), one alpha step on a fresh draw after the actor step (CleanRL's order). Returns actor_loss,
    alpha_loss and the new alpha. bf16: as in update_critics."""
    with torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):
        pi, log_pi, _ = actor.get_action(b_obs, weights)
        qf1_pi = qf1(b_obs, pi)
        qf2_pi = qf2(b_obs, pi)
    min_qf_pi = torch.min(qf1_pi, qf2_pi)
    actor_loss = ((alpha * log_pi) - min_qf_pi).mean()

    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()

    alpha_loss = None
    if tune is not None:
        log_alpha, a_optimizer, target_entropy = tune
        with torch.no_grad():
            _, log_pi, _ = actor.get_action(b_obs, weights)
        alpha_loss = (-log_alpha.exp() * (log_pi + target_entropy)).mean()

        a_optimizer.zero_grad()
        alpha_loss.backward()
        a_optimizer.step()
        alpha = log_alpha.exp().item()
    return actor_loss, alpha_loss, alpha


def update_targets(pairs, tau):
    """Polyak averaging, CleanRL's per-tensor loop: target <- tau param + (1 - tau) target, for each (net, target)."""
    for net, target in pairs:
        for param, target_param in zip(net.parameters(), target.parameters()):
            target_param.data.copy_(tau * param.data + (1 - tau) * target_param.data)


def final_observations(next_obs, infos):
    """next_obs with each ending env's true last observation, which SAME_STEP autoreset puts in infos["final_obs"]."""
    real_next_obs = next_obs.copy()
    for idx in np.flatnonzero(infos.get("_final_obs", ())):
        real_next_obs[idx] = infos["final_obs"][idx]
    return real_next_obs


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.dosac_arch:  # the DoSAC paper's Table 3, for like-for-like rows
        args.hidden_dim, args.num_layers, args.policy_lr, args.q_lr, args.batch_size = 512, 2, 1e-3, 1e-3, 256
    experiment.check_args(
        args,
        choices={"causal_method": ("directlingam", "sink_lasso")},
        minimum={"causal_sample_interval": 1, "causal_sample_size": 2, "reset_interval": 1, "num_layers": 1},
        require=[(args.causal_method != "directlingam" or lingam_available(),
                  "--causal-method directlingam needs the lingam package: pip install -e '.[ace]' "
                  "(or use --causal-method sink_lasso)")],
    )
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

    actor = Actor(envs, args.hidden_dim, args.num_layers).to(device)
    qf1 = SoftQNetwork(envs, args.hidden_dim, args.num_layers).to(device)
    qf2 = SoftQNetwork(envs, args.hidden_dim, args.num_layers).to(device)
    qf1_target = SoftQNetwork(envs, args.hidden_dim, args.num_layers).to(device)
    qf2_target = SoftQNetwork(envs, args.hidden_dim, args.num_layers).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.policy_lr)

    # Automatic entropy tuning
    if args.autotune:
        target_entropy = -torch.prod(torch.Tensor(envs.single_action_space.shape).to(device)).item()
        log_alpha = torch.zeros(1, requires_grad=True, device=device)
        alpha = log_alpha.exp().item()
        a_optimizer = optim.Adam([log_alpha], lr=args.q_lr)
    else:
        alpha = args.alpha

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.seed)
    weights = torch.ones(act_dim, device=device)  # ACE: initial causal weights are ones
    n_updates, n_resets, dormant, causal_seconds = 0, 0, float("nan"), []

    @torch.no_grad()
    def policy(x):  # the deterministic action tanh(mean), used by every evaluation: no draw, so no training stream moves
        mean, _ = actor(torch.as_tensor(x, dtype=torch.float32, device=device))
        return (torch.tanh(mean) * actor.action_scale + actor.action_bias).cpu().numpy()

    @torch.no_grad()
    def critic(x, a):  # min of the twin critics: the LQ report's argmax_a Q(s, a)
        x, a = (torch.as_tensor(v, dtype=torch.float32, device=device) for v in (x, a))
        return torch.min(qf1(x, a), qf2(x, a)).view(-1).cpu().numpy()

    objects = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
               "q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "rb": rb, "weights": weights}
    if args.autotune:
        objects |= {"log_alpha": log_alpha, "a_optimizer": a_optimizer}
    start_time = time.time()
    progress = experiment.Progress(args.total_timesteps, enabled=None if args.progress else False)
    eval_history, train_returns, learning_start_time = [], [], None
    global_step, actor_loss, alpha_loss = 0, torch.tensor(float("nan")), torch.tensor(float("nan"))

    # TRY NOT TO MODIFY: start the game
    obs, _ = envs.reset(seed=args.seed)
    start_iteration, elapsed_before = 0, 0.0
    if resume_state:
        loop = ckpt.restore(objects, envs, resume_state)
        start_iteration, elapsed_before, obs = loop["iteration"], loop["elapsed"], loop["obs"]
        train_returns, eval_history = loop["train_returns"], loop["eval_history"]
        n_updates, n_resets, dormant, causal_seconds = loop["n_updates"], loop["n_resets"], loop["dormant"], loop["causal_seconds"]
        if args.autotune:
            alpha = log_alpha.exp().detach()
    for iteration in range(start_iteration, args.total_timesteps // args.num_envs):
        global_step = iteration * args.num_envs
        # ALGO LOGIC: put action logic here
        if global_step < args.learning_starts:
            actions = np.array([envs.single_action_space.sample() for _ in range(envs.num_envs)])
        else:
            actions, _, _ = actor.get_action(torch.Tensor(obs).to(device), weights)
            actions = actions.detach().cpu().numpy()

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
        rb.add(obs, real_next_obs, critic_actions, rewards, terminations)

        # TRY NOT TO MODIFY: CRUCIAL step easy to overlook
        obs = next_obs

        # ACE: causal weights of the action dimensions on the reward, from the most recent transitions
        if (global_step + args.num_envs) // args.causal_sample_interval > global_step // args.causal_sample_interval:
            t0 = time.time()
            w = causal_weights(*rb.recent(args.causal_sample_size), args.causal_method, args.seed)
            causal_seconds.append(time.time() - t0)
            weights.copy_(torch.as_tensor(w, dtype=torch.float32))  # in place: the checkpoint holds this tensor
            for d in range(act_dim):
                writer.add_scalar(f"losses/causal_weight_{d}", w[d], global_step)

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            learning_start_time = learning_start_time or (time.time(), global_step)
            n_updates += 1
            data = rb.sample(args.batch_size)
            qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values = update_critics(
                actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, args.gamma, weights, data, bf16)

            if iteration % args.policy_frequency == 0:  # ACE: one actor and alpha update every policy_frequency
                actor_loss, alpha_loss, alpha = update_actor(
                    actor, qf1, qf2, actor_optimizer, alpha, weights, data[0],
                    tune=(log_alpha, a_optimizer, target_entropy) if args.autotune else None, bf16=bf16)

            # update the target networks
            if iteration % args.target_network_frequency == 0:
                update_targets(((qf1, qf1_target), (qf2, qf2_target)), args.tau)

            # ACE: dormancy-guided soft reset of policy, critics and target critics; optimizer state cleared
            if n_updates % args.reset_interval == 0 or iteration % 100 == 0:
                dormant = dormant_ratio(actor, args.dormant_threshold)  # the actor's gradients of its last update
            if n_updates % args.reset_interval == 0:
                factor = float(np.clip(1.0 - dormant, 0.2, 0.9)) if np.isfinite(dormant) else 0.9
                soft_reset((actor, qf1, qf2, qf1_target, qf2_target), (actor_optimizer, q_optimizer), factor,
                           args.seed + n_updates)
                n_resets += 1
                writer.add_scalar("charts/reset_factor", factor, global_step)

            if iteration % 100 == 0:
                writer.add_scalar("charts/dormant_ratio", dormant, global_step)
                writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                writer.add_scalar("losses/qf2_values", qf2_a_values.mean().item(), global_step)
                writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                writer.add_scalar("losses/qf2_loss", qf2_loss.item(), global_step)
                writer.add_scalar("losses/qf_loss", qf_loss.item() / 2.0, global_step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                writer.add_scalar("losses/alpha", alpha, global_step)
                writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)
                if args.autotune:
                    writer.add_scalar("losses/alpha_loss", alpha_loss.item(), global_step)

        if args.eval_frequency and (global_step + args.num_envs) // args.eval_frequency > global_step // args.eval_frequency:
            experiment.periodic_evaluation(policy, args, writer, global_step + args.num_envs, eval_history,
                                            critic, envs)
        progress.update(global_step + args.num_envs, train_returns[-1] if train_returns else None)
        if ckpt.due(global_step + args.num_envs):  # at the end of a step: what it captures resumes exactly
            ckpt.save(ckpt.capture(objects, envs, iteration=iteration + 1, global_step=global_step + args.num_envs,
                                   obs=obs, train_returns=train_returns, eval_history=eval_history, n_updates=n_updates, n_resets=n_resets, dormant=dormant, causal_seconds=causal_seconds, 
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
        "ace": {"causal_weights": weights.tolist(), "resets": n_resets, "updates": n_updates,
                "causal_update_seconds": causal_seconds, "dormant_ratio": dormant},
    }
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
