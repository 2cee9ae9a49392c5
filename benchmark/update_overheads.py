"""What one SAC update costs beyond its matmuls, and two cuts of that cost tried for --precision bf16 (issue 13).

Times the update alone (no env, a fixed random batch of 256 at Hopper-v4's dims, one torch thread) of
sac_continuous_action.py's own update_critics / update_actor / update_targets in fp32 and bf16 (autocast), beside
two prototypes of cheaper bf16 updates that the scripts do not use:

- bf16_twin: both critics as one batched matmul per layer (torch.baddbmm over stacked weights), autocast as the
  scripts'; the twin critics' forward and backward then issue half the ops.
- bf16_compile (on request): the scripts' bf16 update with its losses under torch.compile, as --compile does.
- bf16_master: no autocast; the hidden layers' weights are bf16 parameters, the optimizers step fp32 master copies
  (Polyak targets too) and copy them back once per step, so no weight is cast in a forward nor its grad in a backward.

Width 16 gives the floor: what an update costs when its matmuls cost next to nothing. Each (repeat, width, variant)
runs in a fresh process, alternated; the table has medians and ranges.

    python benchmark/update_overheads.py                       # widths 16 256 512, 3 repeats, about 3 minutes
"""
import argparse
import os
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

VARIANTS = ["fp32", "bf16", "bf16_twin", "bf16_master"]
COMPILED = "bf16_compile"  # on request (--variants): the scripts' bf16 losses under torch.compile (--compile)
OBS_DIM, ACT_DIM, BATCH = 11, 3, 256  # Hopper-v4


def update_step(width, variant):
    """A function that runs one whole update (critics, actor, targets) of the variant at this width."""
    import gymnasium as gym
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sac_continuous_action as sac

    env = types.SimpleNamespace(single_observation_space=gym.spaces.Box(-1, 1, (OBS_DIM,)),
                                single_action_space=gym.spaces.Box(-1, 1, (ACT_DIM,)))
    data = [torch.randn(BATCH, OBS_DIM), torch.rand(BATCH, ACT_DIM) * 2 - 1, torch.randn(BATCH, OBS_DIM),
            (torch.rand(BATCH, 1) < 0.02).float(), torch.randn(BATCH, 1)]
    alpha, gamma, tau, bf16 = torch.tensor(0.2), 0.99, 0.005, variant != "fp32"

    def eps():
        return torch.randn(BATCH, ACT_DIM)

    def freeze(params, frozen):
        for p in params:
            p.requires_grad_(not frozen)

    if variant in ("fp32", "bf16", COMPILED):  # the script's own update
        if variant == COMPILED:
            sac.critic_loss, sac.actor_loss_fn = torch.compile(sac.critic_loss), torch.compile(sac.actor_loss_fn)
        actor = sac.Actor(env, width)
        qf1, qf2, qf1_target, qf2_target = (sac.SoftQNetwork(env, width) for _ in range(4))
        q_params, q_target_params = [*qf1.parameters(), *qf2.parameters()], [*qf1_target.parameters(),
                                                                              *qf2_target.parameters()]
        q_optimizer = torch.optim.Adam(q_params, lr=1e-3, fused=True)
        actor_optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True)

        def step():
            sac.update_critics(actor, qf1, qf2, qf1_target, qf2_target, q_optimizer, alpha, gamma, data, eps(), bf16)
            sac.update_actor(actor, qf1, qf2, actor_optimizer, alpha, data[0], eps(), None, bf16)
            sac.update_targets(q_target_params, q_params, tau)
        return step

    if variant == "bf16_twin":
        class TwinQ(nn.Module):  # (2, B, in) @ (2, in, out): both critics per op
            def __init__(self):
                super().__init__()
                dims = [OBS_DIM + ACT_DIM, width, width, 1]
                self.w = nn.ParameterList([nn.Parameter(torch.randn(2, i, o) / i ** 0.5) for i, o in zip(dims, dims[1:])])
                self.b = nn.ParameterList([nn.Parameter(torch.zeros(2, 1, o)) for o in dims[1:]])

            def forward(self, x, a):
                x = torch.cat([x, a], 1).expand(2, -1, -1)
                x = F.relu(torch.baddbmm(self.b[0], x, self.w[0]), inplace=True)
                x = F.relu(torch.baddbmm(self.b[1], x, self.w[1]), inplace=True)
                with torch.autocast("cpu", enabled=False):  # the output layer in fp32, as the scripts'
                    return torch.baddbmm(self.b[2], x.float(), self.w[2])

        actor, qf, qf_target = sac.Actor(env, width), TwinQ(), TwinQ()
        qf_target.load_state_dict(qf.state_dict())
        q_params, q_target_params = list(qf.parameters()), list(qf_target.parameters())
        q_optimizer = torch.optim.Adam(q_params, lr=1e-3, fused=True)
        actor_optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True)

        def step():
            with torch.autocast("cpu", torch.bfloat16):
                with torch.no_grad():
                    next_actions, next_log_pi, _ = actor.get_action(data[2], eps())
                    next_q = qf_target(data[2], next_actions).min(0).values - alpha * next_log_pi
                    target = data[4].flatten() + (1 - data[3].flatten()) * gamma * next_q.view(-1)
                q = qf(data[0], data[1]).view(2, -1)
                loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
            q_optimizer.zero_grad()
            loss.backward()
            q_optimizer.step()
            freeze(q_params, True)
            with torch.autocast("cpu", torch.bfloat16):
                pi, log_pi, _ = actor.get_action(data[0], eps())
                actor_loss = (alpha * log_pi - qf(data[0], pi).min(0).values).mean()
            actor_optimizer.zero_grad()
            actor_loss.backward()
            actor_optimizer.step()
            freeze(q_params, False)
            sac.update_targets(q_target_params, q_params, tau)
        return step

    class Q(nn.Module):  # bf16_master: hidden layers in bf16, the output layer fp32
        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(OBS_DIM + ACT_DIM, width).bfloat16()
            self.fc2 = nn.Linear(width, width).bfloat16()
            self.fc3 = nn.Linear(width, 1)

        def forward(self, x, a):
            x = F.relu(self.fc1(torch.cat([x, a], 1).bfloat16()), inplace=True)
            return self.fc3(F.relu(self.fc2(x), inplace=True).float())

    class Actor(sac.Actor):
        def __init__(self):
            super().__init__(env, width)
            self.fc1.bfloat16()
            self.fc2.bfloat16()

        def forward(self, x):
            x = F.relu(self.fc1(x.bfloat16()), inplace=True)
            x = F.relu(self.fc2(x), inplace=True).float()
            log_std = torch.tanh(self.fc_logstd(x))
            return self.fc_mean(x), sac.LOG_STD_MIN + 0.5 * (sac.LOG_STD_MAX - sac.LOG_STD_MIN) * (log_std + 1)

    def masters(params):
        return [p.detach().float().requires_grad_() for p in params]

    class MixedAdam:  # Adam on fp32 masters of the bf16 parameters, copied back after each step
        def __init__(self, params, lr):
            self.params = list(params)
            self.masters = masters(self.params)
            self.adam = torch.optim.Adam(self.masters, lr=lr, fused=True)

        def step(self, loss):
            for p in self.params:
                p.grad = None
            loss.backward()
            for m, p in zip(self.masters, self.params):
                m.grad = p.grad.float()
            self.adam.step()
            with torch.no_grad():
                torch._foreach_copy_(self.params, self.masters)

    actor = Actor()
    qf1, qf2, qf1_target, qf2_target = (Q() for _ in range(4))
    q_params, q_target_params = [*qf1.parameters(), *qf2.parameters()], [*qf1_target.parameters(),
                                                                          *qf2_target.parameters()]
    q_optimizer, actor_optimizer = MixedAdam(q_params, 1e-3), MixedAdam(actor.parameters(), 3e-4)
    target_masters = masters(q_target_params)

    def step():
        loss = sac.critic_loss(actor, qf1, qf2, qf1_target, qf2_target, alpha, gamma, *data, eps())[0]
        q_optimizer.step(loss)
        freeze(q_params, True)
        actor_optimizer.step(sac.actor_loss_fn(actor, qf1, qf2, alpha, data[0], eps())[0])
        freeze(q_params, False)
        with torch.no_grad():
            torch._foreach_lerp_(target_masters, q_optimizer.masters, tau)
            torch._foreach_copy_(q_target_params, target_masters)
    return step


