"""How much of the hidden noise u_t an agent's observation reveals, before any training or along a trained agent's
own data: the held-out R^2 of u_t fitted on what a ``--history H`` agent observes when it chooses a_t (H = 0: the
state alone), by least squares and by a small MLP. It bounds what memory can give: where H = 1 already reveals
nearly all of u, a longer history or a recurrent encoder adds no information, only an easier or a harder function
to learn.

    python benchmark/history_info.py --env-id Reacher-v4 --confounder episodic --histories 0 1 4
    python benchmark/history_info.py --env-id ConfoundedLQ-v0 --confounder ar1 --rho 0.95
    python benchmark/history_info.py --policy runs/RUN_NAME --histories 0 1   # along a trained agent's own data

Actions are uniform in the action box (the scripts' warm-up), the noise of std 0.5; or with ``--policy`` drawn as in
training from a run's saved sac_continuous_action.py actor (``--save-model``), the env id, training confounder,
history and history padding the run's (the agent's own data, as its replay buffer holds it). u_t is ``info["u"]``
of the step a_t is sent to. The first 80% of the steps fit, the last 20% test (whole episodes on either side but
one); R^2 is averaged over the action dims. Episodes are cut at ``--max-episode-steps`` (100; with ``--policy`` the
env's own limit, as the agent trained): an episodic bias takes one value per episode, and 30 episodes of
HalfCheetah's 1000 steps give an MLP too few to learn from (it memorises them: a negative held-out R^2).
"""
import argparse
import math
import sys
import types
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import confounding  # noqa: E402
import experiment  # noqa: E402
import lq_history_gains  # noqa: E402  (benchmark/lq_history_gains.py: a run's saved actor as a policy)


def rollout(env_id: str, confounder: confounding.Confounder, steps: int, history: int, seed: int = 0,
            max_episode_steps: int | None = None, policy=None, policy_history: int = 0, history_pad: str = "zero"):
    """(observations, u): what a ``--history history`` agent saw before each of ``steps`` actions, and the noise
    that action got, episodes cut at ``max_episode_steps`` (None: the env's own limit). The actions are uniform
    random, or ``policy``'s (a batch of observations to actions) given the first ``policy_history`` lags of the
    observation, clipped to the action box. A shorter history's view is the first columns (``view``)."""
    history = max(history, policy_history)
    env = confounding.make(env_id, confounder, seed=seed, history=history, max_episode_steps=max_episode_steps,
                           history_pad=history_pad)
    env.action_space.seed(seed)
    act_dim = env.action_space.shape[0]
    obs_dim = confounding.state_dim(env.observation_space.shape[0], act_dim, history)
    obs, _ = env.reset(seed=seed)
    xs, us = [], []
    for _ in range(steps):
        if policy is None:
            action = env.action_space.sample()
        else:
            seen = view(obs[None], obs_dim, act_dim, policy_history).astype(np.float32)
            action = np.clip(policy(seen)[0], env.action_space.low, env.action_space.high)
        next_obs, _, terminated, truncated, info = env.step(action)
        xs.append(obs)
        us.append(np.asarray(info["u"], dtype=np.float64).ravel())
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return np.asarray(xs, dtype=np.float64), np.asarray(us)


def view(x: np.ndarray, obs_dim: int, act_dim: int, history: int) -> np.ndarray:
    """The columns a ``--history history`` agent sees: o_t and its first ``history`` (o, a, mask) blocks."""
    return x[:, : obs_dim + history * (obs_dim + act_dim + 1)]


def r2(pred: np.ndarray, u: np.ndarray) -> float:
    """1 - SSE / SST per action dim, averaged."""
    return float(np.mean(1.0 - ((u - pred) ** 2).sum(0) / ((u - u.mean(0)) ** 2).sum(0)))


def linear_r2(x_fit, u_fit, x_test, u_test) -> float:
    """Held-out R^2 of least squares of u on (x, 1)."""
    theta = np.linalg.lstsq(np.c_[x_fit, np.ones(len(x_fit))], u_fit, rcond=None)[0]
    return r2(np.c_[x_test, np.ones(len(x_test))] @ theta, u_test)


