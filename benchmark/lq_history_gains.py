"""Where the ConfoundedLQ-v0 gain of a ``--history H`` agent comes from. The report's k_hat is the slope of the
deterministic action on s_t over clean rollouts (``experiment.lq_rollout_gains``); a good gain drives s to about 0
in one step, so that slope is set mostly by an episode's first steps, where the history is empty or partial. This
splits it: the gain at the first step (no past: u_0 is independent of s_0, so k_do = 1 is right there too) and the
gain with a full clean history (H steps of uniform random actions without noise, so the past reveals u = 0). Each
with lambda = (k - 1) / (k_obs - 1), k_obs the run's own; and the clean return of the run's evaluation episodes,
split into the first step's reward and the later steps'. Then per cell (the runs' --exp-name) the IQM of each
lambda over its seeds with a 95% bootstrap interval, and the median of each part of the return. Where a clean
episode comes to rest: the mean |s| of its last 10 steps, and the policy's action and gain on the still-past line
(``still_line``), whose zero is where the clean loop settles.

    python sac_continuous_action.py --env-id ConfoundedLQ-v0 --history 1 ... --save-model
    python benchmark/lq_history_gains.py runs/RUN_NAME [runs/RUN_NAME ...]

A run folder needs the ``summary.json`` and the ``.cleanrl_model`` (``--save-model``) of sac_continuous_action.py.
"""
import argparse
import json
import sys
import types
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import experiment  # noqa: E402
import report  # noqa: E402  (benchmark/report.py: the IQM and its interval, as in the report's lambda columns)
import sac_continuous_action as sac  # noqa: E402
from confounding import LQ_ID, Confounder, make  # noqa: E402


def split_gains(policy, history: int, episodes: int = 200, seed: int = 0, history_pad: str = "zero") -> dict:
    """{"rollouts", "first_step", "full_history"}: minus the slope of ``policy``'s action on s_t over clean
    rollouts (the report's k_hat for a run of seed ``seed``: its evaluation seeds), over the first observations of
    ``episodes`` episodes (the same starts), and over observations reached after at least ``history`` clean steps
    of uniform random actions."""
    env = make(LQ_ID, Confounder("none"), history=history, history_pad=history_pad)  # the first steps' padding
    rng = np.random.default_rng(seed)
    first, full = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + experiment.EVAL_SEED_OFFSET + i)
        first.append(obs)
        for t in range(history + 5):
            obs, *_ = env.step(rng.uniform(-1.0, 1.0, size=env.action_space.shape).astype(np.float32))
            if t + 1 >= history:
                full.append(obs)
    env.close()

    def gain(rows):
        rows = np.asarray(rows, dtype=np.float32)
        return -float(np.polyfit(rows[:, 0], np.asarray(policy(rows))[:, 0], 1)[0])

    return {"rollouts": experiment.lq_rollout_gains(policy, None, history, seed, history_pad=history_pad)[0],
            "first_step": gain(first),
            "full_history": gain(full)}


def return_split(policy, history: int, seed: int = 0, history_pad: str = "zero",
                 episodes: int = experiment.LQ_ROLLOUT_EPISODES, settle: int = 10) -> tuple[float, float, float]:
    """(first, later, settled): the mean clean return over the evaluation episodes of a run of seed ``seed``, split
    into the first step's reward (an empty past) and the sum of the others' (the steps a past steers); and the mean
    |s_t| over each episode's last ``settle`` observations, where a clean episode has settled (0 for a loop that
    drives s to 0)."""
    rollouts = experiment.lq_clean_rollouts(policy, history, seed, episodes, history_pad)
    first = rollouts["t"] == 0
    last = rollouts["t"] >= rollouts["t"].max() + 1 - settle
    return (float(rollouts["rewards"][first].sum()) / episodes, float(rollouts["rewards"][~first].sum()) / episodes,
            float(np.abs(rollouts["obs"][last, 0]).mean()))


