# Robust Policy Optimization after CleanRL's rpo_continuous_action.py
# (https://docs.cleanrl.dev/rl-algorithms/rpo/), brought to gymnasium >= 1.1 and to this project's protocol.
"""RPO (Rahman and Xue 2022): PPO with U(-rpo_alpha, rpo_alpha) added to the action mean in the update epochs
only, one of the DoSAC paper's baselines.

Differs from CleanRL's script in: gymnasium 1.x SAME_STEP autoreset; episodes cut by a time limit bootstrap with
gamma V(s_T) (``--no-bootstrap-truncation`` gives CleanRL's behaviour back); observation and reward normalisation
statistics live in the agent (saved with its weights, restored on loading, frozen in evaluation); an action
confounder during training; evaluation of the mean action on raw returns clean / confounded / across noise scales,
written to ``runs/{run_name}/summary.json``.

    python rpo_continuous_action.py --env-id HalfCheetah-v4 --total-timesteps 100000 --rpo-alpha 0.01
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
import torch.optim as optim
import tyro
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter

import checkpoints
import confounding
import experiment


@dataclass
class Args(experiment.RunArgs):
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""

    # Algorithm specific arguments
    env_id: str = "HalfCheetah-v4"
    """the id of the environment"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer"""
    num_envs: int = 1
    """the number of parallel game environments"""
    num_steps: int = 2048
    """the number of steps to run in each environment per policy rollout"""
    anneal_lr: bool = True
    """Toggle learning rate annealing for policy and value networks"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 32
    """the number of mini-batches"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """Toggles advantages normalization"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = True
    """Toggles whether or not to use a clipped loss for the value function, as per the paper."""
    ent_coef: float = 0.0
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    target_kl: float | None = None
    """the target KL divergence threshold"""
    bootstrap_truncation: bool = True
    """a time-limit truncation adds gamma V(s_T) to the last reward; off, it counts as a termination (CleanRL)"""
    rpo_alpha: float = 0.5
    """the alpha parameter for RPO (CleanRL's default; CleanRL recommends 0.01 for Ant, Hopper, HalfCheetah)"""


def make_env(env_id, seed, idx, capture_video, run_name, confounder, history=0, history_pad="zero"):
    def thunk():
        if capture_video and idx == 0:
            env = confounding.make(env_id, confounder, seed, history, history_pad, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = confounding.make(env_id, confounder, seed, history, history_pad)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)  # the Gaussian sample is clipped to the box, then the confounder acts
        env.action_space.seed(seed)
        return env

    return thunk