def one(width, variant, updates):
    """Updates/s of one variant in this process, after 30 untimed updates."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    step = update_step(width, variant)
    for _ in range(30):
        step()
    start = time.perf_counter()
    for _ in range(updates):
        step()
    return updates / (time.perf_counter() - start)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--widths", nargs="+", type=int, default=[16, 256, 512])
    p.add_argument("--variants", nargs="+", default=VARIANTS, choices=[*VARIANTS, COMPILED])
    p.add_argument("--updates", type=int, default=300, help="timed updates per process")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--one", nargs=2, metavar=("WIDTH", "VARIANT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print(one(int(args.one[0]), args.one[1], args.updates))
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    rates = {}
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    for _ in range(args.repeats):  # alternated: every variant once per repeat
        for width in args.widths:
            for variant in args.variants:
                out = subprocess.run([sys.executable, __file__, "--one", str(width), variant, "--updates",
                                      str(args.updates)], env=env, capture_output=True, text=True, check=True)
                rates.setdefault((width, variant), []).append(float(out.stdout.split()[-1]))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print("| width | variant | updates/s (median) | min - max | / bf16 (autocast), paired: median [min - max] |\n"
          "|---|---|---|---|---|")
    for (width, variant), r in rates.items():  # paired: the ratio within each repeat, which shares its machine state
        ratios = [a / b for a, b in zip(r, rates.get((width, "bf16"), []))]
        paired = f"{statistics.median(ratios):.2f}x [{min(ratios):.2f} - {max(ratios):.2f}]" if ratios else ""
        print(f"| {width} | {variant} | {statistics.median(r):.1f} | {min(r):.1f} - {max(r):.1f} | {paired} |")


if __name__ == "__main__":
    main()
