"""The optimised updates of SAC and DoSAC (closed-form log-density, in-place ReLU, fused Adam, frozen critics in
the actor step, one fused Polyak step, optional torch.compile) against a straightforward reference on a fixed batch."""
import copy
import importlib
import math
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import dosac_continuous_action as dosac
import sac_continuous_action as sac
from conftest import env_spaces

B, OBS, ACT = 64, 5, 2
ENV = env_spaces(OBS, gym.spaces.Box(np.array([-2.0, -1.0], np.float32),  # asymmetric: the bias acts
                                     np.array([2.0, 3.0], np.float32)))


def ref_mlp(net, x):
    """CleanRL's forward, out of place, from the module's own weights."""
    x = F.relu(F.linear(x, net.fc1.weight, net.fc1.bias))
    return F.relu(F.linear(x, net.fc2.weight, net.fc2.bias))


def ref_q(qf, x, a):
    return F.linear(ref_mlp(qf, torch.cat([x, a], 1)), qf.fc3.weight, qf.fc3.bias)


def ref_mean_log_std(actor, x):
    h = ref_mlp(actor, x)
    log_std = torch.tanh(F.linear(h, actor.fc_logstd.weight, actor.fc_logstd.bias))
    log_std = sac.LOG_STD_MIN + 0.5 * (sac.LOG_STD_MAX - sac.LOG_STD_MIN) * (log_std + 1)
    return F.linear(h, actor.fc_mean.weight, actor.fc_mean.bias), log_std


def ref_action(actor, mean, log_std, eps, extra=None):
    """CleanRL's get_action with torch.distributions, given the N(0, 1) draw; extra: (K, B, act) means / log-stds."""
    normal = torch.distributions.Normal(mean, log_std.exp())
    x_t = mean + log_std.exp() * eps
    y_t = torch.tanh(x_t)
    log_prob = normal.log_prob(x_t).sum(1)
    if extra is not None:
        lp_k = torch.distributions.Normal(extra[0], extra[1].exp()).log_prob(x_t).sum(-1)
        log_prob = torch.logsumexp(torch.cat([log_prob[None], lp_k]), 0) - math.log(len(lp_k) + 1)
    log_prob = log_prob - torch.log(actor.action_scale * (1 - y_t.pow(2)) + 1e-6).sum(1)
    return y_t * actor.action_scale + actor.action_bias, log_prob.unsqueeze(1)


def batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 4 - 2, torch.randn(B, OBS, generator=g),
            (torch.rand(B, 1, generator=g) < 0.1).float(), torch.randn(B, 1, generator=g))


def sac_nets(module, actor_cls):
    torch.manual_seed(0)
    return actor_cls(ENV, 32), *[module.SoftQNetwork(ENV, 32) for _ in range(4)]


def reference_critic_loss(actor_action, qf1, qf2, qf1_t, qf2_t, alpha, gamma, obs, act, next_obs, dones, rewards):
    next_a, next_lp = actor_action(next_obs)
    min_q = torch.min(ref_q(qf1_t, next_obs, next_a), ref_q(qf2_t, next_obs, next_a)) - alpha * next_lp
    y = (rewards.flatten() + (1 - dones.flatten()) * gamma * min_q.view(-1)).detach()
    return F.mse_loss(ref_q(qf1, obs, act).view(-1), y) + F.mse_loss(ref_q(qf2, obs, act).view(-1), y)


