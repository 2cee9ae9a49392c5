"""--critic-action iv: two-stage least squares with the agent's exploration draws as instruments (instruments.py)."""
import numpy as np
import pytest
import torch

import confounding
import instruments
from benchmark import iv_fit
from conftest import read_summary, run_script
from test_checkpoint import EXIT_INTERRUPTED, interrupt, numbers


def lq_rollout(confounder, steps, seed=0, lags=1):
    """benchmark/iv_fit.py's rollout on ConfoundedLQ-v0 (a = 3 tanh(-0.5 s + 0.4 d), d ~ N(0, 1) its draw): the fitted
    module and the (s, a, s', executed a + u) columns."""
    iv, rows = iv_fit.rollout(confounding.LQ_ID, confounder, steps, seed, lags)
    return iv, torch.cat(rows, 1)


@pytest.mark.parametrize("confounder", [confounding.Confounder("ar1", std=0.5, rho=0.8),
                                        confounding.Confounder("episodic", std=0.5)], ids=["ar1", "episodic"])
def test_two_stage_least_squares_recovers_the_dynamics_and_the_executed_action(confounder):
    """Test that on ConfoundedLQ-v0 (s' = s + a + u) least squares of s' on (s, a) is biased by the confounder
    (ds'/ds = 1 + c), two-stage least squares with (d_t, d_{t-1}) as instruments is not, and the executed-action
    estimate a + B^+ (s' - theta' (s, a, 1)) is a + u to within a tenth of u's spread (episodic: the intercept's
    error is about sigma / sqrt(episodes))."""
    iv, rows = lq_rollout(confounder, 20000)
    assert iv.fitted
    x = np.c_[rows[:, :2].numpy(), np.ones(len(rows))]
    ols = np.linalg.lstsq(x, rows[:, 2].numpy(), rcond=None)[0]
    assert ols[0] > 1.1  # the confounded slope
    assert iv.state_matrix[0, 0] == pytest.approx(1.0, abs=0.03)
    assert iv.action_matrix[0, 0] == pytest.approx(1.0, abs=0.03)
    estimate = iv.executed(rows[:, :1], rows[:, 1:2], rows[:, 2:3])
    u = rows[:, 3:4] - rows[:, 1:2]
    assert float((estimate - rows[:, 3:4]).pow(2).mean().sqrt()) < 0.1 * float(u.std())


def test_draws_shift_into_lags_and_clear_at_episode_ends():
    """Test that each observe shifts d_t into the lags, that a done clears that env's draws (the next episode's
    instruments start at zero), and that the moments grow by z z' with z = (d_t, d_{t-1}, 1)."""
    iv = instruments.ExecutedActionIV(obs_dim=1, act_dim=1, num_envs=2, lags=1)
    one = np.ones((2, 1))
    iv.observe(one, one, one, np.array([[1.0], [2.0]]), [False, False])
    iv.observe(one, one, one, np.array([[3.0], [4.0]]), [False, True])
    np.testing.assert_array_equal(iv.history[:, :, 0], [[3.0, 1.0], [0.0, 0.0]])
    z = np.array([[1.0, 0, 1], [2, 0, 1], [3, 1, 1], [4, 2, 1]])  # the rows of both steps
    np.testing.assert_array_equal(iv.zz, z.T @ z)
    np.testing.assert_array_equal(iv.zx, z.T @ np.ones((4, 3)))
    assert iv.count == 4


def test_draws_of_several_action_dimensions_keep_their_env_and_lag():
    """Test that with two action dimensions each env's lags hold its own draws, newest first (the shift is along
    the lags, never across envs or dimensions), and that dones given as 0 / 1 clear only the env that ended."""
    iv = instruments.ExecutedActionIV(obs_dim=1, act_dim=2, num_envs=2, lags=2)
    one = np.ones((2, 1))
    draws = [np.array([[1.0, 2.0], [3.0, 4.0]]) + 10 * t for t in range(3)]
    for d in draws:
        iv.observe(one, np.ones((2, 2)), one, d, np.zeros(2, int))
    np.testing.assert_array_equal(iv.history, np.stack(draws[::-1], 1))  # (env, lag, dimension): d_t, d_t-1, d_t-2
    iv.observe(one, np.ones((2, 2)), one, draws[0], np.array([0, 1]))
    np.testing.assert_array_equal(iv.history[1], 0.0)
    np.testing.assert_array_equal(iv.history[0], [draws[0][0], draws[2][0], draws[1][0]])


def test_fit_needs_more_rows_than_instruments():
    """Test that fit refuses (False, nothing fitted) up to as many rows as instruments, L + 1 lags of draws and the
    constant, and fits (True) from one row more."""
    iv = instruments.ExecutedActionIV(obs_dim=1, act_dim=1, num_envs=1, lags=1)
    rng = np.random.default_rng(0)
    for _ in range(iv.zz.shape[0]):  # 3 instruments: (d_t, d_t-1, 1)
        s, d = rng.normal(size=(1, 1)), rng.normal(size=(1, 1))
        iv.observe(s, d, s + d, d, [False])
        assert not iv.fit() and not iv.fitted
    iv.observe(s, d, s + d, rng.normal(size=(1, 1)), [False])
    assert iv.fit() is True and iv.fitted


