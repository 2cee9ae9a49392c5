# DoSAC, designed from the paper's equations (../shared/paper/dosac.tex; no public code of the authors exists),
# on this project's sac_continuous_action.py (itself CleanRL's SAC on gymnasium >= 1.1).
"""DoSAC: Do-Calculus Soft Actor-Critic with Backdoor Adjustment (paper section 3, Algorithm 1, Lemma 1).

Differs from ``sac_continuous_action.py`` in: a Backdoor Reconstructor p_phi(s_{t-1}, a_{t-1} | s_t), an
Interventional Actor p_theta(a_t | s_t, s_{t-1}, a_{t-1}), actions drawn by Algorithm 1, log pi(a | do(s)) in the
critic target, actor and alpha losses, a replay buffer that stores each transition's past, and the paper's
hyper-parameters as defaults. ``--z-source`` chooses where the pseudo-past comes from: ``recon_self`` (the paper;
the mixture then collapses to the observational policy, docs/dosac.md "P1"), ``recon_shuffled`` or ``buffer`` (the
marginal the backdoor formula asks for).

    python dosac_continuous_action.py --env-id Hopper-v4 --total-timesteps 100000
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
    policy_lr: float = 1e-3
    """the learning rate of the policy network optimizer (paper Table 3; CleanRL's SAC uses 3e-4)"""
    q_lr: float = 1e-3
    """the learning rate of the Q network network optimizer (paper Table 3)"""
    hidden_dim: int = 512
    """width of the two hidden layers of actor, critics and reconstructor (paper Table 3; CleanRL's SAC uses 256)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed)"""
    target_network_frequency: int = 1  # Denis Yarats' implementation delays this by 2.
    """the frequency of updates for the target nerworks"""
    alpha: float = 0.2
    """Entropy regularization coefficient."""
    autotune: bool = True
    """automatic tuning of the entropy coefficient"""

    # DoSAC specific arguments
    z_source: str = "recon_self"
    """where the pseudo-past z = (s_{t-1}, a_{t-1}) comes from: recon_self (paper, z ~ p_phi(.|s)), recon_shuffled
    (z ~ p_phi(.|s~), s~ another buffer state), buffer (the real past of random buffer rows)"""
    n_pseudo_past: int = 0
    """K: 0 is the paper's one-sample log pi(a|do(s)); K > 0 the (K+1)-sample semi-implicit bound"""
    backdoor_action: str = "nominal"
    """a_{t-1} stored in z: the agent's nominal action, or the executed a + u (the wrapper's info)"""
    recon_lr: float = 1e-3
    """the learning rate of the Backdoor Reconstructor's own optimizer (paper Table 3's learning rate)"""
    eval_z_samples: int = 16
    """M: with z source recon_shuffled or buffer, the deterministic action averages tanh(mean) over M fixed draws of
    z from that source (recon_self uses z = E_phi[z | s], the paper's)"""

    # What the critics learn from (docs/dosac.md, "Where the bias lives")
    critic_action: str = "nominal"
    """the action the critics learn from: the agent's nominal a; the executed a + u (info["executed_action"]; an
    oracle on a simulator, exact where the actuator's output is measured: docs/dosac.md, "Where the bias lives"); or iv, an
    estimate of a + u with u hidden, the agent's own exploration draws as instruments (instruments.py)"""
    iv_lags: int = 0
    """--critic-action iv: the earlier draws d_{t-1} .. d_{t-L} among the instruments (0: ceil(obs_dim/act_dim) + 1)"""
    iv_frequency: int = 1000
    """--critic-action iv: steps between refits of the two-stage least squares (its moments span the whole run)"""
    model_loss: float = 0.0
    """weight of an auxiliary loss on the critics: a linear head on their hidden features predicts the next state's
    change o_{t+1} - o_t, so that the features must infer u from what the agent saw (--history), which the TD
    target alone hardly teaches (docs/confounders.md); 0: off, as in the paper"""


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
class SoftQNetwork(nn.Module):  # Q_psi(s, a), as in SAC
    def __init__(self, env, hidden_dim=256, model_dim=0):
        super().__init__()
        n_in = np.array(env.single_observation_space.shape).prod() + np.prod(env.single_action_space.shape)
        self.fc1 = nn.Linear(n_in, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, 1)
        self.fc_model = nn.Linear(hidden_dim, model_dim) if model_dim else None  # --model-loss: o_{t+1} - o_t

    def forward(self, x, a, model=False):
        """Q(x, a); with ``model`` also the next-state head's prediction from the same features."""
        x = torch.cat([x, a], 1)
        x = F.relu(self.fc1(x), inplace=True)  # in place: a Linear's backward does not need its output
        x = F.relu(self.fc2(x), inplace=True)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the output layers stay fp32
            q = self.fc3(x.float())
            return (q, self.fc_model(x.float())) if model else q


LOG_STD_MAX = 2
LOG_STD_MIN = -5


def z_dim(env):
    """Size of the pseudo-past z = (s_{t-1}, a_{t-1} / action_scale)."""
    return int(np.prod(env.single_observation_space.shape) + np.prod(env.single_action_space.shape))


class Reconstructor(nn.Module):
    """Backdoor Reconstructor p_phi(s_{t-1}, a_{t-1} | s_t): a diagonal Gaussian over z (paper Eq. cond-dists)."""

    def __init__(self, env, hidden_dim=256):
        super().__init__()
        self.fc1 = nn.Linear(np.array(env.single_observation_space.shape).prod(), hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mean = nn.Linear(hidden_dim, z_dim(env))
        self.fc_logstd = nn.Linear(hidden_dim, z_dim(env))

    def forward(self, x):
        x = F.relu(self.fc1(x), inplace=True)
        x = F.relu(self.fc2(x), inplace=True)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the heads and the NLL stay fp32
            x = x.float()
            log_std = torch.tanh(self.fc_logstd(x))
            return self.fc_mean(x), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def sample(self, x, generator=None):
        mean, log_std = self(x)
        return mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=mean.device)

    def nll(self, x, z, mask):
        """Mean Gaussian NLL of the real past z over the rows with a past (mask 1); episode starts are left out."""
        mean, log_std = self(x)
        nll = -torch.distributions.Normal(mean, log_std.exp()).log_prob(z).sum(-1)
        return (nll * mask).sum() / mask.sum().clamp(min=1.0)


def mixture_log_prob(log_probs):
    """log (1/(K+1)) sum_k p(a | s, z_k) from log_probs (K+1, B): the semi-implicit bound on log pi(a | do(s)),
    exact as K -> infinity and above it in expectation for finite K (method notes, section 3)."""
    return torch.logsumexp(log_probs, 0) - math.log(log_probs.shape[0])


class InterventionalActor(nn.Module):
    """Interventional Actor p_theta(a_t | s_t, s_{t-1}, a_{t-1}): CleanRL's tanh-Gaussian actor on [s, z]."""

    def __init__(self, env, hidden_dim=256):
        super().__init__()
        self.fc1 = nn.Linear(np.array(env.single_observation_space.shape).prod() + z_dim(env), hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mean = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        self.fc_logstd = nn.Linear(hidden_dim, np.prod(env.single_action_space.shape))
        # action rescaling
        high, low = env.single_action_space.high, env.single_action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x, z):
        x = torch.cat([x, z], -1)
        x = F.relu(self.fc1(x), inplace=True)
        x = F.relu(self.fc2(x), inplace=True)
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the heads and log-density stay fp32
            x = x.float()
            mean = self.fc_mean(x)
            log_std = self.fc_logstd(x)
        log_std = torch.tanh(log_std)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # From SpinUp / Denis Yarats
        return mean, log_std

    def get_action(self, x, z, extra_z=None, eps=None):
        """Alg. 1, second line: a ~ p_theta(. | s, z) for the drawn z (B, z_dim). Returns the action, log pi(a | do(s))
        (B, 1) and the deterministic action. With extra_z (K, B, z_dim), K more draws of the same z source, the
        log-density is the (K+1)-sample bound; without, the paper's one-sample log p_theta(a | s, z). eps: the N(0, 1)
        draw (B, act_dim), drawn here when not given."""
        mean, log_std = self(x, z)
        std = log_std.exp()
        eps = torch.randn_like(mean) if eps is None else eps
        x_t = mean + std * eps  # for reparameterization trick, = Normal(mean, std).rsample()
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)  # = Normal(mean, std).log_prob(x_t), (B,)
        if extra_z is not None:
            mean_k, log_std_k = self(x.expand(len(extra_z), *x.shape), extra_z)  # (K, B, act_dim)
            normal_k = torch.distributions.Normal(mean_k, log_std_k.exp(), validate_args=False)
            log_prob_k = normal_k.log_prob(x_t).sum(-1)  # (K, B)
            log_prob = mixture_log_prob(torch.cat([log_prob[None], log_prob_k]))  # (B,)
        # Enforcing Action Bound (the same for every z_k: it depends on x_t only)
        log_prob = log_prob - torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6).sum(-1)
        log_prob = log_prob.unsqueeze(1)
        mean = torch.tanh(mean) * self.action_scale + self.action_bias
        return action, log_prob, mean


