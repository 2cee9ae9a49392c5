"""ACE's parts: causal weights on data with a known answer, gradient dormancy, the soft reset, and smoke runs."""
import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn

import ace_continuous_action as ace
from conftest import ROOT, TINY, assert_eval_finite, env_spaces, read_summary, run_script, scalar_tags


@pytest.mark.parametrize("method", ["directlingam", "sink_lasso"])
def test_causal_weights_favour_the_dimension_the_reward_depends_on(method):
    """Test that with r = 3 a_0 + 0.1 a_1 + 0 a_2 + 0.5 s_0 + noise, a_0 gets the largest weight, a_2 not more than
    a_1, and the weights are positive and sum to |A| (non-Gaussian data, as LiNGAM assumes)."""
    rng = np.random.default_rng(0)
    n = 3000
    s = rng.laplace(size=(n, 2))
    a = rng.uniform(-1, 1, size=(n, 3))
    r = 3 * a[:, 0] + 0.1 * a[:, 1] + 0.5 * s[:, 0] + 0.2 * rng.laplace(size=n)
    w = ace.causal_weights(s, a, r, method)
    assert w.shape == (3,) and np.all(w > 0)
    assert w.sum() == pytest.approx(3.0)
    assert w[0] > 2.5 and w[0] > w[1] >= w[2] - 0.05


def test_sink_regression_ignores_offsets_and_survives_large_coefficients():
    """Test that shifting every column (states, actions, reward) by a constant leaves the sink regression's weights as
    they were (the coefficients are those of centred data), and that a reward 400 times an action gives finite
    weights, all on that action (the softmax is taken after subtracting the largest coefficient)."""
    method = "sink_lasso"
    rng = np.random.default_rng(3)
    n = 2000
    s, a = rng.laplace(size=(n, 2)), rng.uniform(-1, 1, size=(n, 2))
    r = 1.5 * a[:, 0] + 0.5 * s[:, 1] + 0.2 * rng.laplace(size=n)
    centred = ace.causal_weights(s, a, r, method)
    np.testing.assert_allclose(ace.causal_weights(s + [5.0, -3.0], a + [2.0, 1.0], r + 7.0, method), centred,
                               atol=1e-6)
    np.testing.assert_allclose(ace.causal_weights(s, a, 400 * a[:, 0] + 0.2 * rng.laplace(size=n), method), [2.0, 0.0],
                               atol=1e-6)


def test_directlingam_finds_the_order_the_sink_regression_assumes():
    """Test where the two methods part: with a state column caused by the reward (s_0 = r + small noise), the sink
    regression, which takes r to be caused by everything else, puts r's variation on s_0 and leaves the actions
    about equal weights, while DirectLiNGAM finds s_0 downstream of r and keeps r's action coefficients (2, 0.5):
    weights 2 softmax(2, 0.5)."""
    rng = np.random.default_rng(2)
    n = 1000
    a = rng.uniform(-1, 1, size=(n, 2))
    r = 2 * a[:, 0] + 0.5 * a[:, 1] + 0.3 * rng.uniform(-1, 1, size=n)
    s = np.stack([r + 0.05 * rng.uniform(-1, 1, size=n), rng.laplace(size=n)], 1)
    e = np.exp([2.0, 0.5])
    np.testing.assert_allclose(ace.causal_weights(s, a, r, "directlingam"), 2 * e / e.sum(), atol=0.02)
    np.testing.assert_allclose(ace.causal_weights(s, a, r, "sink_lasso"), 1.0, atol=0.05)


def test_equal_coefficients_give_unit_weights():
    """Test that a reward with no action effect gives weights of one (the softmax of equal coefficients)."""
    rng = np.random.default_rng(1)
    s, a = rng.laplace(size=(2000, 2)), rng.uniform(-1, 1, size=(2000, 2))
    w = ace.causal_weights(s, a, s[:, 0] + 0.01 * rng.laplace(size=2000), "sink_lasso")
    np.testing.assert_allclose(w, 1.0, atol=0.02)


class Trunk(nn.Module):
    def __init__(self):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 6), nn.ReLU())


def test_dormant_ratio_counts_neurons_with_small_gradients():
    """Test that neurons whose gradient norm is under 5% of their layer's mean count as dormant, and only those."""
    net = Trunk()
    first, second = net.trunk[0], net.trunk[2]
    first.weight.grad, first.bias.grad = torch.ones(4, 3), torch.ones(4)
    first.weight.grad[1] = 1e-4  # one of 4 dormant
    first.bias.grad[1] = 0.0
    second.weight.grad, second.bias.grad = torch.ones(6, 4), torch.zeros(6)
    second.weight.grad[[0, 3]] = 0.0  # two of 6 dormant
    assert ace.dormant_ratio(net, 0.05) == pytest.approx(3 / 10)
    second.weight.grad[3] = 0.2  # norm 0.4 against a layer mean of (4 x 2 + 0.4) / 6 = 1.4: above 5%
    assert ace.dormant_ratio(net, 0.05) == pytest.approx(2 / 10)
    # a score exactly at the threshold is not dormant: strictly below, as ACE's code (cal_dormant_grad) counts
    first.weight.grad, first.bias.grad = torch.zeros(4, 3), torch.zeros(4)
    first.weight.grad[:, 0] = torch.tensor([1.0, 3.0, 2.0, 2.0])  # mean 2, threshold 0.5 x 2 = 1: the first ties
    second.weight.grad, second.bias.grad = torch.ones(6, 4), torch.zeros(6)
    assert ace.dormant_ratio(net, 0.5) == 0.0