def test_executed_is_nominal_before_a_fit_and_clipped_to_its_bounds_after():
    """Test that before a fit (too few rows) the estimate is the nominal action, and that bounds clip it."""
    iv = instruments.ExecutedActionIV(1, 1, 1, lags=1, low=[-0.5], high=[0.5])
    a = torch.tensor([[0.4]])
    assert not iv.fit() and torch.equal(iv.executed(a, a, a), a)
    fitted, rows = lq_rollout(confounding.Confounder("ar1", std=0.5, rho=0.8), 5000)
    iv.load_state_dict(fitted.state_dict())
    est = iv.executed(rows[:, :1], rows[:, 1:2], rows[:, 2:3])
    assert float(est.max()) == 0.5 and float(est.min()) == -0.5
    unclipped = fitted.executed(rows[:, :1], rows[:, 1:2], rows[:, 2:3])
    torch.testing.assert_close(est, unclipped.clamp(-0.5, 0.5))


def test_fit_quality_on_hopper_is_measured_against_the_executed_action():
    """Test that benchmark/iv_fit.py's figures compare the estimate and the nominal action with the executed one on
    a wrapped MuJoCo env (clipped to its box), and that the estimate carries u's sign (corr > 0 in every dim)."""
    iv, rows = iv_fit.rollout("Hopper-v4", confounding.Confounder("ar1", std=0.5, rho=0.8), 3000)
    q = iv_fit.fit_quality(iv, *rows)
    assert iv.lags == 5 and len(q["corr_u"]) == 3 and all(c > 0 for c in q["corr_u"])
    nominal_error = float((rows[1] - rows[3]).pow(2).mean().sqrt())
    assert q["rmse_nominal"] == pytest.approx(nominal_error) and 0 < q["rmse_estimate"]
    assert float(iv.executed(*rows[:3]).abs().max()) <= 1.0


def test_default_lags_meet_the_order_condition():
    """Test that the default L gives more instruments than regressors: (L + 1) m + 1 > n + m + 1."""
    for obs_dim, act_dim in [(1, 1), (11, 3), (17, 6), (27, 8), (3, 1)]:
        lags = instruments.default_lags(obs_dim, act_dim)
        assert (lags + 1) * act_dim + 1 > obs_dim + act_dim + 1
        assert instruments.ExecutedActionIV(obs_dim, act_dim, 1).lags == lags


def test_executed_bounds_follow_the_confounder():
    """Test that the estimate is clipped to the box where ConfoundedAction clips a + u, and not on ConfoundedLQ-v0
    (whose a + u is unclipped) or with clip=False."""
    import gymnasium as gym

    box = gym.spaces.Box(-1.0, 1.0, (2,))
    low, high = confounding.executed_bounds("Hopper-v4", confounding.Confounder("ar1", std=0.5, rho=0.8), box)
    assert low.tolist() == [-1.0, -1.0] and high.tolist() == [1.0, 1.0]
    assert confounding.executed_bounds(confounding.LQ_ID, confounding.Confounder("ar1", std=0.5), box) == (None, None)
    unclipped = confounding.Confounder("iid", std=0.5, clip=False)
    assert confounding.executed_bounds("Hopper-v4", unclipped, box) == (None, None)
    # no confounder: a + u is a, in the box, clipped or not
    low, _ = confounding.executed_bounds("Hopper-v4", confounding.Confounder("none", clip=False), box)
    assert low.tolist() == [-1.0, -1.0]


IV_FLAGS = ["--env-id", "ConfoundedLQ-v0", "--confounder", "ar1", "--confounder-rho", "0.8", "--critic-action", "iv",
            "--total-timesteps", "3000", "--learning-starts", "2000", "--batch-size", "32", "--hidden-dim", "32",
            "--eval-frequency", "1000", "--eval-episodes", "2", "--iv-frequency", "400"]


@pytest.mark.parametrize("script", ["sac_continuous_action.py", "dosac_continuous_action.py"])
def test_scripts_train_the_critics_on_the_iv_estimate(script, tmp_path):
    """Test that --critic-action iv runs to the end on ConfoundedLQ-v0 and its summary holds the fitted dynamics,
    unconfounded (ds'/ds and ds'/da near 1, where least squares on these data gives 1 + c > 1.1)."""
    run_script(script, *IV_FLAGS, "--run-name", "iv", cwd=tmp_path)
    summary = read_summary(tmp_path, "iv")
    assert summary["iv"]["lags"] == 2 and summary["iv"]["rows"] == 3000
    assert summary["iv"]["state_matrix"][0][0] == pytest.approx(1.0, abs=0.08)
    assert summary["iv"]["action_matrix"][0][0] == pytest.approx(1.0, abs=0.08)
    assert summary["lq"]["k_critic"] is not None


def test_iv_run_resumes_to_the_same_numbers(tmp_path):
    """Test that a SIGTERM'd --critic-action iv run resumes (moments, draws and fit in the checkpoint) to the numbers
    of an uninterrupted one."""
    flags = [*IV_FLAGS, "--checkpoint-frequency", "500"]
    run_script("sac_continuous_action.py", *flags, "--run-name", "straight", cwd=tmp_path)
    rc, err = interrupt("sac_continuous_action.py", flags, "run", tmp_path)
    assert rc == EXIT_INTERRUPTED, err
    run_script("sac_continuous_action.py", *flags, "--run-name", "run", cwd=tmp_path)
    resumed, straight = read_summary(tmp_path, "run"), read_summary(tmp_path, "straight")
    assert numbers(resumed) == numbers(straight) and resumed["iv"] == straight["iv"]