def mlp_r2(x_fit, u_fit, x_test, u_test, updates: int = 3000, seed: int = 0) -> float:
    """Held-out R^2 of a 2 x 128 ReLU MLP fitted to u by Adam (lr 1e-3, batch 256) on standardised inputs, stopped
    early: the last eighth of the fit rows validate every 250 updates, and the test R^2 is the best validation's."""
    torch.manual_seed(seed)
    mean, std = x_fit.mean(0), x_fit.std(0) + 1e-6
    xf, xt = (torch.tensor((x - mean) / std, dtype=torch.float32) for x in (x_fit, x_test))
    uf = torch.tensor(u_fit, dtype=torch.float32)
    cut = len(xf) - len(xf) // 8
    (xf, xv), (uf, uv) = (xf[:cut], xf[cut:]), (uf[:cut], u_fit[cut:])
    net = torch.nn.Sequential(torch.nn.Linear(xf.shape[1], 128), torch.nn.ReLU(), torch.nn.Linear(128, 128),
                              torch.nn.ReLU(), torch.nn.Linear(128, uf.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    best = (-math.inf, None)
    for update in range(1, updates + 1):
        idx = torch.randint(len(xf), (256,), generator=gen)
        loss = (net(xf[idx]) - uf[idx]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if update % 250 == 0 or update == updates:
            with torch.no_grad():
                val = r2(net(xv).double().numpy(), uv)
                if val > best[0]:
                    best = (val, r2(net(xt).double().numpy(), u_test))
    return best[1]


def measure(env_id: str, confounder: confounding.Confounder, steps: int, histories, seed: int = 0,
            updates: int = 3000, max_episode_steps: int | None = None, policy=None, policy_history: int = 0,
            history_pad: str = "zero") -> list[dict]:
    """One row per history length: its observation size and the held-out linear and MLP R^2 of u_t on it, over
    ``rollout``'s steps (uniform random actions, or ``policy``'s)."""
    longest = max(*histories, policy_history)
    x, u = rollout(env_id, confounder, steps, longest, seed, max_episode_steps, policy, policy_history, history_pad)
    act_dim = u.shape[1]  # x has n + longest (n + m + 1) columns, u has m
    obs_dim = confounding.state_dim(x.shape[1], act_dim, longest)
    cut = int(0.8 * len(x))
    rows = []
    for h in histories:
        v = view(x, obs_dim, act_dim, h)
        rows.append({"history": h, "obs_dim": v.shape[1], "linear_r2": linear_r2(v[:cut], u[:cut], v[cut:], u[cut:]),
                     "mlp_r2": mlp_r2(v[:cut], u[:cut], v[cut:], u[cut:], updates, seed)})
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Reacher-v4")
    p.add_argument("--confounder", default="episodic", choices=["iid", "ar1", "episodic"])
    p.add_argument("--rho", type=float, default=0.95, help="the AR(1) confounder's rho")
    p.add_argument("--steps", type=int, default=30000)
    p.add_argument("--histories", type=int, nargs="+", default=[0, 1, 4])
    p.add_argument("--updates", type=int, default=3000, help="the MLP's Adam updates")
    p.add_argument("--max-episode-steps", type=int, default=None,
                   help="episodes cut here (0: the env's own limit; default 100, with --policy the env's own limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", type=Path, help="a run folder: actions from its saved actor, the env and noise its own")
    args = p.parse_args()
    if args.max_episode_steps is None:
        args.max_episode_steps = 0 if args.policy is not None else 100  # an agent's own data: its training episodes
    if args.steps < 100 or min(args.histories) < 0 or args.max_episode_steps < 0:
        sys.exit("history_info.py: --steps must be >= 100, every --histories value and --max-episode-steps >= 0")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)  # the --policy actor's draws
    policy, run_history, pad, actions = None, 0, "zero", "uniform random"
    confounder = confounding.Confounder(args.confounder, std=0.5, rho=args.rho if args.confounder == "ar1" else 0.0)
    try:
        if args.policy is not None:
            policy, summary = lq_history_gains.load_policy(args.policy, sample=True)
            run = summary["args"]
            confounder = experiment.confounder_from_args(types.SimpleNamespace(**run))  # the run's training noise
            args.env_id, args.confounder, args.rho = run["env_id"], confounder.kind, confounder.rho
            run_history, pad = run.get("history", 0), run.get("history_pad", "zero")
            actions = f"{args.policy.name}'s sampled"
        if confounder.kind not in ("iid", "ar1", "episodic"):
            raise ValueError(f"the run's confounder is {confounder.kind}: no hidden noise to measure")
        cut = args.max_episode_steps or None
        rows = measure(args.env_id, confounder, args.steps, args.histories, args.seed, args.updates, cut, policy,
                       run_history, pad)
    except (gym.error.Error, OSError, KeyError, ValueError) as e:  # an unknown env id, a non-Box space, a bad run
        sys.exit(f"history_info.py: {e}")
    name = f"{args.confounder}" + (f" rho {args.rho}" if args.confounder == "ar1" else "")
    print(f"{args.env_id}, {name} std {confounder.std}, {args.steps} {actions} steps (80% fit, 20% test), "
          f"episodes cut at {cut or 'the env limit'}:")
    print("| history | obs dim | linear R^2 | MLP R^2 |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['history']} | {row['obs_dim']} | {row['linear_r2']:.3f} | {row['mlp_r2']:.3f} |")


if __name__ == "__main__":
    main()