class RunningMeanStd(nn.Module):
    """Running mean and variance with Chan et al.'s parallel update, as in gymnasium's NormalizeObservation and
    NormalizeReward; kept as buffers so the agent's state_dict saves and restores them."""

    def __init__(self, shape=(), epsilon=1e-4):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(epsilon, dtype=torch.float64))

    def update(self, x):
        x = torch.as_tensor(x, dtype=torch.float64, device=self.mean.device)
        batch_mean, batch_var, batch_count = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + batch_count
        m2 = self.var * self.count + batch_var * batch_count + delta.pow(2) * self.count * batch_count / total
        self.mean += delta * batch_count / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs, rpo_alpha):
        super().__init__()
        self.rpo_alpha = rpo_alpha
        self.critic = nn.Sequential(
            layer_init(nn.Linear(np.array(envs.single_observation_space.shape).prod(), 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(np.array(envs.single_observation_space.shape).prod(), 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, np.prod(envs.single_action_space.shape)), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, np.prod(envs.single_action_space.shape)))
        self.obs_rms = RunningMeanStd(envs.single_observation_space.shape)
        self.return_rms = RunningMeanStd(())

    def normalize(self, x):
        """Raw observations -> the network's input with the current statistics, clipped to +-10 (CleanRL's
        NormalizeObservation + TransformObservation); never updates the statistics."""
        x = torch.as_tensor(x, dtype=torch.float64, device=self.obs_rms.mean.device)
        return ((x - self.obs_rms.mean) / torch.sqrt(self.obs_rms.var + 1e-8)).clamp(-10, 10).float()

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        action_logstd = self.actor_logstd.expand_as(action_mean)
        action_std = torch.exp(action_logstd)
        probs = Normal(action_mean, action_std)
        if action is None:
            action = probs.sample()
        else:  # new to RPO: a random perturbation of the mean, in the update epochs only
            z = torch.empty_like(action_mean).uniform_(-self.rpo_alpha, self.rpo_alpha)
            action_mean = action_mean + z
            probs = Normal(action_mean, action_std)
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def running_return(returns, rewards, terminations, gamma):
    """The discounted return whose running std scales the rewards, as gymnasium's NormalizeReward keeps it:
    returns * gamma * (1 - terminated) + r. A time-limit truncation does not reset it (the MDP did not end)."""
    return returns * gamma * (1 - terminations) + rewards


def bootstrap_truncated(rewards, terminations, truncations, infos, value_fn, gamma):
    """rewards + gamma V(s_T) for the envs whose episode a time limit cut (truncated, not terminated); their true
    last observation s_T is in infos["final_obs"] under SAME_STEP autoreset (SB3's fix for on-policy time limits)."""
    cut = np.flatnonzero(np.logical_and(truncations, ~terminations) & infos.get("_final_obs", False))
    if len(cut) == 0:
        return rewards
    with torch.no_grad():
        values = value_fn(np.stack([infos["final_obs"][i] for i in cut])).view(-1).cpu().numpy()
    rewards = rewards.copy()
    rewards[cut] += gamma * values
    return rewards


if __name__ == "__main__":
    args = tyro.cli(Args)
    batch_size = int(args.num_envs * args.num_steps)
    experiment.check_args(
        args,
        minimum={"num_steps": 1, "num_minibatches": 1, "update_epochs": 1, "rpo_alpha": 0.0},
        require=[
            (batch_size % max(args.num_minibatches, 1) == 0,
             f"--num-minibatches ({args.num_minibatches}) must divide --num-envs x --num-steps ({batch_size})"),
            (args.total_timesteps >= batch_size,
             f"--total-timesteps ({args.total_timesteps}) must be at least one rollout, --num-envs x --num-steps ({batch_size})"),
        ],
    )
    minibatch_size = int(batch_size // args.num_minibatches)
    num_iterations = args.total_timesteps // batch_size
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

    agent = Agent(envs, args.rpo_alpha).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    low, high = envs.single_action_space.low, envs.single_action_space.high

    @torch.no_grad()
    def policy(x):  # the mean action on inputs normalised with the frozen training statistics
        return agent.actor_mean(agent.normalize(x)).cpu().numpy().clip(low, high)

    # ALGO Logic: Storage setup
    obs = torch.zeros((args.num_steps, args.num_envs) + envs.single_observation_space.shape).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs) + envs.single_action_space.shape).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)

    start_time = time.time()
    progress = experiment.Progress(args.total_timesteps, enabled=None if args.progress else False)
    eval_history, train_returns = [], []

    # TRY NOT TO MODIFY: start the game
    global_step = 0
    next_obs_raw, _ = envs.reset(seed=args.seed)
    agent.obs_rms.update(next_obs_raw)
    next_obs = agent.normalize(next_obs_raw)
    next_done = torch.zeros(args.num_envs).to(device)
    discounted_return = np.zeros(args.num_envs)  # for reward normalisation (gymnasium's NormalizeReward)
    objects = {"agent": agent, "optimizer": optimizer}  # the agent holds the normalisation statistics
    start_iteration, elapsed_before = 1, 0.0
    if resume_state:
        loop = ckpt.restore(objects, envs, resume_state)
        start_iteration, elapsed_before, global_step = loop["iteration"], loop["elapsed"], loop["global_step"]
        next_obs, next_done, discounted_return = loop["next_obs"], loop["next_done"], loop["discounted_return"]
        train_returns, eval_history = loop["train_returns"], loop["eval_history"]

    for iteration in range(start_iteration, num_iterations + 1):
        # Annealing the rate if instructed to do so.
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / num_iterations
            lrnow = frac * args.learning_rate
            optimizer.param_groups[0]["lr"] = lrnow

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs_raw, reward, terminations, truncations, infos = envs.step(action.cpu().numpy())
            done = np.logical_or(terminations, truncations)
            # reward scaled by the std of a running discounted return, clipped to +-10 (CleanRL's wrappers)
            discounted_return = running_return(discounted_return, reward, terminations, args.gamma)
            agent.return_rms.update(discounted_return)
            reward = np.clip(reward / np.sqrt(agent.return_rms.var.item() + 1e-8), -10, 10)
            if args.bootstrap_truncation:
                reward = bootstrap_truncated(reward, terminations, truncations, infos,
                                             lambda o: agent.get_value(agent.normalize(o)), args.gamma)
            rewards[step] = torch.tensor(reward).to(device).view(-1)
            agent.obs_rms.update(next_obs_raw)
            next_obs, next_done = agent.normalize(next_obs_raw), torch.Tensor(done).to(device)

            if "final_info" in infos and "episode" in infos["final_info"]:
                for i in np.flatnonzero(infos["final_info"]["_episode"]):
                    episodic_return = float(infos["final_info"]["episode"]["r"][i])
                    train_returns.append(episodic_return)
                    writer.add_scalar("charts/episodic_return", episodic_return, global_step)
                    writer.add_scalar("charts/episodic_length", infos["final_info"]["episode"]["l"][i], global_step)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards).to(device)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                if t == args.num_steps - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch
        b_obs = obs.reshape((-1,) + envs.single_observation_space.shape)
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1,) + envs.single_action_space.shape)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)

        # Optimizing the policy and value network
        b_inds = np.arange(batch_size)
        clipfracs = []
        for epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                end = start + minibatch_size
                mb_inds = b_inds[start:end]

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]

                mb_advantages = b_advantages[mb_inds]
                if args.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                    v_clipped = b_values[mb_inds] + torch.clamp(
                        newvalue - b_values[mb_inds],
                        -args.clip_coef,
                        args.clip_coef,
                    )
                    v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                    v_loss_max = torch.max(v_loss_unclipped, v_loss_clipped)
                    v_loss = 0.5 * v_loss_max.mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[mb_inds]) ** 2).mean()

                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), global_step)

        if args.eval_frequency and global_step // args.eval_frequency > (global_step - batch_size) // args.eval_frequency:
            experiment.periodic_evaluation(policy, args, writer, global_step, eval_history)
        progress.update(global_step, train_returns[-1] if train_returns else None)
        if ckpt.due(global_step):  # at the end of an update: what it captures resumes exactly
            ckpt.save(ckpt.capture(objects, envs, iteration=iteration + 1, global_step=global_step, next_obs=next_obs,
                                   next_done=next_done, discounted_return=discounted_return,
                                   train_returns=train_returns, eval_history=eval_history,
                                   elapsed=elapsed_before + time.time() - start_time), global_step)
            if ckpt.stop_requested:
                progress.close()
                writer.close()
                envs.close()
                sys.exit(checkpoints.EXIT_INTERRUPTED)

    progress.close()
    wall_time = elapsed_before + time.time() - start_time
    fields = {
        "global_step": global_step,
        "device": str(next(agent.parameters()).device),  # where the networks (and the batches they took) lived
        "wall_time": wall_time,
        "checkpoints": ckpt.report(),
        "sps": global_step / wall_time,
        "train": {"episodes": len(train_returns), "last_returns": train_returns[-10:],
                  "mean_last_returns": float(np.mean(train_returns[-10:])) if train_returns else None},
        "obs_rms": {"count": agent.obs_rms.count.item(), "mean": agent.obs_rms.mean.tolist()},
    }
    # a late failure must not lose the run: weights first, then the evaluation, and the summary either way
    if args.save_model:
        model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
        torch.save(agent.state_dict(), model_path)  # with obs_rms and return_rms: Agent.load_state_dict restores them
        print(f"model saved to {model_path}")
        fields["model_path"] = model_path
    try:
        fields["eval"] = experiment.final_evaluation(policy, args) | {"periodic": eval_history}
        if args.env_id == confounding.LQ_ID:
            fields["lq"] = experiment.lq_report(policy, args, envs)
    finally:
        path = experiment.write_summary(run_dir, args, **fields)
        ckpt.remove()  # complete: the summary holds the results
        envs.close()
        writer.close()
    print(f"clean {fields['eval']['clean']['mean']:.1f}  confounded {fields['eval']['confounded']['mean']:.1f}  "
          f"({global_step} steps, {fields['sps']:.0f} steps/s); summary: {path}")
