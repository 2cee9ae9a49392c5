"""Stable-Baselines3's SAC timed as our scripts time themselves: learning-phase steps/s after the random phase.
Run by benchmark/speed.py in its own environment (SB3 is no dependency of this project)."""
import argparse
import json
import time

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback


class Clock(BaseCallback):
    def __init__(self, learning_starts):
        super().__init__()
        self.learning_starts, self.start = learning_starts, None

    def _on_step(self):
        if self.start is None and self.num_timesteps >= self.learning_starts:
            self.start = time.time()
        return True


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--total-timesteps", type=int, default=15000)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    torch.set_num_threads(1)
    model = SAC("MlpPolicy", gym.make(args.env_id), learning_starts=args.learning_starts, batch_size=256,
                learning_rate=3e-4, buffer_size=1_000_000, train_freq=1, gradient_steps=1, seed=args.seed,
                policy_kwargs=dict(net_arch=[args.hidden_dim, args.hidden_dim]), device=args.device, verbose=0)
    clock, start = Clock(args.learning_starts), time.time()
    model.learn(args.total_timesteps, callback=clock)
    end = time.time()
    print(json.dumps({"sps": args.total_timesteps / (end - start),
                      "sps_learning": (args.total_timesteps - args.learning_starts) / (end - clock.start)}))
