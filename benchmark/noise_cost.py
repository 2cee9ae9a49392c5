"""What an action noise costs by itself on a MuJoCo task, before any learning: the zero action sent under the
confounder, the env's control cost of what is executed, clip(0 + u), per step, beside the healthy reward per step
where the task pays one, the rest of the reward per step (the reward less the healthy reward plus that cost: the
forward reward on Ant, HalfCheetah, Hopper and Walker2d), the episode length and the return. The cost is the part
of the reward the noise takes whatever the agent does, and what --confounder-ctrl-cost nominal refunds
(docs/confounders.md). The lean is the share of the noise that the agent's action cancels, -sum(a . u) / sum(u . u)
over an episode's steps: 0 for an action that ignores u (the zero action), 1 for one that sends -u. With --run, the
same for a trained policy (sac_continuous_action.py's actor saved by --save-model, deterministic) instead of the
zero action, over the run's own evaluation episodes (seeds, count) and with its --history (the last transitions
it chose, as in its evaluation), so that its clean return repeats the run's summary.

    python benchmark/noise_cost.py --env-id Ant-v4 --stds 0 0.1 0.2 0.3 0.5 1.0
    python benchmark/noise_cost.py --env-id Ant-v4 --confounder ar1 --rho 0.95 --stds 0.5
    python benchmark/noise_cost.py --run runs/RUN_NAME --stds 0 0.5

Episode i is reset with seed --seed + i (the confounder's stream too). Only envs with a control_cost(action) method
(MuJoCo locomotion: Ant, HalfCheetah, Hopper, Walker2d, Humanoid, Swimmer) can be measured.
"""
import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import confounding  # noqa: E402
import experiment  # noqa: E402
from lq_history_gains import load_policy  # noqa: E402  (a saved sac_continuous_action.py actor, on any env)


def noise_cost(env_id, confounder, episodes=5, seed=1000, policy=None, history=0, history_pad="zero") -> dict:
    """Means over episodes of the control cost per step of what is executed, the healthy reward per step (nan where
    the task pays none), the rest of the reward per step (what is neither, the forward reward on the locomotion
    tasks), the lean (-sum(a . u) / sum(u . u), nan without noise), the episode length and the return, under
    ``confounder``, for ``policy`` (a batch of observations to a batch of actions, clipped to the box as the
    evaluation does) or the zero action; a policy trained with ``history`` sees its past as in its evaluation
    (the wrapper records the nominal action, outside the confounder, so ``u`` is still the confounder's)."""
    env = confounding.make(env_id, confounder, seed=seed, history=history, history_pad=history_pad)
    base = env.unwrapped
    if not callable(getattr(base, "control_cost", None)):
        raise ValueError(f"{env_id} has no control_cost(action) method to measure")
    zero = np.zeros(env.action_space.shape, env.action_space.dtype)
    low, high = env.action_space.low, env.action_space.high
    totals = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        cost = healthy = rest = ret = steps = au = uu = 0.0
        done = False
        while not done:
            action = zero if policy is None else np.clip(policy(obs[None])[0], low, high).astype(zero.dtype)
            obs, reward, terminated, truncated, info = env.step(action)
            executed = np.asarray(info.get("executed_action", action), dtype=env.action_space.dtype)
            u = np.asarray(info.get("u", np.zeros_like(action)), dtype=np.float64)  # the noise added in this step
            au, uu = au + float(action @ u), uu + float(u @ u)
            step_cost, step_healthy = base.control_cost(executed), getattr(base, "healthy_reward", np.nan)
            cost += step_cost
            healthy += step_healthy
            rest += reward - (0.0 if np.isnan(step_healthy) else step_healthy) + step_cost
            ret += reward
            steps += 1
            done = terminated or truncated
        totals.append((cost / steps, healthy / steps, rest / steps, -au / uu if uu > 0 else np.nan, steps, ret))
    env.close()
    cost, healthy, rest, lean, length, ret = np.mean(totals, axis=0)
    return {"cost_per_step": float(cost), "healthy_per_step": float(healthy), "rest_per_step": float(rest),
            "lean": float(lean), "length": float(length), "return": float(ret)}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Ant-v4")
    p.add_argument("--confounder", default="iid", choices=["iid", "ar1", "episodic"])
    p.add_argument("--rho", type=float, default=0.95, help="the AR(1) confounder's rho")
    p.add_argument("--stds", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.5, 1.0],
                   help="the confounder's std, one row each (0: no noise)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--run", type=Path, help="a run folder with summary.json and a --save-model file: its policy, "
                                            "env and evaluation episodes instead of the zero action's")
    args = p.parse_args()
    if args.episodes < 1:
        sys.exit("noise_cost.py: --episodes must be >= 1")
    rows, policy, what, past = [], None, "the zero action", {}
    try:
        if args.run:
            policy, summary = load_policy(args.run)
            past = {k: summary["args"][k] for k in ("history", "history_pad") if k in summary["args"]}
            args.env_id, args.episodes = summary["args"]["env_id"], summary["args"]["eval_episodes"]
            args.seed = summary["args"]["seed"] + experiment.EVAL_SEED_OFFSET
            what = f"the policy of {args.run} (its clean evaluation: {summary['eval']['clean']['mean']:.1f})"
        for std in args.stds:
            kind = args.confounder if std > 0 else "none"
            confounder = confounding.Confounder(kind, std=std, rho=args.rho if kind == "ar1" else 0.0)
            rows.append((std, noise_cost(args.env_id, confounder, args.episodes, args.seed, policy, **past)))
    except (gym.error.Error, ValueError, OSError, KeyError) as e:  # a bad env id or run; no control cost; a bad std
        sys.exit(f"noise_cost.py: {e}")
    name = f"ar1 rho {args.rho}" if args.confounder == "ar1" else args.confounder
    print(f"{args.env_id}, {what} under {name} noise, {args.episodes} episodes (reset seeds {args.seed}-"
          f"{args.seed + args.episodes - 1})\n")
    print("| std | control cost per step | healthy reward per step | rest of the reward per step | lean | episode "
          "length | return |\n|---|---|---|---|---|---|---|")
    for std, r in rows:
        print(f"| {std:g} | {r['cost_per_step']:.3f} | {r['healthy_per_step']:.3f} | {r['rest_per_step']:.3f} | "
              f"{r['lean']:.3f} | {r['length']:.0f} | {r['return']:.1f} |")


if __name__ == "__main__":
    main()
