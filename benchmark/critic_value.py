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
"""
import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import report  # benchmark/report.py: load_runs

import confounding  # noqa: F401  (registers ConfoundedLQ-v0)


def soft_return_to_go(reward: float, entropy_cost: float, length: int, gamma: float, cut: bool) -> float:
    """The mean over an episode's steps t of sum_k gamma^k r_k - sum_{k >= 1} gamma^k c, r_k = reward on every step
    and c = entropy_cost (alpha log pi), up to the episode's end (``cut``: it goes on for ever)."""
    if cut:
        return reward / (1 - gamma) - entropy_cost * gamma / (1 - gamma)
    left = length - np.arange(length)  # steps from t to the end, t's own included
    steps = (1 - gamma**left) / (1 - gamma)  # sum_{k < left} gamma^k
    return float(np.mean(reward * steps - entropy_cost * (steps - 1)))


def scalars(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {e.step: e.value for e in acc.Scalars(tag)} if tag in acc.Tags()["scalars"] else {}


def critic_gap(run_dir, window, gamma, act_dim, max_steps) -> dict:
    """{"q", "mc", "gap"} of one run over the window (lo, hi) of global steps: the critic's mean value, the soft
    return-to-go of the episodes that ended in the window (soft_return_to_go, alpha and log pi their means there),
    and their difference. Raises ValueError where the window holds no critic value, no episode or no alpha loss."""
    lo, hi = window
    inside = {tag: {s: v for s, v in scalars(run_dir, tag).items() if lo <= s <= hi}
              for tag in ("losses/qf1_values", "charts/episodic_return", "charts/episodic_length", "losses/alpha",
                          "losses/alpha_loss")}
    for tag, values in inside.items():
        if not values:
            raise ValueError(f"{run_dir}: no {tag} between steps {lo} and {hi}")
    alpha = inside["losses/alpha"]
    log_pi = np.mean([-loss / alpha[s] + act_dim for s, loss in inside["losses/alpha_loss"].items() if s in alpha])
    cost = float(np.mean(list(alpha.values()))) * float(log_pi)
    lengths = inside["charts/episodic_length"]
    mc = np.mean([soft_return_to_go(ret / lengths[s], cost, int(lengths[s]), gamma, int(lengths[s]) >= max_steps)
                  for s, ret in inside["charts/episodic_return"].items() if s in lengths])
    q = float(np.mean(list(inside["losses/qf1_values"].values())))
    return {"q": q, "mc": float(mc), "gap": q - float(mc)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", type=Path, help="folders holding runs (summary.json and events)")
    p.add_argument("--env-id", required=True)
    p.add_argument("--cells", nargs="+", required=True, help="the runs' --exp-name, one row each")
    p.add_argument("--window", type=int, nargs=2, default=(80000, 100000), metavar=("LO", "HI"))
    args = p.parse_args(argv)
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
            sys.exit(f"critic_value.py: no finished run of {cell} on {args.env_id} in {', '.join(map(str, args.folders))}")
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
