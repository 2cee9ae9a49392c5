"""What a SAC-family critic believes its actions are worth, against what its training episodes returned: over a
window of steps, the mean of ``losses/qf1_values`` (Q1 on the replay batch) less a Monte Carlo estimate of the soft
discounted return from the training episodes that ended in the window, read from the runs' TensorBoard events (the
kept runs of a report will do). A gap far above 0 is a critic that overestimates; the iid cell of the same std is
the control for the estimate's own error.

    python benchmark/critic_value.py results/mujoco_map_100k/runs --env-id Ant-v4 --window 80000 100000 \\
        --cells iid_sac ar1_sac episodic_sac

The estimate is rough, and says so: it spreads each episode's return evenly over its steps (r = return / length),
charges the entropy term of the soft target, -alpha log pi on every step after the first (log pi from
``losses/alpha_loss`` = -alpha (log pi + target entropy), the target entropy -|A| of the scripts' autotune), and
averages the discounted return-to-go over the episode's steps; an episode as long as the env's limit was cut, not
ended, so its value goes on: r / (1 - gamma) from every step. The critic's batch is drawn from the whole buffer,
older policies' states included, where the episodes are the current policy's. Runs with a fixed alpha
(``--autotune False``) log no alpha loss and are refused.

With ``--run`` the check is direct, for a run of sac_continuous_action.py saved with ``--save-model`` whose critic
takes the nominal action: its actor acts as in training (sampled actions) under its training confounder for
``--episodes`` episodes, and Q1 at each step's (observation, action) is set against that step's soft discounted
return-to-go, G_t = r_t + gamma (G_{t+1} - alpha log pi_{t+1}), alpha the run's last logged value (``--events``: the
folder of its TensorBoard events where they are not beside the model). An episode cut at the env's limit has no
value after it, so its last 500 steps (gamma^500 < 0.007) are left out.

    python benchmark/critic_value.py --run results/mujoco_map_100k_models/Ant-v4__episodic_sac_h1__1 \\
        --events results/mujoco_map_100k/runs/mujoco-map-100k-models/Ant-v4__episodic_sac_h1__1
"""
import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import report  # benchmark/report.py: load_runs, scalars
from lq_history_gains import load_networks  # a saved sac_continuous_action.py actor and critic, on any env

import confounding
import experiment


def soft_return_to_go(reward: float, entropy_cost: float, length: int, gamma: float, cut: bool) -> float:
    """The mean over an episode's steps t of sum_k gamma^k r_k - sum_{k >= 1} gamma^k c, r_k = reward on every step
    and c = entropy_cost (alpha log pi), up to the episode's end (``cut``: it goes on for ever)."""
    if cut:
        return reward / (1 - gamma) - entropy_cost * gamma / (1 - gamma)
    left = length - np.arange(length)  # steps from t to the end, t's own included
    steps = (1 - gamma**left) / (1 - gamma)  # sum_{k < left} gamma^k
    return float(np.mean(reward * steps - entropy_cost * (steps - 1)))


def critic_gap(run_dir, window, gamma, act_dim, max_steps) -> dict:
    """{"q", "mc", "gap"} of one run over the window (lo, hi) of global steps: the critic's mean value, the soft
    return-to-go of the episodes that ended in the window (soft_return_to_go, alpha and log pi their means there),
    and their difference. Raises ValueError where the window holds no critic value, no episode or no alpha loss."""
    lo, hi = window
    logged = report.scalars(run_dir)
    inside = {tag: [(s, v) for s, v in logged.get(tag, []) if lo <= s <= hi]
              for tag in ("losses/qf1_values", "charts/episodic_return", "charts/episodic_length", "losses/alpha",
                          "losses/alpha_loss")}
    for tag, values in inside.items():
        if not values:
            raise ValueError(f"{run_dir}: no {tag} between steps {lo} and {hi}")
    alpha = dict(inside["losses/alpha"])
    log_pi = np.mean([-loss / alpha[s] + act_dim for s, loss in inside["losses/alpha_loss"] if s in alpha])
    cost = float(np.mean(list(alpha.values()))) * float(log_pi)
    # an episode's return and length are logged together, in the same order
    mc = np.mean([soft_return_to_go(ret / length, cost, int(length), gamma, int(length) >= max_steps)
                  for (_, ret), (_, length) in zip(inside["charts/episodic_return"], inside["charts/episodic_length"])])
    q = float(np.mean([v for _, v in inside["losses/qf1_values"]]))
    return {"q": q, "mc": float(mc), "gap": q - float(mc)}


def soft_returns(rewards, log_pis, alpha, gamma):
    """G_t = r_t + gamma (G_{t+1} - alpha log pi_{t+1}) backwards from G = r at the last step: the soft return-to-go
    of each step of an episode that ended there, as SAC's critic target defines it."""
    out, after = np.zeros(len(rewards)), 0.0
    for t in reversed(range(len(rewards))):
        out[t] = rewards[t] + gamma * after
        after = out[t] - alpha * log_pis[t]
    return out


TAIL = 500  # steps of a cut episode left out: their return-to-go misses what comes after the cut