class ReplayBuffer:
    """Transitions with their past (s_{t-1}, a_{t-1}, has_prev) in preallocated arrays; uniform sampling from the
    buffer's own seeded generator."""

    def __init__(self, size, obs_dim, act_dim, device, seed):
        self.prev_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.prev_actions = np.zeros((size, act_dim), dtype=np.float32)
        self.has_prev = np.zeros((size, 1), dtype=np.float32)
        self.size, self.device, self.pos, self.full = size, device, 0, False
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros((size, act_dim), dtype=np.float32)
        self.rewards = np.zeros((size, 1), dtype=np.float32)
        self.dones = np.zeros((size, 1), dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, actions, rewards, dones, prev_obs, prev_actions, has_prev):
        for i in range(len(obs)):  # one row per env
            self.prev_obs[self.pos], self.prev_actions[self.pos], self.has_prev[self.pos] = prev_obs[i], prev_actions[i], has_prev[i]
            self.obs[self.pos], self.next_obs[self.pos], self.actions[self.pos] = obs[i], next_obs[i], actions[i]
            self.rewards[self.pos], self.dones[self.pos] = rewards[i], dones[i]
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
        return [torch.from_numpy(a[idx]).to(self.device) for a in (self.obs, self.actions, self.next_obs,
                                                                  self.dones, self.rewards, self.prev_obs,
                                                                  self.prev_actions, self.has_prev)]

    def sample_obs(self, n, rng=None):
        """States of n random rows: draws of the state marginal p(s~) (z source recon_shuffled)."""
        idx = (rng or self.rng).integers(0, self.size if self.full else self.pos, size=n)
        return torch.from_numpy(self.obs[idx]).to(self.device)

    def sample_past(self, n, rng=None):
        """The real past z = (s_{t-1}, a_{t-1}) of n random rows that have one: the empirical marginal p(z)."""
        rng, high = rng or self.rng, self.size if self.full else self.pos
        if not self.has_prev[:high].any():
            raise RuntimeError("the replay buffer holds no transition with a past yet")
        idx = rng.integers(0, high, size=n)
        while (redraw := self.has_prev[idx, 0] == 0).any():  # rejection: episode starts are a small fraction
            idx[redraw] = rng.integers(0, high, size=int(redraw.sum()))
        return torch.from_numpy(np.concatenate([self.prev_obs[idx], self.prev_actions[idx]], 1)).to(self.device)