def still_line(policy, history: int) -> tuple[float, float]:
    """(rest action, gain) of ``policy`` on the still-past line: observations o_t = s with every lag block (s, 0, 1),
    a full past in which the agent stood at s with zero actions, the inputs of a clean episode that has come to
    rest. Its past reveals u = 0 there, so the right action is -s (gain 1, rest action 0 at s = 0); a rest action d
    with gain k settles the clean loop at s = d / k, not at 0."""
    s = np.linspace(-1.0, 1.0, 41, dtype=np.float32)[:, None]
    obs = np.hstack([s, *[np.hstack([s, np.zeros_like(s), np.ones_like(s)])] * history])
    actions = np.asarray(policy(obs))[:, 0]
    return float(actions[len(s) // 2]), -float(np.polyfit(s[:, 0], actions, 1)[0])


def load_networks(run: Path):
    """A run's saved sac_continuous_action.py actor and first critic (``--save-model``), on any env, and the run's
    summary."""
    summary = json.loads((run / "summary.json").read_text())
    args = summary["args"]
    models = sorted(run.glob("*.cleanrl_model"))
    if not models:
        raise ValueError(f"{run} has no .cleanrl_model: run it with --save-model")
    env = make(args["env_id"], Confounder("none"), history=args.get("history", 0))
    space = types.SimpleNamespace(single_observation_space=env.observation_space, single_action_space=env.action_space)
    env.close()
    history, gru = args.get("history", 0), args.get("history_gru", 0)
    actor_state, qf1_state = torch.load(models[0], weights_only=True)[:2]
    actor = sac.Actor(space, args["hidden_dim"], history, gru)
    actor.load_state_dict(actor_state)
    model_dim = qf1_state["fc_model.weight"].shape[0] if "fc_model.weight" in qf1_state else 0  # --model-loss
    qf1 = sac.SoftQNetwork(space, args["hidden_dim"], model_dim, history, gru)
    qf1.load_state_dict(qf1_state)
    return actor, qf1, summary


def load_policy(run: Path, sample: bool = False):
    """The policy of a run's saved sac_continuous_action.py actor, on any env: the deterministic tanh(mean), or
    with ``sample`` an action drawn as in training (from the global torch RNG); and the run's summary."""
    actor, _, summary = load_networks(run)

    @torch.no_grad()
    def policy(x):
        x = torch.as_tensor(x, dtype=torch.float32)
        if sample:
            return actor.get_action(x)[0].numpy()
        mean, _ = actor(x)
        return (torch.tanh(mean) * actor.action_scale + actor.action_bias).numpy()

    return policy, summary


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run folders (summary.json and a --save-model file)")
    p.add_argument("--episodes", type=int, default=200, help="first steps and random clean histories to read")
    a = p.parse_args()
    if a.episodes < 2:
        sys.exit("lq_history_gains.py: --episodes must be >= 2")
    print("| run | H | pad | k_obs | k_hat (report) | rollouts | first step | full clean history | "
          "lambda: report, first step, full | clean return: first step, later | settled abs(s) | "
          "still past: rest action, gain |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    cells = {}
    for run in a.runs:
        try:
            policy, summary = load_policy(run)
            if summary["args"].get("env_id") != LQ_ID:
                raise ValueError(f"{run} is not a {LQ_ID} run (env id {summary['args'].get('env_id')})")
        except (OSError, ValueError, KeyError, RuntimeError) as e:
            sys.exit(f"lq_history_gains.py: {e}")
        lq, history, seed = summary["lq"], summary["args"]["history"], summary["args"]["seed"]
        pad = summary["args"].get("history_pad", "zero")  # runs from before --history-pad: zero
        k = split_gains(policy, history, a.episodes, seed, pad)
        lam = [(x - 1.0) / (lq["k_obs"] - 1.0) for x in (lq["k_hat"], k["first_step"], k["full_history"])]
        first, later, settled = return_split(policy, history, seed, pad, summary["args"]["eval_episodes"])
        rest, still_gain = still_line(policy, history)
        cells.setdefault(summary["args"]["exp_name"], []).append([*lam, first, later, settled, abs(rest)])
        print(f"| {run.name} | {history} | {pad} | {lq['k_obs']:.2f} | {lq['k_hat']:.3f} | {k['rollouts']:.3f} | "
              f"{k['first_step']:.3f} | {k['full_history']:.3f} | {lam[0]:.2f}, {lam[1]:.2f}, {lam[2]:.2f} | "
              f"{first:.2f}, {later:.2f} | {settled:.3f} | {rest:+.2f}, {still_gain:.2f} |")
    print("\n| cell | seeds | lambda IQM [95% CI]: report | first step | full clean history | "
          "clean return, median: first step | later | median: settled abs(s) | abs(rest action) |\n"
          "|---|---|---|---|---|---|---|---|---|")
    for name, rows in sorted(cells.items()):
        rows = np.asarray(rows)
        parts = [report.iqm_ci(col) for col in rows[:, :3].T]
        medians = np.median(rows[:, 3:], axis=0)
        print(f"| {name} | {len(rows)} | " + " | ".join(f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in parts)
              + " | " + " | ".join(f"{m:.{2 if i < 2 else 3}f}" for i, m in enumerate(medians)) + " |")


if __name__ == "__main__":
    main()
