"""Shared helpers: run a training script as a user would, read what it wrote; the spaces of a stand-in env."""
import json
import math
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import forkrun

# one torch thread in the test processes too, as in the scripts: with two workers on two cores, a second thread
# beside a busy process makes in-process training (DoSAC's closed-form fits) several times slower
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# tiny budgets that still reach every code path: random phase, updates, delayed actor steps, the logging branch
# (every 100 iterations off-policy, every rollout on-policy), periodic and final evaluation, the sweep;
# Pendulum's 200-step episodes end in truncations, which must bootstrap. One evaluation episode each (they were
# half of a tiny run's time): the smoke test runs two, and evaluate's episodes are tested in-process
EVAL_TINY = ["--eval-frequency", "250", "--eval-episodes", "1", "--eval-confounder-stds", "0.3", "1.2"]
OFF_POLICY_TINY = ["--total-timesteps", "500", "--learning-starts", "250", "--batch-size", "32", "--buffer-size", "1000"]
ON_POLICY_TINY = ["--total-timesteps", "512", "--num-steps", "128", "--num-minibatches", "4", "--update-epochs", "2"]
TINY = [*OFF_POLICY_TINY, "--hidden-dim", "32", *EVAL_TINY]  # SAC and DoSAC
TINY_FLAGS = {
    "sac_continuous_action.py": TINY,
    "dosac_continuous_action.py": TINY,
    "ace_continuous_action.py": [*TINY, "--num-layers", "2", "--causal-method", "sink_lasso",
                                 "--causal-sample-interval", "200", "--reset-interval", "100"],
    "td3_continuous_action.py": [*OFF_POLICY_TINY, *EVAL_TINY],
    "ddpg_continuous_action.py": [*OFF_POLICY_TINY, *EVAL_TINY],
    "ppo_continuous_action.py": [*ON_POLICY_TINY, *EVAL_TINY],
    "rpo_continuous_action.py": [*ON_POLICY_TINY, *EVAL_TINY],
}


def env_spaces(obs_dim, action_space):
    """What the scripts' networks read of a vector env: its single observation space (obs_dim unbounded dimensions)
    and its single action space."""
    return SimpleNamespace(single_observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,)),
                           single_action_space=action_space)


def run_script(script, *flags, cwd, check=True, timeout=600, path=()):
    """Runs `python script flags...` in `cwd` with one torch thread (and the folders `path` importable), in a process
    forked from a server with torch imported (tests/forkrun.py); returns the CompletedProcess."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(ROOT), *map(str, path)]))
    proc = forkrun.run(str(ROOT / script), [*map(str, flags)], cwd=cwd, env=env, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


TOY_ENVS = '''"""A user's own env module, named on the command line as toy_envs:Truncated-v0 (gym.make imports it)."""
import gymnasium as gym
import numpy as np


class Constant(gym.Env):
    """obs 0 and reward 1 at every step; each episode ends after one step, by a termination or by the time limit."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, terminate=False):
        self.terminate = terminate

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 1.0, self.terminate, False, {}


class FailsInEvaluation(Constant):
    """Trains as Constant with 10-step episodes; refuses the evaluation's reset seeds (10000 and up)."""

    def reset(self, *, seed=None, options=None):
        if seed is not None and seed >= 10000:
            raise RuntimeError("evaluation episodes are refused by this test env")
        return super().reset(seed=seed, options=options)


gym.register("Truncated-v0", entry_point=Constant, max_episode_steps=1)
gym.register("FailsInEvaluation-v0", entry_point=FailsInEvaluation, max_episode_steps=10)
gym.register("Terminated-v0", entry_point=Constant, max_episode_steps=5, kwargs={"terminate": True})
'''


@pytest.fixture(scope="session")
def toy_envs(tmp_path_factory):
    """A folder holding the module toy_envs (TOY_ENVS), to put on PYTHONPATH."""
    folder = tmp_path_factory.mktemp("user_module")
    (folder / "toy_envs.py").write_text(TOY_ENVS)
    return folder


def last_scalar(cwd, run_name, tag):
    """The last value a run logged under a TensorBoard tag."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(cwd) / "runs" / run_name), size_guidance={"scalars": 0})
    acc.Reload()
    return acc.Scalars(tag)[-1].value


def read_summary(cwd, run_name):
    return json.loads((Path(cwd) / "runs" / run_name / "summary.json").read_text())


def scalar_tags(cwd, run_name):
    """The TensorBoard scalar tags a run wrote, with their number of points."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(Path(cwd) / "runs" / run_name), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: len(acc.Scalars(tag)) for tag in acc.Tags()["scalars"]}


def assert_eval_finite(summary, sweep_stds=(0.3, 1.2)):
    ev = summary["eval"]
    for name in ("clean", "confounded"):
        assert len(ev[name]["returns"]) >= 1 and all(math.isfinite(r) for r in ev[name]["returns"])
        assert math.isfinite(ev[name]["mean"]) and math.isfinite(ev[name]["std"])
    assert [p["confounder_std"] for p in ev["sweep"]] == list(sweep_stds)
    assert all(math.isfinite(p["mean"]) for p in ev["sweep"])
    assert math.isfinite(summary["sps"]) and summary["wall_time"] > 0


@pytest.fixture(scope="session")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


# module-scoped set-ups that several tests read (uninterrupted reference runs, a sweep, a closed-form fit)
SHARED_SETUPS = ("straight", "tiny_sweep", "linear_gaussian")


def pytest_collection_modifyitems(config, items):
    """Under `-n 2 --dist loadgroup` the tests spread one by one over both workers, except that the tests reading
    one of SHARED_SETUPS run in one worker, so that none is built twice (xdist_group marks)."""
    for item in items:
        for name in SHARED_SETUPS:
            if name in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(name))
