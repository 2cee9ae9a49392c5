# Deep Deterministic Policy Gradient after CleanRL's ddpg_continuous_action.py
# (https://docs.cleanrl.dev/rl-algorithms/ddpg/), brought to gymnasium >= 1.1 and to this project's protocol.
"""DDPG (Lillicrap et al. 2016), one of the DoSAC paper's baselines.

Differs from CleanRL's script in: gymnasium 1.x SAME_STEP autoreset (true final observations, truncations
bootstrap), ``--num-envs`` (CleanRL's DDPG has one env only), an action confounder during training, evaluation of
the deterministic actor (no exploration noise) clean / confounded / across noise scales, written to
``runs/{run_name}/summary.json``.

    python ddpg_continuous_action.py --env-id Hopper-v4 --total-timesteps 100000
"""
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
    learning_rate: float = 3e-4
    """the learning rate of the optimizer"""
    buffer_size: int = int(1e6)
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """the batch size of sample from the reply memory"""
    exploration_noise: float = 0.1
    """the scale of exploration noise"""
    learning_starts: int = 25000
    """timestep to start learning (uniform random actions before)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed)"""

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
class QNetwork(nn.Module):
    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(np.array(env.single_observation_space.shape).prod() + np.prod(env.single_action_space.shape), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc3 = nn.Linear(256, 1)

    def forward(self, x, a):
        x = torch.cat([x, a], 1)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the output layer stays fp32
            x = self.fc3(x.float())
        return x


class Actor(nn.Module):
    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(np.array(env.single_observation_space.shape).prod(), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mu = nn.Linear(256, np.prod(env.single_action_space.shape))
        # action rescaling
        high, low = env.single_action_space.high, env.single_action_space.low
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        with torch.autocast(x.device.type, enabled=False):  # --precision bf16: the output layer stays fp32
            x = torch.tanh(self.fc_mu(x.float()))
        return x * self.action_scale + self.action_bias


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


def add_exploration_noise(actions, scale):
    """actions + N(0, scale^2), an independent draw for every env and dimension (CleanRL's (act_dim,) draw
    ``torch.normal(0, scale)`` would be shared by all envs of a vector step)."""
    return actions + torch.randn_like(actions) * scale


def update_critic(target_actor, qf1, qf1_target, q_optimizer, gamma, data, bf16=False):
    """One critic step on the target r + gamma (1 - done) Q'(s', mu'(s')) (Lillicrap et al. 2016, Alg. 1); data =
    (obs, actions, next_obs, dones, rewards). bf16: the hidden layers in bf16 under autocast (fp32 weights, output
    layers, targets and losses)."""
    b_obs, b_actions, b_next_obs, b_dones, b_rewards = data
    with torch.no_grad(), torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):
        next_state_actions = target_actor(b_next_obs)
        qf1_next_target = qf1_target(b_next_obs, next_state_actions)
        next_q_value = b_rewards.flatten() + (1 - b_dones.flatten()) * gamma * (qf1_next_target).view(-1)

    with torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):  # the backward runs outside, as torch advises
        qf1_a_values = qf1(b_obs, b_actions).view(-1)
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)

    # optimize the model
    q_optimizer.zero_grad()
    qf1_loss.backward()
    q_optimizer.step()
    return qf1_loss, qf1_a_values


def update_actor(actor, qf1, actor_optimizer, b_obs, bf16=False):
    """One deterministic policy-gradient step on -Q(s, mu(s)); bf16 as above."""
    with torch.autocast(b_obs.device.type, torch.bfloat16, enabled=bf16):
        actor_loss = -qf1(b_obs, actor(b_obs)).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    return actor_loss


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
    experiment.check_args(args)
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

    actor = Actor(envs).to(device)
    qf1 = QNetwork(envs).to(device)
    qf1_target = QNetwork(envs).to(device)
    target_actor = Actor(envs).to(device)
    target_actor.load_state_dict(actor.state_dict())
    qf1_target.load_state_dict(qf1.state_dict())
    q_optimizer = optim.Adam(list(qf1.parameters()), lr=args.learning_rate)
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.learning_rate)

    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high

    @torch.no_grad()
    def policy(x):  # the deterministic actor, without exploration noise, used by every evaluation
        return actor(torch.as_tensor(x, dtype=torch.float32, device=device)).cpu().numpy()

    @torch.no_grad()
    def critic(x, a):  # the critic: the LQ report's argmax_a Q(s, a)
        x, a = (torch.as_tensor(v, dtype=torch.float32, device=device) for v in (x, a))
        return qf1(x, a).view(-1).cpu().numpy()

    objects = {"actor": actor, "target_actor": target_actor, "qf1": qf1, "qf1_target": qf1_target,
               "q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "rb": rb}
    start_time = time.time()
    progress = experiment.Progress(args.total_timesteps, enabled=None if args.progress else False)
    eval_history, train_returns, learning_start_time = [], [], None
    global_step, actor_loss = 0, torch.tensor(float("nan"))

    # TRY NOT TO MODIFY: start the game
    obs, _ = envs.reset(seed=args.seed)
    start_iteration, elapsed_before = 0, 0.0
    if resume_state:
        loop = ckpt.restore(objects, envs, resume_state)
        start_iteration, elapsed_before, obs = loop["iteration"], loop["elapsed"], loop["obs"]
        train_returns, eval_history = loop["train_returns"], loop["eval_history"]
    for iteration in range(start_iteration, args.total_timesteps // args.num_envs):
        global_step = iteration * args.num_envs
        # ALGO LOGIC: put action logic here
        if global_step < args.learning_starts:
            actions = np.array([envs.single_action_space.sample() for _ in range(envs.num_envs)])
        else:
            with torch.no_grad():
                actions = actor(torch.Tensor(obs).to(device))
                actions = add_exploration_noise(actions, actor.action_scale * args.exploration_noise)
                actions = actions.cpu().numpy().clip(low, high)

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

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            learning_start_time = learning_start_time or (time.time(), global_step)
            data = rb.sample(args.batch_size)
            qf1_loss, qf1_a_values = update_critic(target_actor, qf1, qf1_target, q_optimizer, args.gamma, data, bf16)

            if iteration % args.policy_frequency == 0:
                actor_loss = update_actor(actor, qf1, actor_optimizer, data[0], bf16)
                # update the target networks
                update_targets(((actor, target_actor), (qf1, qf1_target)), args.tau)

            if iteration % 100 == 0:
                writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                writer.add_scalar("losses/qf1_loss", qf1_loss.item(), global_step)
                writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)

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
    }
    # a late failure must not lose the run: weights first, then the evaluation, and the summary either way
    if args.save_model:
        model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
        torch.save((actor.state_dict(), qf1.state_dict()), model_path)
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