def sample_z(z_source, reconstructor, rb, obs, n, rng=None, generator=None):
    """Alg. 1, first line: n pseudo-pasts per state, (n, B, z_dim), detached (phi learns from its NLL only); rng and
    generator (numpy, torch) replace the buffer's and torch's global ones where given."""
    batch = obs.shape[0]
    if z_source == "buffer":
        return rb.sample_past(n * batch, rng).view(n, batch, -1)
    # recon_self: z ~ p_phi(. | s), the paper's; recon_shuffled: z ~ p_phi(. | s~), s~ ~ p(s), i.e. z ~ p(z)
    s = obs.expand(n, *obs.shape) if z_source == "recon_self" else rb.sample_obs(n * batch, rng).view(n, batch, -1)
    with torch.no_grad():
        return reconstructor.sample(s, generator)



@torch.no_grad()
def deterministic_action(actor, reconstructor, rb, x, z_source, m, seed):
    """The deterministic action of every evaluation: tanh(mean) with z at the reconstructor's mean E_phi[z | s]
    (recon_self, the paper's); in the marginal z sources, where training drew z independently of s, tanh(mean)
    averaged over m draws z_1..z_m from that source's own marginal, the same draws for every row and at every call
    (a generator of its own, seeded by seed), and no action noise drawn: training's random streams are untouched."""
    if z_source == "recon_self":
        xs, zs = x, reconstructor(x)[0]
    else:
        z = sample_z(z_source, reconstructor, rb, x[:1], m, np.random.default_rng(seed + 1),
                     torch.Generator(x.device).manual_seed(seed + 1))  # (M, 1, z_dim)
        xs, zs = x.repeat(m, 1), z.expand(m, len(x), z.shape[-1]).reshape(m * len(x), -1)  # (M * B, .): z_m each row
    mean, _ = actor(xs, zs)
    return (torch.tanh(mean) * actor.action_scale + actor.action_bias).view(-1, len(x), mean.shape[-1]).mean(0)

