"""How well --critic-action iv's estimate of the executed action fits an env, before any training: a rollout of a
random-exploration policy under a confounder, fed to instruments.ExecutedActionIV as the scripts feed it, then the
estimate a^ against the executed a + u that the wrapper reports (the oracle the estimate stands in for).

    python benchmark/iv_fit.py --env-id ConfoundedLQ-v0 --steps 20000
    python benchmark/iv_fit.py --env-id Hopper-v4 --steps 50000
    python benchmark/iv_fit.py --env-id Reacher-v4 --confounder episodic

The policy: on ConfoundedLQ-v0 a = 3 tanh(-0.5 s + 0.4 d), d ~ N(0, 1); elsewhere uniform random actions, d the
action in [-1, 1] units (as in the scripts' warm-up).
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import confounding  # noqa: E402
import instruments  # noqa: E402


def rollout(env_id, confounder, steps, seed=0, lags=0):
    """Feeds steps transitions to an ExecutedActionIV and fits it; returns it and the float32 tensors (obs, nominal
    action, next obs, executed action) of every step. ConfoundedLQ-v0 acts a = 3 tanh(-0.5 s + 0.4 d), d ~ N(0, 1);
    other envs act uniformly at random, d = a in [-1, 1] units."""
    env = confounding.make(env_id, confounder, seed=seed)
    space = env.action_space
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(space.shape))
    iv = instruments.ExecutedActionIV(obs_dim, act_dim, 1, lags, *confounding.executed_bounds(env_id, confounder, space))
    rng = np.random.default_rng(seed)
    lq = env_id == confounding.LQ_ID
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        d = rng.normal(size=act_dim) if lq else rng.uniform(-1.0, 1.0, size=act_dim)
        a = 3.0 * np.tanh(-0.5 * obs + 0.4 * d) if lq else space.low + (space.high - space.low) * (d + 1.0) / 2.0
        a = a.astype(np.float32)
        next_obs, _, term, trunc, info = env.step(a)
        iv.observe(obs[None], a[None], next_obs[None], d[None], [term or trunc])
        rows.append(np.concatenate([obs, a, next_obs, info["executed_action"]]))
        obs = next_obs if not (term or trunc) else env.reset()[0]
    iv.fit()
    rows = torch.tensor(np.array(rows), dtype=torch.float32)
    return iv, torch.split(rows, [obs_dim, act_dim, obs_dim, act_dim], dim=1)


def fit_quality(iv, obs, actions, next_obs, executed) -> dict:
    """RMSE of the estimate and of the nominal action against the executed one, and corr(u^, u) per action dim."""
    estimate = iv.executed(obs, actions, next_obs)
    u, u_hat = (executed - actions).numpy(), (estimate - actions).numpy()
    return {"rmse_estimate": float((estimate - executed).pow(2).mean().sqrt()),
            "rmse_nominal": float((actions - executed).pow(2).mean().sqrt()),
            "corr_u": [float(np.corrcoef(u[:, i], u_hat[:, i])[0, 1]) for i in range(u.shape[1])]}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--steps", type=int, default=50000)
    p.add_argument("--confounder", default="ar1", choices=["ar1", "episodic"], help="std 0.5 either way")
    p.add_argument("--rho", type=float, default=0.8, help="the AR(1) confounder's rho")
    p.add_argument("--lags", type=int, default=0, help="--iv-lags (0: the scripts' default)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    episodic = args.confounder == "episodic"
    confounder = confounding.Confounder(args.confounder, std=0.5, rho=0.0 if episodic else args.rho)
    iv, rows = rollout(args.env_id, confounder, args.steps, args.seed, args.lags)
    q = fit_quality(iv, *rows)
    name = "episodic" if episodic else f"ar1 rho {args.rho}"
    print(f"{args.env_id}, {name} std 0.5, {args.steps} steps, {iv.lags} lags: RMSE of a^ against a + u "
          f"{q['rmse_estimate']:.3f} (the nominal a: {q['rmse_nominal']:.3f}); corr(u^, u) per action dim "
          f"{', '.join(f'{c:.2f}' for c in q['corr_u'])}")


if __name__ == "__main__":
    main()
