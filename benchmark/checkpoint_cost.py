"""Size and write / read time of a SAC checkpoint with a full replay buffer (default 1e6 transitions), for Hopper
and Humanoid observation sizes, through the scripts' own Checkpointer.

    python benchmark/checkpoint_cost.py                # Hopper-v4 and Humanoid-v4, 1e6 transitions
"""
import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import checkpoints  # noqa: E402
import confounding  # noqa: E402
import sac_continuous_action as sac  # noqa: E402


def measure(env_id, size):
    args = dataclasses.replace(sac.Args(), env_id=env_id, buffer_size=size)
    envs = gym.vector.SyncVectorEnv([sac.make_env(env_id, 1, 0, False, "x", confounding.Confounder("none"))],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.reset(seed=1)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    rb = sac.ReplayBuffer(size, obs_dim, act_dim, torch.device("cpu"), 0)
    rng = np.random.default_rng(0)
    for name in ("obs", "next_obs", "actions", "rewards", "dones"):
        getattr(rb, name)[:] = rng.standard_normal(getattr(rb, name).shape, dtype=np.float32)
    rb.pos, rb.full = 0, True
    objects = {"actor": sac.Actor(envs), "qf1": sac.SoftQNetwork(envs), "qf2": sac.SoftQNetwork(envs), "rb": rb}
    with tempfile.TemporaryDirectory() as run_dir:
        ckpt = checkpoints.Checkpointer(run_dir, args, sac.__file__)
        start = time.time()
        ckpt.save(ckpt.capture(objects, envs, iteration=0, global_step=size), size)
        write = time.time() - start
        start = time.time()
        state = ckpt.load()
        read = time.time() - start
        assert state is not None
    return ckpt.bytes / 2**20, write, read


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-ids", nargs="+", default=["Hopper-v4", "Humanoid-v4"])
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    args = p.parse_args()
    print("| env | transitions | checkpoint MiB | write s (incl. CRC) | read + verify s |\n|---|---|---|---|---|")
    for env_id in args.env_ids:
        mib, write, read = measure(env_id, args.buffer_size)
        print(f"| {env_id} | {args.buffer_size} | {mib:.0f} | {write:.1f} | {read:.1f} |", flush=True)