def test_sac_losses_match_reference():
    """Test that SAC's critic and actor losses and log pi equal CleanRL's computation on a fixed batch and draw."""
    actor, qf1, qf2, qf1_t, qf2_t = sac_nets(sac, sac.Actor)
    obs, act, next_obs, dones, rewards = batch()
    eps, alpha = torch.randn(B, ACT), torch.tensor(0.2)
    ours = sac.critic_loss(actor, qf1, qf2, qf1_t, qf2_t, alpha, 0.99, obs, act, next_obs, dones, rewards, eps)[0]
    ref = reference_critic_loss(lambda o: ref_action(actor, *ref_mean_log_std(actor, o), eps),
                                qf1, qf2, qf1_t, qf2_t, alpha, 0.99, obs, act, next_obs, dones, rewards)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    loss, log_pi = sac.actor_loss_fn(actor, qf1, qf2, alpha, obs, eps)
    pi, ref_lp = ref_action(actor, *ref_mean_log_std(actor, obs), eps)
    torch.testing.assert_close(log_pi, ref_lp, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(loss, (alpha * ref_lp - torch.min(ref_q(qf1, obs, pi), ref_q(qf2, obs, pi))).mean(),
                               rtol=1e-5, atol=1e-5)


def polyak(pairs, tau):
    """Plain per-tensor Polyak averaging of each (net, target): target <- (1 - tau) target + tau net."""
    for net, target in pairs:
        for p, t in zip(net.parameters(), target.parameters()):
            t.data.mul_(1 - tau).add_(p.data, alpha=tau)


def plain_update(actor, qf1, qf2, qf1_t, qf2_t, q_opt, a_opt, log_alpha, al_opt, alpha, data, eps_q, eps_pi, z=None):
    """CleanRL's update written out plainly: critic step, actor step with the critics unfrozen, alpha step on the
    same log pi, then a per-tensor Polyak loop; z (K+1, B, z_dim) makes it DoSAC's (z_next = z for simplicity)."""
    obs, act, next_obs, dones, rewards = data
    extra = () if z is None else (z,)
    loss = (dosac if z is not None else sac).critic_loss(actor, qf1, qf2, qf1_t, qf2_t, alpha, 0.99, *data, eps_q,
                                                          *extra)[0]
    q_opt.zero_grad()
    loss.backward()
    q_opt.step()
    pi, log_pi, _ = actor.get_action(obs, *((z[0], z[1:] if len(z) > 1 else None) if z is not None else ()), eps_pi)
    actor_loss = (alpha * log_pi - torch.min(qf1(obs, pi), qf2(obs, pi))).mean()
    a_opt.zero_grad()
    actor_loss.backward()
    a_opt.step()
    alpha_loss = (-log_alpha.exp() * (log_pi.detach() - ACT)).mean()
    al_opt.zero_grad()
    alpha_loss.backward()
    al_opt.step()
    polyak([(qf1, qf1_t), (qf2, qf2_t)], 0.005)
    return log_alpha.exp().detach()


@pytest.mark.parametrize("module", [sac, dosac], ids=["sac", "dosac"])
def test_scripts_update_functions_match_plain_update(module):
    """Test that the scripts' own update_critics, update_actor (critics frozen, fused Adam, alpha on this step's
    log pi) and update_targets (one fused lerp) leave the parameters and alpha of a plain CleanRL-style update after
    three steps (alpha's by plain SGD steps, which see the loss's scale), that the critics are trainable again and got
    no gradient from the actor step, and that with alpha fixed there is no alpha loss."""
    results = []
    for ours in (True, False):
        torch.manual_seed(0)
        actor = module.InterventionalActor(ENV, 32) if module is dosac else module.Actor(ENV, 32)
        qf1, qf2, qf1_t, qf2_t = [module.SoftQNetwork(ENV, 32) for _ in range(4)]
        q_params, qt_params = [*qf1.parameters(), *qf2.parameters()], [*qf1_t.parameters(), *qf2_t.parameters()]
        q_opt = torch.optim.Adam(q_params, lr=1e-3, fused=ours)
        a_opt = torch.optim.Adam(list(actor.parameters()), lr=1e-3, fused=ours)
        log_alpha = torch.zeros(1, requires_grad=True)
        al_opt = torch.optim.SGD([log_alpha], lr=1e-2)  # Adam's first steps are lr x sign(grad): blind to the loss
        alpha = log_alpha.exp().detach()
        for step in range(3):
            data = batch(step)
            g = torch.Generator().manual_seed(100 + step)
            eps_q, eps_pi = torch.randn(B, ACT, generator=g), torch.randn(B, ACT, generator=g)
            z = (torch.randn(3, B, OBS + ACT, generator=g),) if module is dosac else ()
            if ours:
                module.update_critics(actor, qf1, qf2, qf1_t, qf2_t, q_opt, alpha, 0.99, data, eps_q, *z)
                critic_grads = [p.grad.clone() for p in q_params]
                _, _, _, alpha = module.update_actor(actor, qf1, qf2, a_opt, alpha, data[0], eps_pi, *z,
                                                     tune=(log_alpha, al_opt, -ACT))
                assert all(p.requires_grad for p in q_params)
                for p, g0 in zip(q_params, critic_grads):  # the actor step left the critics' gradients alone
                    assert torch.equal(p.grad, g0)
                module.update_targets(qt_params, q_params, 0.005)
            else:
                alpha = plain_update(actor, qf1, qf2, qf1_t, qf2_t, q_opt, a_opt, log_alpha, al_opt, alpha, data,
                                     eps_q, eps_pi, *z)
        results.append([alpha.clone()] + [p.detach().clone() for net in (actor, qf1, qf2, qf1_t, qf2_t)
                                          for p in net.parameters()])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert module.update_actor(actor, qf1, qf2, a_opt, alpha, data[0], eps_pi, *z)[2] is None  # alpha fixed: no loss


def test_reconstructor_update_lowers_its_nll_and_touches_nothing_else():
    """Test that DoSAC's update_reconstructor steps only the reconstructor, on the masked NLL of the real past, in
    fp32 by default."""
    torch.manual_seed(0)
    recon = dosac.Reconstructor(ENV, 32)
    opt = torch.optim.Adam(list(recon.parameters()), lr=1e-2)
    obs = torch.randn(B, OBS)
    past, mask = torch.cat([obs, torch.zeros(B, ACT)], 1) * 0.5 + 1.0, torch.ones(B, 1)
    mask[:8] = 0.0
    # its first step is one fp32 Adam step on that NLL (bf16 only when asked)
    ref = copy.deepcopy(recon)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    ref_nll = ref.nll(obs, past, mask.view(-1))
    ref_opt.zero_grad()
    ref_nll.backward()
    ref_opt.step()
    first = dosac.update_reconstructor(recon, opt, obs, past, mask).item()
    assert first == ref_nll.item()
    for p, p_ref in zip(recon.parameters(), ref.parameters()):
        torch.testing.assert_close(p, p_ref)
    for _ in range(50):
        last = dosac.update_reconstructor(recon, opt, obs, past, mask).item()
    assert last < first - 1.0
    # masked rows do not count: changing their target leaves the loss as it was
    other = past.clone()
    other[:8] += 100.0
    assert recon.nll(obs, other, mask.view(-1)).item() == pytest.approx(recon.nll(obs, past, mask.view(-1)).item())
    # and it is the Gaussian NLL written out, the mean over the rows with a past: many, one, none (0, not nan)
    with torch.no_grad():
        mean, log_std = recon(obs)
        per_row = (0.5 * ((past - mean) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)
        for rows in (mask.view(-1), torch.eye(B)[3]):
            nll = recon.nll(obs, past, rows).item()
            assert nll == pytest.approx((per_row[rows == 1]).mean().item(), rel=1e-5)
        assert recon.nll(obs, past, torch.zeros(B)).item() == 0.0


@pytest.mark.parametrize("k", [0, 1, 4])
def test_dosac_losses_match_reference(k):
    """Test that DoSAC's critic and actor losses equal a plain computation of Alg. 1 and the (K+1)-sample bound."""
    torch.manual_seed(0)
    actor = dosac.InterventionalActor(ENV, 32)
    qf1, qf2, qf1_t, qf2_t = [dosac.SoftQNetwork(ENV, 32) for _ in range(4)]
    obs, act, next_obs, dones, rewards = batch()
    eps, alpha = torch.randn(B, ACT), torch.tensor(0.2)
    z_dim = OBS + ACT
    z_next, z = torch.randn(k + 1, B, z_dim), torch.randn(k + 1, B, z_dim)

    def ref_actor(o, zs):
        def mean_log_std(zk):
            return ref_mean_log_std(actor, torch.cat([o, zk], -1))
        extra = None
        if k:
            ms = [mean_log_std(zk) for zk in zs[1:]]
            extra = (torch.stack([m for m, _ in ms]), torch.stack([s for _, s in ms]))
        return ref_action(actor, *mean_log_std(zs[0]), eps, extra)

    ours = dosac.critic_loss(actor, qf1, qf2, qf1_t, qf2_t, alpha, 0.99, obs, act, next_obs, dones, rewards, eps, z_next)[0]
    ref = reference_critic_loss(lambda o: ref_actor(o, z_next), qf1, qf2, qf1_t, qf2_t, alpha, 0.99, obs, act,
                                next_obs, dones, rewards)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    loss, log_pi = dosac.actor_loss_fn(actor, qf1, qf2, alpha, obs, eps, z)
    pi, ref_lp = ref_actor(obs, z)
    torch.testing.assert_close(log_pi, ref_lp, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(loss, (alpha * ref_lp - torch.min(ref_q(qf1, obs, pi), ref_q(qf2, obs, pi))).mean(),
                               rtol=1e-5, atol=1e-5)


def test_compiled_losses_match_eager():
    """Test that torch.compile of SAC's losses (--compile) gives the eager values and gradients."""
    try:
        compiled_critic, compiled_actor = torch.compile(sac.critic_loss), torch.compile(sac.actor_loss_fn)
        actor, qf1, qf2, qf1_t, qf2_t = sac_nets(sac, sac.Actor)
        obs, act, next_obs, dones, rewards = batch()
        eps, alpha = torch.randn(B, ACT), torch.tensor(0.2)
        args = (actor, qf1, qf2, qf1_t, qf2_t, alpha, 0.99, obs, act, next_obs, dones, rewards, eps)
        compiled = compiled_critic(*args)[0]
    except Exception as e:
        if shutil.which(os.environ.get("CXX", "g++")) is None:  # inductor needs a C++ compiler; anything else fails
            pytest.skip(f"no C++ compiler for torch.compile's inductor: {type(e).__name__}: {e}")
        raise
    eager = sac.critic_loss(*args)[0]
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)
    grads = []
    for loss in (compiled, eager):
        qf1.zero_grad()
        loss.backward()
        grads.append(qf1.fc1.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(compiled_actor(actor, qf1, qf2, alpha, obs, eps)[0],
                               sac.actor_loss_fn(actor, qf1, qf2, alpha, obs, eps)[0], rtol=1e-5, atol=1e-5)


def ref_mu(actor, x):
    """TD3's and DDPG's deterministic actor, out of place, from the module's own weights."""
    return torch.tanh(F.linear(ref_mlp(actor, x), actor.fc_mu.weight, actor.fc_mu.bias)) * actor.action_scale \
        + actor.action_bias


BOUND = 0.5  # the bounds given to TD3's target clamp: tighter than the box, so that the clamp acts
NOISE_CLIP = 0.3  # TD3's smoothing-noise clip: tighter than BOUND, so that both clips act on either side


def plain_deterministic_update(actor, actor_t, qfs, qf_ts, q_opt, a_opt, data, noise, gamma=0.99, tau=0.005):
    """TD3 (two critics, smoothed target) or DDPG (one critic, noise None) written out plainly from the papers."""
    obs, act, next_obs, dones, rewards = data
    with torch.no_grad():
        next_a = ref_mu(actor_t, next_obs)
        if noise is not None:  # target-policy smoothing: clip(N, -c, c) in the actor's units, then the bounds
            next_a = torch.maximum(torch.minimum(next_a + noise.clamp(-NOISE_CLIP, NOISE_CLIP) * actor_t.action_scale,
                                                 torch.tensor(BOUND)), torch.tensor(-BOUND))
        q_next = torch.stack([ref_q(t, next_obs, next_a) for t in qf_ts]).min(0).values
        y = rewards.flatten() + (1 - dones.flatten()) * gamma * q_next.view(-1)
    loss = sum(((ref_q(q, obs, act).view(-1) - y) ** 2).mean() for q in qfs)
    q_opt.zero_grad()
    loss.backward()
    q_opt.step()
    actor_loss = -ref_q(qfs[0], obs, ref_mu(actor, obs)).mean()
    a_opt.zero_grad()
    actor_loss.backward()
    a_opt.step()
    polyak([(actor, actor_t), *zip(qfs, qf_ts)], tau)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_deterministic_update_functions_match_plain_update(algo):
    """Test that TD3's and DDPG's own update_critic(s), update_actor and update_targets leave the parameters of a
    plain update written from the papers after three steps (TD3: clipped double Q, the smoothing noise clipped and
    the target action clamped to the box, the actor on Q1 only; DDPG: one critic, no smoothing)."""
    module = importlib.import_module(f"{algo}_continuous_action")
    twin = algo == "td3"
    results = []
    for ours in (True, False):
        torch.manual_seed(0)
        actor, actor_t = module.Actor(ENV), module.Actor(ENV)
        qfs, qf_ts = [module.QNetwork(ENV) for _ in range(1 + twin)], [module.QNetwork(ENV) for _ in range(1 + twin)]
        q_opt = torch.optim.Adam([p for q in qfs for p in q.parameters()], lr=1e-3)
        a_opt = torch.optim.Adam(list(actor.parameters()), lr=1e-3)
        for step in range(3):
            data = batch(step)
            noise = torch.randn(B, ACT, generator=torch.Generator().manual_seed(100 + step)) if twin else None
            if not ours:
                plain_deterministic_update(actor, actor_t, qfs, qf_ts, q_opt, a_opt, data, noise)
                continue
            if twin:
                module.update_critics(actor_t, *qfs, *qf_ts, q_opt, 0.99, data, noise, NOISE_CLIP, torch.tensor(-BOUND),
                                      torch.tensor(BOUND))
            else:
                module.update_critic(actor_t, *qfs, *qf_ts, q_opt, 0.99, data)
            module.update_actor(actor, qfs[0], a_opt, data[0])
            module.update_targets([(actor, actor_t), *zip(qfs, qf_ts)], 0.005)
        results.append([p.detach().clone() for net in (actor, actor_t, *qfs, *qf_ts) for p in net.parameters()])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_ace_update_functions_match_plain_update():
    """Test that ACE's update_critics, update_actor (alpha on a fresh draw after the actor step, CleanRL's order) and
    update_targets leave the parameters and alpha of a plain update with the causality-weighted log-density
    sum_d w_d log pi_d after three steps; the draws come from the global generator, seeded alike for both."""
    ace = importlib.import_module("ace_continuous_action")
    weights = torch.tensor([1.5, 0.5])

    def weighted_action(actor, x):
        mean, log_std = actor(x)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = mean + log_std.exp() * torch.randn_like(mean)
        y_t = torch.tanh(x_t)
        lp = normal.log_prob(x_t) - torch.log(actor.action_scale * (1 - y_t ** 2) + 1e-6)
        return y_t * actor.action_scale + actor.action_bias, (lp * weights).sum(1, keepdim=True)

    results = []
    for ours in (True, False):
        torch.manual_seed(0)
        actor = ace.Actor(ENV, 32)
        qf1, qf2, qf1_t, qf2_t = [ace.SoftQNetwork(ENV, 32) for _ in range(4)]
        q_opt = torch.optim.Adam([*qf1.parameters(), *qf2.parameters()], lr=1e-3)
        a_opt = torch.optim.Adam(list(actor.parameters()), lr=1e-3)
        log_alpha = torch.zeros(1, requires_grad=True)
        al_opt = torch.optim.Adam([log_alpha], lr=1e-2)
        alpha = 1.0
        for step in range(3):
            data = batch(step)
            obs, act, next_obs, dones, rewards = data
            torch.manual_seed(100 + step)
            if ours:
                ace.update_critics(actor, qf1, qf2, qf1_t, qf2_t, q_opt, alpha, 0.99, weights, data)
                _, _, alpha = ace.update_actor(actor, qf1, qf2, a_opt, alpha, weights, obs, tune=(log_alpha, al_opt, -ACT))
                ace.update_targets([(qf1, qf1_t), (qf2, qf2_t)], 0.005)
                continue
            with torch.no_grad():
                next_a, next_lp = weighted_action(actor, next_obs)
                y = rewards.flatten() + (1 - dones.flatten()) * 0.99 * (
                    torch.min(qf1_t(next_obs, next_a), qf2_t(next_obs, next_a)) - alpha * next_lp).view(-1)
            loss = ((qf1(obs, act).view(-1) - y) ** 2).mean() + ((qf2(obs, act).view(-1) - y) ** 2).mean()
            q_opt.zero_grad()
            loss.backward()
            q_opt.step()
            pi, lp = weighted_action(actor, obs)
            a_opt.zero_grad()
            (alpha * lp - torch.min(qf1(obs, pi), qf2(obs, pi))).mean().backward()
            a_opt.step()
            with torch.no_grad():
                _, lp = weighted_action(actor, obs)
            al_opt.zero_grad()
            (-log_alpha.exp() * (lp - ACT)).mean().backward()
            al_opt.step()
            alpha = log_alpha.exp().item()
            polyak([(qf1, qf1_t), (qf2, qf2_t)], 0.005)
        results.append([torch.tensor(alpha)] + [p.detach().clone() for net in (actor, qf1, qf2, qf1_t, qf2_t)
                                                for p in net.parameters()])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert ace.update_actor(actor, qf1, qf2, a_opt, alpha, weights, obs)[1] is None  # alpha fixed: no loss


def rel_err(a, b):
    """max |a - b| / max |b|: bf16 keeps 8 bits of mantissa (relative rounding 2^-9 per op), matmuls accumulate in
    fp32, so two hidden layers stay well under 1% of the values' scale."""
    return ((a.float() - b).abs().max() / b.abs().max()).item()


@pytest.mark.parametrize("module,k", [(sac, 0), (dosac, 0), (dosac, 4)], ids=["sac", "dosac", "dosac_k4"])
def test_bf16_update_within_tolerance_of_fp32(module, k):
    """Test that --precision bf16 changes the numbers (bf16 runs) by little: from the same width-256 networks and
    batch, update_critics and update_actor (and DoSAC's update_reconstructor) with bf16 give losses, Q-values and
    log pi within 2% (of the largest value) of fp32 (measured: under 0.5%) and gradients within 10% in norm
    (measured: 0.1-6%, the worst the first layers' weights, whose batch sums cancel most), and leave the weights fp32;
    whether that changes learning is the parity benchmark's question (docs/speed.md)."""
    import copy
    torch.manual_seed(0)
    actor = module.InterventionalActor(ENV, 256) if module is dosac else module.Actor(ENV, 256)
    nets = [actor, *[module.SoftQNetwork(ENV, 256) for _ in range(4)]]
    if module is dosac:
        nets.append(dosac.Reconstructor(ENV, 256))
    data = batch()
    g = torch.Generator().manual_seed(1)
    eps_q, eps_pi = torch.randn(B, ACT, generator=g), torch.randn(B, ACT, generator=g)
    z = (torch.randn(k + 1, B, OBS + ACT, generator=g),) if module is dosac else ()
    with torch.autocast("cpu", torch.bfloat16):  # the output layers run in fp32 inside the autocast
        heads = [*(nets[0](data[0], z[0][0]) if z else nets[0](data[0])), nets[1](data[0], data[1]),
                 *(nets[5](data[0]) if z else ())]
    assert [h.dtype for h in heads] == [torch.float32] * len(heads)
    runs = []
    for bf16 in (False, True):
        actor, qf1, qf2, qf1_t, qf2_t, *recon = copy.deepcopy(nets)
        q_opt = torch.optim.Adam([*qf1.parameters(), *qf2.parameters()], lr=1e-3)
        a_opt = torch.optim.Adam(list(actor.parameters()), lr=1e-3)
        out = module.update_critics(actor, qf1, qf2, qf1_t, qf2_t, q_opt, torch.tensor(0.2), 0.99, data, eps_q, *z,
                                    bf16=bf16)
        q_grads = [p.grad.clone() for p in qf1.parameters()]
        actor_loss, log_pi, _, _ = module.update_actor(actor, qf1, qf2, a_opt, torch.tensor(0.2), data[0], eps_pi,
                                                       *z, bf16=bf16)
        values = [out[0], out[3], out[4], actor_loss, log_pi]
        grads = q_grads + [p.grad.clone() for p in actor.parameters()]
        if recon:
            r_opt = torch.optim.Adam(list(recon[0].parameters()), lr=1e-3)
            past, mask = torch.randn(B, OBS + ACT, generator=torch.Generator().manual_seed(2)), torch.ones(B, 1)
            values.append(dosac.update_reconstructor(recon[0], r_opt, data[0], past, mask, bf16=bf16))
            grads += [p.grad.clone() for p in recon[0].parameters()]
        assert all(p.dtype == torch.float32 for net in (actor, qf1, qf2, *recon) for p in net.parameters())
        assert all(v.dtype == torch.float32 for v in values)  # output layers, losses and log-densities in fp32
        runs.append((values, grads))
    (v32, g32), (v16, g16) = runs
    errors = [rel_err(a, b) for a, b in zip(v16, v32)]
    assert max(errors) < 0.02, errors
    assert max(errors) > 0, "bf16 gave fp32's numbers exactly: the hidden layers did not run in bf16"
    for a, b in zip(g16, g32):
        assert ((a - b).norm() / b.norm()).item() < 0.1