def next_past(obs, next_obs, backdoor_actions, terminations, truncations):
    """The past (s_{t-1}, a_{t-1}, has_prev) of the next step's transitions, per env: this step's (s, a), or at an
    episode start (SAME_STEP autoreset: next_obs is then s_0) the placeholder (s_0, 0) with has_prev = 0."""
    start = np.logical_or(terminations, truncations)[:, None]
    return (np.where(start, next_obs, obs), np.where(start, 0.0, backdoor_actions).astype(np.float32),
            (~start[:, 0]).astype(np.float32))


def critic_loss(actor, qf1, qf2, qf1_target, qf2_target, alpha, gamma, b_obs, b_actions, b_next_obs, b_dones,
                b_rewards, eps, z_next, model_loss=0.0, state_dim=0):
    """Soft Bellman residuals of both critics; eps is the N(0, 1) draw of the next actions, z_next (K+1, B, z_dim) the
    pseudo-pasts of the next states. With ``model_loss`` the loss adds that weight times both next-state heads'
    squared error on o_{t+1} - o_t (the first ``state_dim`` columns), divided by the batch's variance of it (so 1 is
    no better than its mean); that error is returned."""
    if model_loss:
        delta = b_next_obs[:, :state_dim] - b_obs[:, :state_dim]  # a terminal row's next_obs is its true last one
        (qf1_a_values, model1), (qf2_a_values, model2) = qf1(b_obs, b_actions, True), qf2(b_obs, b_actions, True)
        scale = delta.var(0).mean().clamp_min(1e-8)
        model_error = (F.mse_loss(model1, delta) + F.mse_loss(model2, delta)) / (2 * scale)
    else:
        qf1_a_values, qf2_a_values, model_error = qf1(b_obs, b_actions), qf2(b_obs, b_actions), None
    with torch.no_grad():
        # target r + gamma (1 - d) [min Q'(s', a') - alpha log pi(a' | do(s'))], a' drawn by Alg. 1
        next_state_actions, next_state_log_pi, _ = actor.get_action(b_next_obs, z_next[0], z_next[1:] if len(z_next) > 1 else None, eps)
        qf1_next_target = qf1_target(b_next_obs, next_state_actions)
        qf2_next_target = qf2_target(b_next_obs, next_state_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - alpha * next_state_log_pi
        next_q_value = b_rewards.flatten() + (1 - b_dones.flatten()) * gamma * (min_qf_next_target).view(-1)

    qf1_a_values, qf2_a_values = qf1_a_values.view(-1), qf2_a_values.view(-1)
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
    qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
    qf_loss = qf1_loss + qf2_loss + (model_loss * model_error if model_loss else 0.0)
    return qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values, model_error


def actor_loss_fn(actor, qf1, qf2, alpha, b_obs, eps, z):
    """Lemma 1: SAC's policy loss with pi(. | do(s)) in place of pi(. | s), a drawn by Alg. 1 from the pseudo-pasts z
    (K+1, B, z_dim); also log pi(a | do(s)) (detached)."""
    pi, log_pi, _ = actor.get_action(b_obs, z[0], z[1:] if len(z) > 1 else None, eps)
    qf1_pi = qf1(b_obs, pi)
    qf2_pi = qf2(b_obs, pi)
    min_qf_pi = torch.min(qf1_pi, qf2_pi)
    return ((alpha * log_pi) - min_qf_pi).mean(), log_pi.detach()


def update_critics(actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, gamma, data, eps, z_next, bf16=False,
                   model=(0.0, 0)):
    """One critic step (LeanRL's update_main): both critics' soft Bellman residuals (``critic_loss``), backward, Adam;
    data = (obs, actions, next_obs, dones, rewards); model = (--model-loss, state_dim). bf16: the loss's hidden
    layers in bf16 under autocast (fp32 weights, heads, losses and targets; each weight cast once per step). Returns
    the loss terms, Q-values and the next-state error (None without --model-loss)."""
    with torch.autocast(eps.device.type, torch.bfloat16, enabled=bf16):  # the backward runs outside, as torch advises
        out = critic_loss(actor, qf1, qf2, qf1_target, qf2_target, alpha, gamma, *data, eps, z_next, *model)
    q_optimizer.zero_grad()
    out[0].backward()
    q_optimizer.step()
    return out


def update_actor(actor, qf1, qf2, actor_optimizer, alpha, b_obs, eps, z, tune=None, bf16=False):
    """One actor step (LeanRL's update_pol) with the critics frozen (the loss needs dQ/da only, not the critics'
    weight gradients); then, with tune = (log_alpha, a_optimizer, target_entropy), one alpha step on this actor
    step's log pi (SB3's order; CleanRL draws it again after the step). Returns actor_loss, log_pi, alpha_loss and
    the new alpha. bf16: as in update_critics."""
    q_params = [*qf1.parameters(), *qf2.parameters()]
    for p in q_params:
        p.requires_grad_(False)
    with torch.autocast(eps.device.type, torch.bfloat16, enabled=bf16):
        actor_loss, log_pi = actor_loss_fn(actor, qf1, qf2, alpha, b_obs, eps, z)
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


def update_reconstructor(reconstructor, recon_optimizer, b_obs, b_past, b_has_prev, bf16=False):
    """One step of the Backdoor Reconstructor on the masked NLL of the real past, with its own optimizer; bf16: its
    hidden layers in bf16 (heads and NLL fp32)."""
    with torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):
        reconstructor_nll = reconstructor.nll(b_obs, b_past, b_has_prev.view(-1))
    recon_optimizer.zero_grad()
    reconstructor_nll.backward()
    recon_optimizer.step()
    return reconstructor_nll


