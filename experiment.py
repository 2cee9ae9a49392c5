"""Running an experiment: the flags every script shares, input checks, the evaluation protocol, summaries, progress.

- ``RunArgs``: the run, confounder and evaluation flags, defined once; each script's ``Args`` inherits it and adds
  only its algorithm's flags (tyro keeps inherited fields as flat ``--flags``).
- ``check_args``: bad input as one ``error:`` line and exit status 2, before anything is written.
- ``evaluate``, ``periodic_evaluation``, ``final_evaluation``: the deterministic policy clean, confounded and across
  noise scales, on raw returns, with seeds disjoint from training's; ``lq_gains`` and ``lq_report`` on
  ConfoundedLQ-v0 (the actor's and the critic's gains against the closed forms of ``confounding.py``).
- ``write_summary`` (atomic ``runs/{run_name}/summary.json``) and ``Progress`` (tqdm on a terminal).

Example:
    >>> args = RunArgs(confounder="ar1", confounder_std=0.5)
    >>> confounder_from_args(args, evaluation=True).kind, confounder_from_args(args, evaluation=True).std
    ('ar1', 0.5)
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import sys
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from confounding import HISTORY_PADS, LQ_ID, Confounder, lq_lambda, lq_return, make

__all__ = [
    "RunArgs",
    "UsageError",
    "fail",
    "check_args",
    "confounder_from_args",
    "Policy",
    "Critic",
    "EVAL_SEED_OFFSET",
    "evaluate",
    "periodic_evaluation",
    "final_evaluation",
    "lq_gains",
    "lq_clean_rollouts",
    "lq_rollout_gains",
    "lq_report",
    "write_summary",
    "Progress",
]


@dataclasses.dataclass
class PrecisionArgs:
    """The flag of the scripts whose update is matmul-bound (SAC, DoSAC, TD3, DDPG, ACE): ``Args(RunArgs,
    PrecisionArgs)``."""

    precision: str = "fp32"
    """fp32; bf16: the networks' hidden layers in bf16 under autocast in the updates (fp32 master weights,
    optimizer state, targets, output layers, losses, log-densities and alpha; action selection and evaluation fp32);
    or auto: bf16 where this run's device has bf16 matrix units, fp32 elsewhere (the summary records the one it
    ran). bf16 pays where those units exist (AMX or AVX-512 BF16 on the CPU; CUDA from Ampere on); a CPU run without
    them warns at the start, since torch then multiplies bf16 tens of times slower than fp32: docs/speed.md"""


@dataclasses.dataclass
class RunArgs:
    """The flags every script shares; a script's ``Args(RunArgs)`` adds ``exp_name``, the task and its algorithm's."""

    seed: int = 1
    """seed of the experiment (python, numpy, torch, envs, confounder, replay sampling)"""
    torch_deterministic: bool = True
    """if toggled, sets `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled and a GPU is present, cuda is used"""
    torch_threads: int = 1
    """torch CPU threads; 1 is the safe default beside other busy processes (see docs/speed.md)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (`pip install -e .[tracking]`)"""
    wandb_project_name: str = "dosac"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent performances (check out `videos` folder; `pip install -e .[video]`)"""
    save_model: bool = False
    """whether to save the model weights into `runs/{run_name}`"""
    run_name: str | None = None
    """the run folder under `runs/`; default CleanRL's `{env_id}__{exp_name}__{seed}__{time}`"""
    progress: bool = True
    """show a progress bar (tqdm: steps, steps/s, last return, time left) when stderr is a terminal"""
    checkpoint_frequency: int = 100000
    """write runs/{run_name}/checkpoint.pt every this many steps (0: only on SIGTERM / SIGINT)"""
    resume: bool = True
    """continue from runs/{run_name}/checkpoint.pt when there is one (--no-resume starts over)"""

    # Confounder (confounding.py): the environment receives a + u
    confounder: str = "iid"
    """confounder kind during training: none, iid (the paper), ar1, episodic, ma, replace"""
    confounder_mean: float = 0.0
    """mean mu of u (paper: 0)"""
    confounder_std: float = 1.0
    """std sigma of u (paper: 1.0 for MuJoCo, 0.2 for LunarLander); for ma, the std of each draw"""
    confounder_rho: float = 0.8
    """lag-1 correlation of the ar1 confounder, |rho| < 1"""
    confounder_clip: bool = True
    """clip a + u to the action bounds"""
    confounder_horizon: int = 0
    """ma: the number H of past draws that enter u_t (H = 0 is iid)"""
    confounder_ma_average: bool = False
    """ma: average the H + 1 draws instead of summing them"""
    confounder_shared: bool = False
    """one scalar draw broadcast to every action dimension (Swamy et al. 2022)"""
    confounder_prob: float = 0.0
    """replace: probability alpha that the executed action is uniform in the box (Tessler et al. 2019)"""
    confounder_ctrl_cost: str = "executed"
    """training only: charge the env's control cost on the executed action (executed: the env's own reward), on
    the nominal one (nominal: the noise's own cost refunded), or on the executed one less the noise's mean cost, a
    constant a step (mean: a refund a critic of a + u can see), or on the nominal one plus that constant (expected: the
    env's cost on average, without the noise's randomness); MuJoCo locomotion envs; evaluation scores the env's own"""
    history: int = 0
    """the agent observes its last H transitions (observation, its own nominal action, a has-past mask) beside s_t,
    in training and evaluation (confounding.History, outside the confounder); 0: memoryless, as in the paper"""
    history_pad: str = "zero"
    """--history: what fills the past before an episode has one (its mask 0): zero; or reset, the first
    observation with a zero action, a still past that implies no u (docs/confounders.md)"""

    # Evaluation (deterministic policy, raw returns, seeds disjoint from training's)
    eval_episodes: int = 10
    """episodes per evaluation"""
    eval_frequency: int = 10000
    """evaluate clean and confounded every this many steps (eval/... tags); 0 turns it off"""
    eval_confounder: str | None = None
    """kind of the confounded evaluation; default the training one (iid when training is clean)"""
    eval_confounder_mean: float | None = None
    """mean of the confounded evaluation; default the training one"""
    eval_confounder_std: float | None = None
    """std of the confounded evaluation; default the training one"""
    eval_confounder_rho: float | None = None
    """rho of the confounded evaluation; default the training one"""
    eval_confounder_horizon: int | None = None
    """ma horizon H of the confounded evaluation; default the training one"""
    eval_confounder_prob: float | None = None
    """replace probability alpha of the confounded evaluation; default the training one"""
    eval_confounder_stds: tuple[float, ...] = ()
    """stds of the final sensitivity sweep (paper Fig. 4: 0.3 0.6 ... 2.4 for MuJoCo)"""
    eval_confounder_horizons: tuple[int, ...] = ()
    """ma horizons H of a final sweep (kind ma, the other parameters of the confounded evaluation)"""
    eval_confounder_probs: tuple[float, ...] = ()
    """replace probabilities alpha of a final sweep (kind replace; Tessler et al.'s robustness control)"""

class UsageError(ValueError):
    """Bad input from the command line: reported as one line, never as a traceback."""


def confounder_from_args(args, evaluation: bool = False) -> Confounder:
    """The training confounder from a script's ``--confounder-*`` flags, or with ``evaluation`` the one the
    confounded evaluation uses: each ``--eval-confounder-*`` flag where given, else the training value; when
    training is clean and no evaluation kind is given, the paper's ``iid`` (so ``--confounder none`` alone gives
    the appendix protocol: train clean, evaluate clean and confounded); the evaluation always charges the env's
    control cost on the executed action (``ctrl_cost`` is a training-only device)."""
    train = Confounder(args.confounder, args.confounder_mean, args.confounder_std, args.confounder_rho,
                       args.confounder_clip, args.confounder_horizon, args.confounder_ma_average,
                       args.confounder_shared, args.confounder_prob, args.confounder_ctrl_cost)
    if not evaluation:
        return train
    kind = args.eval_confounder or ("iid" if train.kind == "none" else train.kind)
    pick = {f: getattr(args, f"eval_confounder_{f}") for f in ("mean", "std", "rho", "horizon", "prob")}
    # the evaluation scores the env's own reward: its control cost on the executed action
    return dataclasses.replace(train, kind=kind, ctrl_cost="executed", **{f: v for f, v in pick.items() if v is not None})


def check_args(args, choices: dict | None = None, minimum: dict | None = None,
               require: list[tuple[bool, str]] = ()) -> None:
    """Validates a script's parsed ``Args`` (the shared flags, plus a script's own ``choices`` {field: allowed
    values}, ``minimum`` {field: least value} and ``require`` [(condition, message if it fails)]); on bad input
    prints one line to stderr and exits with status 2."""
    try:
        prepare_rendering(args)
        for ok, message in require:
            if not ok:
                raise UsageError(message)
        for name, allowed in (choices or {}).items():
            if getattr(args, name) not in allowed:
                raise UsageError(f"--{name.replace('_', '-')} must be one of {', '.join(allowed)}, "
                                 f"got {getattr(args, name)!r}")
        for name, least in (minimum or {}).items():
            if getattr(args, name) < least:
                raise UsageError(f"--{name.replace('_', '-')} must be >= {least}, got {getattr(args, name)}")
        _check_args(args)
    except (UsageError, ValueError) as e:
        fail(str(e))
    if getattr(args, "precision", None) == "auto":  # resolved once, here: the run, its checkpoint and summary see it
        args.precision = "bf16" if fast_bf16(args) else "fp32"
    warning = slow_bf16_warning(args)
    if warning:
        print(warning, file=sys.stderr)


def fast_bf16(args) -> bool | None:
    """Whether this run's device multiplies bf16 on matrix units: a CUDA run, a GPU of compute capability 8.0
    (Ampere) or newer; a CPU run, where torch hands bf16 to oneDNN (AVX-512 BF16 or AMX:
    ``torch.ops.mkldnn._is_mkldnn_bf16_supported()``, torch's own test); None where torch cannot say."""
    import torch

    if getattr(args, "cuda", False) and torch.cuda.is_available():
        return torch.cuda.get_device_capability()[0] >= 8
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return None


def slow_bf16_warning(args) -> str | None:
    """The warning for ``--precision bf16`` on a CPU run where torch has no fast bf16 matmul (``fast_bf16``):
    bf16 matmuls then run in a generic kernel, about 50x slower than fp32 on the AMD EPYC of docs/speed.md. None for
    fp32, a CUDA run, or a torch that cannot say."""
    import torch

    if getattr(args, "precision", "fp32") != "bf16" or (getattr(args, "cuda", False) and torch.cuda.is_available()):
        return None
    return None if fast_bf16(args) in (True, None) else (
        "warning: --precision bf16 on a CPU without bf16 matmul support (no AVX-512 or AMX): torch multiplies bf16 "
        "in a generic kernel here, tens of times slower than fp32; use --precision fp32")


def prepare_rendering(args) -> None:
    """Before MuJoCo is imported: on a machine without a display (most clusters) and with no ``MUJOCO_GL`` of the
    user's, pick EGL, MuJoCo's headless backend, so that ``--capture-video`` renders instead of dying at the first
    frame; refuse ``--capture-video`` without moviepy (the ``video`` extra) before training starts; and give MuJoCo
    a warning handler, so that it writes no ``MUJOCO_LOG.TXT`` into the working folder (mujoco 4 warns at the v4
    HalfCheetah model that ``settotalmass`` is deprecated: the v5 envs do not) and a warning raised while simulating goes to
    stderr, which is the run's log in a sweep."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY") and "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "egl"
    if getattr(args, "capture_video", False):
        try:
            import moviepy  # noqa: F401  (gymnasium's RecordVideo writes the mp4 files with it)
        except ImportError:
            raise UsageError('--capture-video needs moviepy: pip install -e ".[video]"') from None
    try:
        import mujoco
    except ImportError:
        return
    mujoco.set_mju_user_warning(lambda message: print(f"MuJoCo warning: {message}", file=sys.stderr, flush=True))


def fail(message):
    """One line on stderr and exit status 2: how every script reports bad input."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def _check_args(args) -> None:
    for name in ("total_timesteps", "num_envs", "eval_episodes"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if getattr(args, "precision", "fp32") not in ("fp32", "bf16", "auto"):
        raise UsageError(f"--precision must be one of fp32, bf16, auto, got {args.precision!r}")
    critic_action = getattr(args, "critic_action", "nominal")
    if critic_action not in ("nominal", "executed", "iv"):
        raise UsageError(f"--critic-action must be one of nominal, executed, iv, got {critic_action!r}")
    if critic_action == "iv" and not hasattr(args, "iv_lags"):
        raise UsageError("--critic-action iv is implemented in sac_continuous_action.py and dosac_continuous_action.py "
                         "only; here use nominal or executed")
    if getattr(args, "iv_lags", 0) < 0 or getattr(args, "iv_frequency", 1) < 1:
        raise UsageError(f"--iv-lags must be >= 0 and --iv-frequency >= 1, got {args.iv_lags}, {args.iv_frequency}")
    if args.history < 0:
        raise UsageError(f"--history must be >= 0 (0: a memoryless agent), got {args.history}")
    if args.history_pad not in HISTORY_PADS:
        raise UsageError(f"--history-pad must be one of {', '.join(HISTORY_PADS)}, got {args.history_pad!r}")
    if not getattr(args, "model_loss", 0.0) >= 0:  # also NaN
        raise UsageError(f"--model-loss must be >= 0 (0: off), got {args.model_loss}")
    if args.eval_frequency < 0:
        raise UsageError(f"--eval-frequency must be >= 0 (0 turns periodic evaluation off), got {args.eval_frequency}")
    if hasattr(args, "learning_starts") and args.learning_starts >= args.total_timesteps:
        raise UsageError(f"--learning-starts ({args.learning_starts}) must be smaller than --total-timesteps "
                         f"({args.total_timesteps}), or no gradient update ever runs")
    if any(s < 0 or not math.isfinite(s) for s in args.eval_confounder_stds):
        raise UsageError(f"--eval-confounder-stds must be finite and >= 0, got {list(args.eval_confounder_stds)}")
    if any(h < 0 for h in args.eval_confounder_horizons):
        raise UsageError(f"--eval-confounder-horizons must be >= 0, got {list(args.eval_confounder_horizons)}")
    if any(not 0 <= p <= 1 for p in args.eval_confounder_probs):
        raise UsageError(f"--eval-confounder-probs must lie in [0, 1], got {list(args.eval_confounder_probs)}")
    if args.env_id == LQ_ID and (args.eval_confounder_horizons or args.eval_confounder_probs):
        raise UsageError(f"{LQ_ID} carries its own AR(1) confounder: sweep it with --eval-confounder-stds only")
    try:  # gym.make, not gym.spec: it imports the module of an id written "my_package:MyEnv-v0"
        env = gym.make(args.env_id)
    except (gym.error.Error, ImportError) as e:
        raise UsageError(f"--env-id {args.env_id!r} is not a gymnasium environment that gym.make can build "
                         f"({type(e).__name__}: {e})") from None
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box):
        raise UsageError(f"--env-id {args.env_id} has a {type(space).__name__} action space; "
                         "these scripts need a continuous (Box) one")
    for evaluation in (False, True):
        try:
            make(args.env_id, confounder_from_args(args, evaluation), seed=0, history=args.history,
                 history_pad=args.history_pad).close()
        except ValueError as e:
            raise UsageError(f"{'--eval-confounder' if evaluation else '--confounder'}: {e}") from None


# --------------------------------------------------------------------------------------------------------------
# Evaluation and outputs
# --------------------------------------------------------------------------------------------------------------

Policy = Callable[[np.ndarray], np.ndarray]
"""A deterministic policy: a batch of observations (1, obs_dim) -> a batch of actions (1, act_dim)."""
Critic = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A learned action value: observations (N, obs_dim) and actions (N, act_dim) -> values (N,) (the min of twin
critics where a script has two)."""


EVAL_SEED_OFFSET = 10_000  # evaluation episodes use seeds disjoint from training's, the same for every method


def evaluate(policy: Policy, env_id: str, confounder: Confounder, episodes: int, seed: int, history: int = 0,
             history_pad: str = "zero") -> dict:
    """Runs ``episodes`` episodes of ``policy`` on ``env_id`` under ``confounder`` and returns their raw returns.

    Episode i is reset with seed ``seed + EVAL_SEED_OFFSET + i`` (the confounder too), so clean and confounded
    evaluations of one run start from the same states. The policy's action is clipped to the env's action box
    before the confounder is added. The policy sees raw observations (a PPO policy normalises
    them with its frozen training statistics), with its last ``history`` transitions where it was trained with them,
    and the returns are the environment's own rewards.
    """
    env = gym.wrappers.RecordEpisodeStatistics(make(env_id, confounder, history=history, history_pad=history_pad))
    low, high = env.action_space.low, env.action_space.high
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        while True:
            # clipped here for every policy: MuJoCo clamps the control but charges its control cost on what it got
            obs, _, terminated, truncated, info = env.step(np.clip(policy(obs[None])[0], low, high))
            if terminated or truncated:
                returns.append(float(info["episode"]["r"]))
                lengths.append(int(info["episode"]["l"]))
                break
    env.close()
    return {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "returns": returns, "lengths": lengths}


def periodic_evaluation(policy: Policy, args, writer, global_step: int, history: list,
                        critic: Critic | None = None, envs=None) -> None:
    """Evaluates clean and confounded, logs ``eval/episodic_return_clean`` and ``eval/episodic_return_confounded``
    (the paper's Fig. 3, middle and bottom rows) and appends both means to ``history``. On ConfoundedLQ-v0 it also
    logs the actor's and the critic's gains and lambda (``lq/k_hat``, ``lq/k_critic``, ``lq/lambda``: see
    ``lq_gains``), so that their convergence shows in TensorBoard and in the summary's ``periodic`` list."""
    point = {"step": int(global_step)}
    for name, confounder in (("clean", Confounder("none")), ("confounded", confounder_from_args(args, True))):
        result = evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed, args.history,
                          args.history_pad)
        writer.add_scalar(f"eval/episodic_return_{name}", result["mean"], global_step)
        point[name] = result["mean"]
    if args.env_id == LQ_ID and envs is not None:
        gains = lq_gains(policy, critic, envs, args.history, args.seed, args.history_pad)
        for key in ("k_hat", "k_critic", "lambda", "lambda_critic"):
            if gains.get(key) is not None and math.isfinite(gains[key]):
                writer.add_scalar(f"lq/{key}", gains[key], global_step)
        point |= gains
    history.append(point)


def _describe(confounder: Confounder) -> dict:
    return dataclasses.asdict(confounder) | {"marginal_std": confounder.marginal_std}


def final_evaluation(policy: Policy, args) -> dict:
    """The evaluation protocol at the end of a run: ``clean``, ``confounded`` (the evaluation confounder) and the
    sensitivity sweeps: ``sweep`` (the evaluation confounder at each of ``--eval-confounder-stds``; the paper's
    Fig. 4), ``sweep_horizon`` (kind ma at each of ``--eval-confounder-horizons``) and ``sweep_prob`` (kind replace
    at each of ``--eval-confounder-probs``). Each entry names its value as ``confounder_{std,horizon,prob}``."""
    confounder = confounder_from_args(args, evaluation=True)
    out = {
        "clean": evaluate(policy, args.env_id, Confounder("none"), args.eval_episodes, args.seed, args.history,
                          args.history_pad),
        "confounded": evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed, args.history,
                               args.history_pad),
        "confounder": _describe(confounder),
        "train_confounder": _describe(confounder_from_args(args)),
    }
    sweeps = (("sweep", "std", confounder.kind, args.eval_confounder_stds),
              ("sweep_horizon", "horizon", "ma", args.eval_confounder_horizons),
              ("sweep_prob", "prob", "replace", args.eval_confounder_probs))
    for key, field, kind, values in sweeps:
        out[key] = []
        for value in values:
            swept = dataclasses.replace(confounder, kind=kind, **{field: value})
            result = evaluate(policy, args.env_id, swept, args.eval_episodes, args.seed, args.history,
                              args.history_pad)
            out[key].append({f"confounder_{field}": value, "marginal_std": swept.marginal_std, **result})
    return out


LQ_STATE_GRID = np.linspace(-1.0, 1.0, 21, dtype=np.float32)  # states s at which the gains are read off
LQ_ACTION_GRID = 1201  # actions per state at which the critic's argmax is searched (a step of 0.005 in +-3)


def lq_gains(policy: Policy, critic: Critic | None, envs, history: int = 0, seed: int = 0,
             history_pad: str = "zero") -> dict:
    """The gains of a run on ConfoundedLQ-v0 (1-D): ``k_hat``, minus the slope of the deterministic action over the
    states ``LQ_STATE_GRID``; ``k_critic``, minus the slope of argmax_a Q(s, a) over the same states (the greedy
    policy of the critic, searched on ``LQ_ACTION_GRID`` actions of the box; None without a critic);
    ``k_do = 1 / beta``; ``k_obs = 1 / beta + c``, c the slope of u_t on s_t in the training envs' recent data
    (their last ``moment_window`` steps, pooled); and lambda for each gain (``lq_lambda``).

    An agent with ``history`` sees more than s, so no state grid defines its gain: both slopes are read along
    clean rollouts instead (``lq_rollout_gains``); ``gain_source`` says which (for a memoryless agent the two
    agree where the policy is linear).

    k_critic beside k_hat says where a bias sits: a critic with k_critic near k_obs carries the confounding, and an
    actor that maximises it inherits it, whatever else it conditions on (method notes, section 8)."""
    lq = envs.envs[0].unwrapped
    if history:
        k_hat, k_critic = lq_rollout_gains(policy, critic, history, seed, history_pad=history_pad)
    else:
        grid = LQ_STATE_GRID[:, None]
        k_hat = -float(np.polyfit(grid[:, 0], policy(grid)[:, 0], 1)[0])
        k_critic = None if critic is None else _critic_gain(critic, grid, grid[:, 0], lq.action_space)
    moments = np.sum([e.unwrapped.moments for e in envs.envs], axis=0)
    c = float(moments[0] / moments[1]) if moments[1] > 0 else float("nan")
    k_do, k_obs = 1.0 / lq.beta, 1.0 / lq.beta + c
    return {"k_hat": k_hat, "k_do": k_do, "k_obs": k_obs, "data_slope": c, "lambda": lq_lambda(k_hat, k_do, k_obs),
            "k_critic": k_critic, "lambda_critic": None if k_critic is None else lq_lambda(k_critic, k_do, k_obs),
            "gain_source": "rollouts" if history else "grid"}


def _critic_gain(critic: Critic, obs: np.ndarray, states: np.ndarray, box: gym.spaces.Box) -> float:
    """Minus the slope over ``states`` of the critic's greedy action argmax_a Q(obs, a), searched on
    ``LQ_ACTION_GRID`` actions of the 1-D action ``box``."""
    actions = np.linspace(box.low[0], box.high[0], LQ_ACTION_GRID, dtype=np.float32)
    rows = np.repeat(obs, len(actions), 0)  # (states x actions, obs_dim), state-major
    values = np.asarray(critic(rows, np.tile(actions, len(obs))[:, None])).reshape(len(obs), len(actions))
    return -float(np.polyfit(states, actions[values.argmax(1)], 1)[0])


LQ_ROLLOUT_EPISODES = 10  # clean episodes whose states give an agent with history its gains
LQ_CRITIC_STATES = 200  # of their observations, at most this many (evenly spaced) for the critic's argmax


def lq_clean_rollouts(policy: Policy, history: int = 0, seed: int = 0, episodes: int = LQ_ROLLOUT_EPISODES,
                      history_pad: str = "zero") -> dict:
    """``episodes`` clean episodes of ConfoundedLQ-v0 under the deterministic ``policy``, on the evaluation seeds of
    a run of seed ``seed``, with its ``history``: per step the observation (``obs``), the unclipped action
    (``actions``), the reward (``rewards``) and the step's index within its episode (``t``); and the env's
    ``action_space``."""
    env = make(LQ_ID, Confounder("none"), history=history, history_pad=history_pad)
    low, high = env.action_space.low, env.action_space.high
    rows = {"obs": [], "actions": [], "rewards": [], "t": []}
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        t, truncated = 0, False
        while not truncated:
            action = policy(obs[None])[0]
            rows["obs"].append(obs)
            rows["actions"].append(action[0])
            obs, reward, _, truncated, _ = env.step(np.clip(action, low, high))
            rows["rewards"].append(reward)
            rows["t"].append(t)
            t += 1
    env.close()
    out = {k: np.asarray(v, dtype=np.float32 if k == "obs" else None) for k, v in rows.items()}
    return out | {"action_space": env.action_space}


def lq_rollout_gains(policy: Policy, critic: Critic | None, history: int = 0, seed: int = 0,
                     episodes: int = LQ_ROLLOUT_EPISODES, history_pad: str = "zero") -> tuple[float, float | None]:
    """(k_hat, k_critic) along clean rollouts of ConfoundedLQ-v0 (1-D, ``lq_clean_rollouts``): minus the
    least-squares slope of the deterministic action a_t on s_t over the visited observations (with their
    ``history``), and of the critic's greedy action at up to ``LQ_CRITIC_STATES`` of them (None without a critic).
    For a memoryless linear policy a = -k s both equal the grid gains of ``lq_gains``.

    Example:
        >>> k_hat, k_critic = lq_rollout_gains(lambda x: -1.3 * x[:, :1], None, history=2)
        >>> round(k_hat, 6), k_critic
        (1.3, None)
    """
    rollouts = lq_clean_rollouts(policy, history, seed, episodes, history_pad)
    obs_rows = rollouts["obs"]
    k_hat = -float(np.polyfit(obs_rows[:, 0], rollouts["actions"], 1)[0])
    if critic is None:
        return k_hat, None
    pick = obs_rows[np.linspace(0, len(obs_rows) - 1, min(LQ_CRITIC_STATES, len(obs_rows))).astype(int)]
    return k_hat, _critic_gain(critic, pick, pick[:, 0], rollouts["action_space"])


def lq_report(policy: Policy, args, envs, critic: Critic | None = None) -> dict:
    """For a run on ConfoundedLQ-v0: the gains and lambdas of ``lq_gains`` (actor and critic), and the evaluation
    returns clean, at rho and at -rho next to their closed-form values for gain k_hat."""
    lq = envs.envs[0].unwrapped
    beta, sigma, rho = lq.beta, lq.sigma, lq.rho
    out = lq_gains(policy, critic, envs, args.history, args.seed, args.history_pad) | {"beta": beta, "sigma": sigma, "rho": rho, "eval": {}}
    k_hat = out["k_hat"]
    cases = {"clean": (Confounder("none"), 0.0)}  # name: (confounder, its rho in the closed form)
    if rho == 1.0:  # the episodic bias: no -rho twin
        cases["rho"] = (Confounder("episodic", std=sigma), rho)
        out["eval"]["minus_rho"] = {"mean": float("nan"), "std": float("nan"), "closed_form": float("nan")}
    else:
        cases |= {"rho": (Confounder("ar1", std=sigma, rho=rho), rho),
                  "minus_rho": (Confounder("ar1", std=sigma, rho=-rho), -rho)}
    for name, (confounder, case_rho) in cases.items():
        result = evaluate(policy, args.env_id, confounder, args.eval_episodes, args.seed, args.history,
                          args.history_pad)
        try:
            closed = lq_return(k_hat, case_rho, beta, confounder.std if confounder.kind != "none" else 0.0,
                               lq.sigma_w)
        except ValueError:
            closed = float("nan")
        out["eval"][name] = {"mean": result["mean"], "std": result["std"], "closed_form": closed}
    return out


def bf16_matrix_units() -> dict:
    """What bf16 matmuls run on here: the CPU's AMX / AVX-512 BF16 flags (Linux /proc/cpuinfo) and, when a GPU is
    visible, whether it has bf16 tensor cores (compute capability 8.0, Ampere, or newer)."""
    import torch

    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        flags = []
    out = {"cpu_amx_bf16": "amx_bf16" in flags, "cpu_avx512_bf16": "avx512_bf16" in flags}
    if torch.cuda.is_available():
        out["cuda_bf16"] = torch.cuda.get_device_capability()[0] >= 8
    return out


def _versions() -> dict:
    import torch  # the scripts import it anyway; kept local so the module works without it for env-only use

    out = {"python": platform.python_version(), "numpy": np.__version__, "gymnasium": gym.__version__,
           "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
           "bf16_matrix_units": bf16_matrix_units()}
    try:
        import mujoco

        out["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def write_summary(run_dir: str, args, **fields) -> str:
    """Writes ``run_dir/summary.json`` atomically (temporary file, then rename): the arguments, the library
    versions and every field given (wall time, steps/s, training returns, ``eval``...). Returns its path."""
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, "summary.json")
    data = {"args": dataclasses.asdict(args), "versions": _versions(), **fields}
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(_jsonable(data), f, indent=2, allow_nan=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


class Progress:
    """A progress bar on stderr (tqdm: steps, steps/s and time left from a smoothed rate of the recent steps, the last
    training return), only on a terminal unless ``enabled`` says otherwise. The first ``update`` after a resume sets
    the start without counting the jump as speed."""

    def __init__(self, total: int, enabled: bool | None = None, interval: float = 1.0):
        from tqdm import tqdm

        enabled = sys.stderr.isatty() if enabled is None else enabled
        self.bar = tqdm(total=total, disable=not enabled, unit="step", mininterval=interval, smoothing=0.1,
                        dynamic_ncols=True, file=sys.stderr)
        self.started = False

    def update(self, step: int, last_return: float | None = None) -> None:
        if self.bar.disable:
            return
        if not self.started:  # the first step of this process (a resumed run starts where it was)
            self.started = True
            self.bar.n = self.bar.last_print_n = step
            self.bar.start_t = self.bar.last_print_t = self.bar._time()
            return
        if last_return is not None:
            self.bar.set_postfix_str(f"return {last_return:.1f}", refresh=False)
        self.bar.update(step - self.bar.n)

    def seconds_left(self) -> float:
        """The time tqdm shows as left: the remaining steps at the smoothed recent rate (nan before any rate)."""
        d = self.bar.format_dict
        return (d["total"] - d["n"]) / d["rate"] if not self.bar.disable and d["rate"] else float("nan")

    def close(self) -> None:
        self.bar.close()