def test_dormant_ratio_of_signed_gradients_at_the_default_threshold():
    """Test the score on signed gradients, where the bias decides a neuron, at the default threshold (5%), against a
    layer mean far from one, and that it is nan before any gradient (no update yet)."""
    net = Trunk()
    first, second = net.trunk[0], net.trunk[2]
    first.weight.grad = torch.tensor([[-1.0, -1.0, -1.0], [0.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [1e-3, 0.0, 0.0]])
    first.bias.grad = torch.tensor([-1.0, -1.0, 0.0, 0.0])
    # scores sqrt(w^2 + b^2): 2, 1 (its bias alone), 2, 0.001; 5% of their mean 1.25 is 0.0625: one dormant
    second.weight.grad, second.bias.grad = torch.zeros(6, 4), torch.zeros(6)
    second.weight.grad[:4, 0] = 4.0
    second.weight.grad[4, 0] = 0.1  # scores 4 x 4, 0.1, 0: 5% of their mean 2.68 is 0.134: two dormant
    assert ace.dormant_ratio(net) == pytest.approx(3 / 10)
    assert np.isnan(ace.dormant_ratio(Trunk()))


def test_soft_reset_moves_by_the_factor_and_clears_optimizer_state():
    """Test that theta becomes factor theta + (1 - factor) theta_0, theta_0 a fresh init, and Adam's state is gone."""
    torch.manual_seed(0)
    net = Trunk()
    opt = torch.optim.Adam(net.parameters())
    net.trunk[0](torch.randn(5, 3)).sum().backward()
    opt.step()
    assert len(opt.state) > 0
    before = [p.clone() for p in net.parameters()]
    ace.soft_reset([net], [opt], factor=0.7, seed=3)
    assert len(opt.state) == 0
    g = torch.Generator().manual_seed(3)
    # parameters in order: layer 1 weight and bias (fan-in 3), layer 2 weight and bias (fan-in 4)
    for p, p_before, fan_in in zip(net.parameters(), before, (3, 3, 4, 4)):
        bound = 1 / np.sqrt(fan_in)
        fresh = torch.rand(p.shape, generator=g) * 2 * bound - bound
        torch.testing.assert_close(p, 0.7 * p_before + 0.3 * fresh)


@pytest.mark.parametrize("method, extra", [("sink_lasso", ["--dosac-arch"]), ("directlingam", [])])
def test_ace_smoke_reaches_causal_update_and_reset(method, extra, workdir):
    """Test that a tiny ACE run updates its causal weights, soft-resets, evaluates and writes its summary."""
    name = f"ace_{method}"
    run_script("ace_continuous_action.py", *TINY, "--env-id", "Hopper-v4", "--causal-method", method,
               "--causal-sample-interval", "200", "--causal-sample-size", "150", "--reset-interval", "100",
               "--num-layers", "2", *extra, "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    assert_eval_finite(summary)
    assert summary["ace"]["resets"] == 2 and summary["ace"]["updates"] == 250
    assert len(summary["ace"]["causal_update_seconds"]) == 2
    assert sum(summary["ace"]["causal_weights"]) == pytest.approx(3.0, abs=1e-4)
    if extra:
        assert summary["args"]["hidden_dim"] == 512 and summary["args"]["batch_size"] == 256
    tags = scalar_tags(workdir, name)
    for tag in ("losses/causal_weight_0", "losses/causal_weight_2", "charts/dormant_ratio", "charts/reset_factor"):
        assert tags.get(tag, 0) >= 1, tag


def test_directlingam_without_the_extra_says_what_to_install(tmp_path):
    """Test that without lingam importable, --causal-method directlingam fails with one line naming the extra."""
    (tmp_path / "sitecustomize.py").write_text(
        "import sys\n"
        "class _Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'lingam':\n"
        "            raise ModuleNotFoundError(\"No module named 'lingam'\")\n"
        "sys.meta_path.insert(0, _Block())\n")
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=f"{tmp_path}:{ROOT}")
    proc = subprocess.run([sys.executable, str(ROOT / "ace_continuous_action.py"), "--causal-method", "directlingam"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "pip install -e '.[ace]'" in errors[0]


def test_critic_output_layer_stays_fp32_in_both_precisions():
    """Test that ACE's critic computes its output layer in fp32: without autocast all of it is fp32, and under bf16
    autocast the trunk is bf16 and the output layer is not."""
    q = ace.SoftQNetwork(env_spaces(3, gym.spaces.Box(-1, 1, (2,))), hidden_dim=32)
    x, a = torch.randn(8, 3), torch.rand(8, 2)
    with torch.no_grad():
        out = q(x, a)
        torch.testing.assert_close(out, q.fc_out(q.trunk(torch.cat([x, a], 1))), rtol=1e-6, atol=1e-6)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = q(x, a)
            h = q.trunk(torch.cat([x, a], 1))
        assert h.dtype == torch.bfloat16 and out.dtype == torch.float32
        torch.testing.assert_close(out, q.fc_out(h.float()), rtol=1e-6, atol=1e-6)