def final_observations(next_obs, infos):
    """next_obs with each ending env's true last observation, which SAME_STEP autoreset puts in infos["final_obs"]."""
    real_next_obs = next_obs.copy()
    for idx in np.flatnonzero(infos.get("_final_obs", ())):
        real_next_obs[idx] = infos["final_obs"][idx]
    return real_next_obs


if __name__ == "__main__":
    args = tyro.cli(Args)
    experiment.check_args(args, choices={"z_source": ("recon_self", "recon_shuffled", "buffer"),
                                          "backdoor_action": ("nominal", "executed")}, minimum={"n_pseudo_past": 0, "eval_z_samples": 1})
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

    actor = InterventionalActor(envs, args.hidden_dim).to(device)
    reconstructor = Reconstructor(envs, args.hidden_dim).to(device)
    qf1 = SoftQNetwork(envs, args.hidden_dim, model_dim).to(device)
    qf2 = SoftQNetwork(envs, args.hidden_dim, model_dim).to(device)
    qf1_target = SoftQNetwork(envs, args.hidden_dim, model_dim).to(device)
    qf2_target = SoftQNetwork(envs, args.hidden_dim, model_dim).to(device)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_params = list(qf1.parameters()) + list(qf2.parameters())  # a list: it is iterated more than once
    q_target_params = list(qf1_target.parameters()) + list(qf2_target.parameters())
    q_optimizer = optim.Adam(q_params, lr=args.q_lr, fused=True)  # fused: one kernel for all parameters
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.policy_lr, fused=True)
    recon_optimizer = optim.Adam(list(reconstructor.parameters()), lr=args.recon_lr, fused=True)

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

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.seed)
    iv = instruments.ExecutedActionIV(obs_dim, act_dim, args.num_envs, args.iv_lags, *confounding.executed_bounds(
        args.env_id, confounder, envs.single_action_space), device) if args.critic_action == "iv" else None
    low, high = envs.single_action_space.low, envs.single_action_space.high
    action_bias, action_scale = (high + low) / 2.0, (high - low) / 2.0  # z holds actions in [-1, 1] units
    K = args.n_pseudo_past

    def policy(x):  # the deterministic action, used by every evaluation
        x = torch.as_tensor(x, dtype=torch.float32, device=device)
        return deterministic_action(actor, reconstructor, rb, x, args.z_source, args.eval_z_samples, args.seed).cpu().numpy()

    @torch.no_grad()
    def critic(x, a):  # min of the twin critics: the LQ report's argmax_a Q(s, a)
        x, a = (torch.as_tensor(v, dtype=torch.float32, device=device) for v in (x, a))
        return torch.min(qf1(x, a), qf2(x, a)).view(-1).cpu().numpy()

    objects = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
               "reconstructor": reconstructor, "q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer,
               "recon_optimizer": recon_optimizer, "rb": rb}
    if args.autotune:
        objects |= {"log_alpha": log_alpha, "a_optimizer": a_optimizer}
    if iv is not None:
        objects["iv"] = iv
    start_time = time.time()
    progress = experiment.Progress(args.total_timesteps, enabled=None if args.progress else False)
    eval_history, train_returns, learning_start_time = [], [], None
    global_step, actor_loss, alpha_loss = 0, torch.tensor(float("nan")), torch.tensor(float("nan"))
    causal_entropy, compile_seconds = torch.tensor(float("nan")), None

    # TRY NOT TO MODIFY: start the game
    obs, _ = envs.reset(seed=args.seed)
    # the past at an episode start: (s_0, 0), masked (method notes, section 3)
    prev_obs, prev_actions, has_prev = obs.copy(), np.zeros((args.num_envs, act_dim), np.float32), np.zeros(args.num_envs, np.float32)
    start_iteration, elapsed_before = 0, 0.0
    if resume_state:
        loop = ckpt.restore(objects, envs, resume_state)
        start_iteration, elapsed_before, obs = loop["iteration"], loop["elapsed"], loop["obs"]
        train_returns, eval_history = loop["train_returns"], loop["eval_history"]
        prev_obs, prev_actions, has_prev = loop["prev_obs"], loop["prev_actions"], loop["has_prev"]
        if args.autotune:
            alpha = log_alpha.exp().detach()
    for iteration in range(start_iteration, args.total_timesteps // args.num_envs):
        global_step = iteration * args.num_envs
        # ALGO LOGIC: put action logic here
        if global_step < args.learning_starts:
            actions = np.array([envs.single_action_space.sample() for _ in range(envs.num_envs)])
        else:
            with torch.no_grad():
                b = torch.Tensor(obs).to(device)
                z = sample_z(args.z_source, reconstructor, rb, b, 1)[0]
                eps = torch.randn(envs.num_envs, act_dim, device=device)  # the draw behind the action
                actions, _, _ = actor.get_action(b, z, eps=eps)  # Alg. 1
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
        rb.add(obs, real_next_obs, critic_actions, rewards, terminations, prev_obs, prev_actions, has_prev)
        if iv is not None:  # --critic-action iv: this step's 2SLS moments, its exploration draws the instruments
            draws = eps.cpu().numpy() if global_step >= args.learning_starts else (  # random: the action in [-1, 1]
                actions - action_bias) / action_scale
            iv.observe(obs, actions, real_next_obs, draws, terminations | truncations)
            if not iv.fitted or (global_step + args.num_envs) // args.iv_frequency > global_step // args.iv_frequency:
                iv.fit()
        backdoor_actions = confounding.executed_actions(actions, infos) if args.backdoor_action == "executed" else actions
        prev_obs, prev_actions, has_prev = next_past(obs, next_obs, (backdoor_actions - action_bias) / action_scale,
                                                     terminations, truncations)

        # TRY NOT TO MODIFY: CRUCIAL step easy to overlook
        obs = next_obs

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            learning_start_time = learning_start_time or (time.time(), global_step)
            update_start = time.time()
            data = rb.sample(args.batch_size)
            b_obs, b_next_obs, (b_prev_obs, b_prev_actions, b_has_prev) = data[0], data[2], data[5:]
            if iv is not None:  # the critics learn from the estimated executed action
                nominal, data[1] = data[1], iv.executed(data[0], data[1], data[2])
            reconstructor_nll = update_reconstructor(reconstructor, recon_optimizer, b_obs,
                                                     torch.cat([b_prev_obs, b_prev_actions], 1), b_has_prev, bf16)
            qf_loss, qf1_loss, qf2_loss, qf1_a_values, qf2_a_values, model_error = update_critics(
                actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, args.gamma, data[:5],
                torch.randn(args.batch_size, act_dim, device=device),
                sample_z(args.z_source, reconstructor, rb, b_next_obs, K + 1), bf16, (args.model_loss, state_dim))

            if iteration % args.policy_frequency == 0:  # TD 3 Delayed update support
                for _ in range(
                    args.policy_frequency
                ):  # compensate for the delay by doing 'actor_update_interval' instead of 1
                    actor_loss, log_pi, alpha_loss, alpha = update_actor(
                        actor, qf1, qf2, actor_optimizer, alpha, b_obs, torch.randn(args.batch_size, act_dim, device=device),
                        sample_z(args.z_source, reconstructor, rb, b_obs, K + 1),
                        (log_alpha, a_optimizer, target_entropy) if args.autotune else None, bf16)
                    causal_entropy = -log_pi.mean()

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
                writer.add_scalar("losses/reconstructor_nll", reconstructor_nll.item(), global_step)
                writer.add_scalar("losses/causal_entropy", causal_entropy.item(), global_step)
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
                                   obs=obs, train_returns=train_returns, eval_history=eval_history, prev_obs=prev_obs, prev_actions=prev_actions, has_prev=has_prev, 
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
        torch.save((actor.state_dict(), qf1.state_dict(), qf2.state_dict(), reconstructor.state_dict()), model_path)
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