@torch.no_grad()
def rollout_gap(run: Path, episodes: int, seed: int, events: Path | None = None) -> dict:
    """{"q", "g", "gap", "steps", "lengths"} of a saved sac_continuous_action.py run along its own training-like
    episodes (reset seeds seed, seed + 1, ...): the mean of Q1 at the steps read, of their soft return-to-go, and
    the difference. Raises ValueError for a run it cannot read (no model, an executed-action critic, no alpha)."""
    actor, qf1, summary = load_networks(run)
    a = summary["args"]
    if a.get("critic_action", "nominal") != "nominal":
        raise ValueError(f"{run}: its critic takes the {a['critic_action']} action; only a nominal-action critic "
                         "is read")
    alpha = a["alpha"]
    if a.get("autotune", True):
        logged = report.scalars(events or run).get("losses/alpha")
        if not logged:
            raise ValueError(f"{events or run}: no losses/alpha in its TensorBoard events (--events)")
        alpha = logged[-1][1]
    env = confounding.make(a["env_id"], experiment.confounder_from_args(argparse.Namespace(**a)), seed=seed,
                           history=a.get("history", 0), history_pad=a.get("history_pad", "zero"))
    torch.manual_seed(seed)
    qs, gs, lengths = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        seen, actions, rewards, log_pis = [], [], [], []
        while True:
            action, log_pi, _ = actor.get_action(torch.as_tensor(obs[None], dtype=torch.float32))
            seen.append(obs)
            actions.append(action[0].numpy())
            log_pis.append(log_pi.item())
            obs, reward, terminated, truncated, _ = env.step(actions[-1])
            rewards.append(reward)
            if terminated or truncated:
                break
        keep = len(rewards) if terminated else len(rewards) - TAIL
        lengths.append(len(rewards))
        if keep > 0:
            q = qf1(torch.as_tensor(np.array(seen[:keep]), dtype=torch.float32),
                    torch.as_tensor(np.array(actions[:keep])))
            qs.extend(q.view(-1).tolist())
            gs.extend(soft_returns(rewards, log_pis, alpha, a["gamma"])[:keep])
    env.close()
    if not qs:
        raise ValueError(f"{run}: every episode was cut before {TAIL} steps: none can be read")
    return {"q": float(np.mean(qs)), "g": float(np.mean(gs)), "gap": float(np.mean(qs) - np.mean(gs)),
            "steps": len(qs), "lengths": lengths}


def main_run(args):
    try:
        r = rollout_gap(args.run, args.episodes, args.seed, args.events)
    except (ValueError, OSError, KeyError) as e:
        sys.exit(f"critic_value.py: {e}")
    print(f"{args.run}: {args.episodes} episodes under its training noise (reset seeds {args.seed}-"
          f"{args.seed + args.episodes - 1}, lengths {', '.join(map(str, r['lengths']))}), {r['steps']} steps read\n")
    print(f"| Q | soft return-to-go | Q - G |\n|---|---|---|\n| {r['q']:.1f} | {r['g']:.1f} | {r['gap']:+.1f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="*", type=Path, help="folders holding runs (summary.json and events)")
    p.add_argument("--env-id")
    p.add_argument("--cells", nargs="+", help="the runs' --exp-name, one row each")
    p.add_argument("--window", type=int, nargs=2, default=(80000, 100000), metavar=("LO", "HI"))
    p.add_argument("--run", type=Path, help="a saved run (--save-model) to check directly along its own episodes")
    p.add_argument("--events", type=Path, help="--run: the folder of its TensorBoard events, if not the run's")
    p.add_argument("--episodes", type=int, default=5, help="--run: episodes to roll out")
    p.add_argument("--seed", type=int, default=7000, help="--run: the first episode's reset seed")
    args = p.parse_args(argv)
    if args.run:
        if args.folders or args.cells or args.episodes < 1:
            sys.exit("critic_value.py: --run takes no folders or --cells, and --episodes must be >= 1")
        return main_run(args)
    if not (args.folders and args.env_id and args.cells):
        sys.exit("critic_value.py: give folders, --env-id and --cells (or --run)")
    try:
        env = gym.make(args.env_id)
    except gym.error.Error as e:
        sys.exit(f"critic_value.py: unknown env id {args.env_id!r} ({e})")
    act_dim, max_steps = int(np.prod(env.action_space.shape)), env.spec.max_episode_steps
    env.close()
    runs = report.load_runs(*args.folders)
    print(f"{args.env_id}, steps {args.window[0]}-{args.window[1]}: the critic's mean value (Q), the training "
          "episodes' soft discounted return (MC) and Q - MC, the mean over seeds with its 95% t interval\n")
    print("| cell | seeds | Q | MC | Q - MC | Q - MC by seed |\n|---|---|---|---|---|---|")
    for cell in args.cells:
        mine = sorted((r for r in runs if r["env"] == args.env_id and r["summary"]["args"]["exp_name"] == cell),
                      key=lambda r: r["seed"])
        if not mine:
            folders = ", ".join(map(str, args.folders))
            sys.exit(f"critic_value.py: no finished run of {cell} on {args.env_id} in {folders}")
        try:
            rows = [critic_gap(r["dir"], args.window, r["summary"]["args"]["gamma"], act_dim, max_steps)
                    for r in mine]
        except ValueError as e:
            sys.exit(f"critic_value.py: {e}")
        gap = [row["gap"] for row in rows]
        ci = " (one seed: no interval)"
        if len(gap) > 1:
            ci = " [{:+.1f}, {:+.1f}]".format(*stats.ttest_1samp(gap, 0.0).confidence_interval())
        print(f"| {cell} | {len(rows)} | {np.mean([row['q'] for row in rows]):.1f} | "
              f"{np.mean([row['mc'] for row in rows]):.1f} | {np.mean(gap):+.1f}{ci} | "
              f"{', '.join(f'{g:+.0f}' for g in gap)} |")


if __name__ == "__main__":
    main()
