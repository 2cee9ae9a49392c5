"""Every training script as a user runs it: smoke runs that reach every code path, reproducibility, bad input."""
import math

import pytest
import torch

from conftest import TINY_FLAGS, assert_eval_finite, read_summary, run_script, scalar_tags

# script -> TensorBoard tags only that script writes (beyond the shared ones checked for all)
SAC_TAGS = ["losses/qf1_loss", "losses/qf2_loss", "losses/actor_loss", "losses/alpha", "losses/alpha_loss",
            "losses/qf1_values"]
PPO_TAGS = ["charts/learning_rate", "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl",
            "losses/old_approx_kl", "losses/clipfrac", "losses/explained_variance"]
SCRIPTS = {
    "sac_continuous_action.py": SAC_TAGS,
    "dosac_continuous_action.py": SAC_TAGS + ["losses/reconstructor_nll", "losses/causal_entropy"],
    "ace_continuous_action.py": SAC_TAGS + ["losses/causal_weight_0", "charts/dormant_ratio"],
    "td3_continuous_action.py": ["losses/qf1_loss", "losses/qf2_loss", "losses/qf1_values", "losses/actor_loss"],
    "ddpg_continuous_action.py": ["losses/qf1_loss", "losses/qf1_values", "losses/actor_loss"],
    "ppo_continuous_action.py": PPO_TAGS,
    "rpo_continuous_action.py": PPO_TAGS,
}
SHARED_TAGS = ["charts/episodic_return", "charts/episodic_length", "charts/SPS",
               "eval/episodic_return_clean", "eval/episodic_return_confounded"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_smoke_reaches_every_path(script, workdir):
    """Test that a tiny run updates, logs, evaluates periodically and at the end, sweeps, saves, and writes finite numbers."""
    name = f"smoke_{script}"
    proc = run_script(script, *TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "ar1",
                      "--no-confounder-clip", "--save-model", "--eval-episodes", "2", "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    assert_eval_finite(summary)
    assert all(len(summary["eval"][k]["returns"]) == 2 for k in ("clean", "confounded"))
    assert summary["global_step"] in (500, 512)  # off-policy / on-policy (whole rollouts of 128)
    steps = [p["step"] for p in summary["eval"]["periodic"]]
    assert len(steps) == 2 and steps[-1] == summary["global_step"]
    assert summary["train"]["episodes"] == 2 and all(math.isfinite(r) for r in summary["train"]["last_returns"])
    assert summary["eval"]["confounder"]["kind"] == "ar1"
    assert summary["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")  # where the networks were
    assert (workdir / summary["model_path"]).is_file() and (workdir / summary["model_path"]).stat().st_size > 1000
    tags = scalar_tags(workdir, name)
    for tag in SHARED_TAGS + SCRIPTS[script]:
        assert tags.get(tag, 0) >= 1, f"{tag} not logged; got {sorted(tags)}"
    assert tags["eval/episodic_return_clean"] == 2
    assert "summary:" in proc.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_mujoco_vector_envs(script, workdir):
    """Test a MuJoCo run with two envs, an episodic confounder and episodes that terminate early."""
    name = f"hopper_{script}"
    run_script(script, *TINY_FLAGS[script], "--env-id", "Hopper-v4", "--num-envs", "2", "--confounder", "episodic",
               "--confounder-std", "0.3", "--eval-confounder", "iid", "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    assert_eval_finite(summary)
    assert summary["train"]["episodes"] > 2  # Hopper falls quickly under random actions
    assert summary["eval"]["confounder"] == summary["eval"]["confounder"] | {"kind": "iid", "std": 0.3}


@pytest.mark.parametrize("script", SCRIPTS)
def test_same_seed_same_numbers(script, workdir):
    """Test that the same seed and flags give identical summary numbers on CPU, and another seed does not; and that
    evaluating on the way (--eval-frequency) changes nothing the run learns: an evaluation draws from no training
    stream."""
    flags = [*TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "none", "--eval-confounder-std", "0.5"]
    runs = (("rep_a", 3, "0"), ("rep_b", 3, "200")) + ((("rep_c", 4, "0"),) if script == "sac_continuous_action.py"
                                                        else ())
    for name, seed, every in runs:
        run_script(script, *flags, "--seed", seed, "--eval-frequency", every, "--run-name", f"{name}_{script}",
                   cwd=workdir)
    a, b = (read_summary(workdir, f"{n}_{script}") for n in ("rep_a", "rep_b"))
    for key in ("clean", "confounded", "sweep"):
        assert a["eval"][key] == b["eval"][key]
    assert a["train"] == b["train"]
    assert not a["eval"]["periodic"] and len(b["eval"]["periodic"]) >= 2  # evaluations before the updates and between
    if script == "sac_continuous_action.py":  # the seed matters (one script suffices: the seeding code is shared)
        assert a["eval"]["clean"]["returns"] != read_summary(workdir, f"rep_c_{script}")["eval"]["clean"]["returns"]
    assert a["eval"]["confounder"]["kind"] == "iid" and a["eval"]["confounder"]["std"] == 0.5


@pytest.mark.parametrize("script", ["sac_continuous_action.py", "dosac_continuous_action.py", "ppo_continuous_action.py"])
def test_confounder_family_flags_and_sweeps(script, workdir):
    """Test that ma (shared, averaged) training, a replace evaluation and the horizon and prob sweeps run end to end."""
    name = f"family_{script}"
    run_script(script, *TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "ma", "--confounder-horizon", "2",
               "--confounder-ma-average", "--confounder-shared", "--eval-confounder", "replace",
               "--eval-confounder-prob", "0.2", "--eval-confounder-horizons", "0", "3", "--eval-confounder-probs",
               "0.1", "0.5", "--eval-frequency", "0", "--run-name", name, cwd=workdir)
    ev = read_summary(workdir, name)["eval"]
    assert ev["train_confounder"]["kind"] == "ma" and ev["train_confounder"]["shared"]
    assert ev["train_confounder"]["marginal_std"] == pytest.approx(1 / 3**0.5)
    assert ev["confounder"]["kind"] == "replace" and ev["confounder"]["prob"] == 0.2
    assert [p["confounder_horizon"] for p in ev["sweep_horizon"]] == [0, 3]
    assert [p["confounder_prob"] for p in ev["sweep_prob"]] == [0.1, 0.5]
    assert all(math.isfinite(p["mean"]) for p in ev["sweep_horizon"] + ev["sweep_prob"] + ev["sweep"])


BAD_INPUT = [
    (["--env-id", "NoSuchEnv-v9"], "is not a gymnasium environment that gym.make can build"),
    (["--env-id", "CartPole-v1"], "Discrete action space"),
    (["--confounder-std", "-1"], "std must be a finite number >= 0"),
    (["--confounder", "ar1", "--confounder-rho", "1.5"], r"|rho| < 1"),
    (["--confounder", "laplace"], "kind must be one of"),
    (["--total-timesteps", "1000", "--learning-starts", "1000"], "must be smaller than --total-timesteps"),
    (["--eval-confounder-stds", "0.5", "-0.2"], "--eval-confounder-stds must be finite and >= 0"),
    (["--env-id", "ConfoundedLQ-v0", "--confounder", "ma"], "carries its own zero-mean AR(1) confounder"),
    (["--confounder", "ma", "--confounder-horizon", "-1"], "horizon H must be >= 0"),
    (["--confounder", "replace", "--confounder-prob", "1.5"], "prob (alpha) must lie in [0, 1]"),
    (["--eval-confounder-probs", "0.5", "2"], "--eval-confounder-probs must lie in [0, 1]"),
    (["--history", "-1"], "--history must be >= 0"),
]
DOSAC_BAD_INPUT = [
    (["--z-source", "prior"], "--z-source must be one of recon_self, recon_shuffled, buffer"),
    (["--n-pseudo-past", "-1"], "--n-pseudo-past must be >= 0"),
    (["--backdoor-action", "clipped"], "--backdoor-action must be one of nominal, executed"),
    (["--critic-action", "oracle"], "--critic-action must be one of nominal, executed, iv"),
    (["--critic-action", "iv", "--iv-lags", "-1"], "--iv-lags must be >= 0 and --iv-frequency >= 1"),
]


ON_POLICY_BAD_INPUT = [
    (["--num-steps", "100", "--num-minibatches", "32"], "--num-minibatches (32) must divide"),
    (["--total-timesteps", "100", "--num-steps", "128"], "must be at least one rollout"),
]
ON_POLICY = ("ppo_continuous_action.py", "rpo_continuous_action.py")
# the whole table on one off-policy and one on-policy script (check_args is shared), two cases on the others
FULL = ("sac_continuous_action.py", "ppo_continuous_action.py")
CASES = [(script, *case) for script in SCRIPTS for case in (BAD_INPUT if script in FULL else BAD_INPUT[1:3])
         if not (script in ON_POLICY and "--learning-starts" in case[0])]
CASES += [("dosac_continuous_action.py", *case) for case in DOSAC_BAD_INPUT]
CASES += [(script, *case) for script in ON_POLICY for case in ON_POLICY_BAD_INPUT]
CASES += [("rpo_continuous_action.py", ["--rpo-alpha", "-0.1"], "--rpo-alpha must be >= 0.0")]
CASES += [("ace_continuous_action.py", ["--causal-method", "pc"], "--causal-method must be one of directlingam, sink_lasso")]
CASES += [(script, ["--critic-action", "iv"], "--critic-action iv is implemented in sac_continuous_action.py")
          for script in ("td3_continuous_action.py", "ddpg_continuous_action.py", "ace_continuous_action.py")]
PRECISION = ("sac_continuous_action.py", "dosac_continuous_action.py", "td3_continuous_action.py",
             "ddpg_continuous_action.py", "ace_continuous_action.py")
CASES += [(script, ["--precision", "fp16"], "--precision must be one of fp32, bf16, auto") for script in PRECISION]
CASES += [(script, ["--model-loss", "-1"], "--model-loss must be >= 0")
          for script in ("sac_continuous_action.py", "dosac_continuous_action.py")]
CASES += [("sac_continuous_action.py", flags, "--bootstrap-noise needs --critic-action executed and --confounder iid, ar1")
          for flags in (["--bootstrap-noise"], ["--bootstrap-noise", "--critic-action", "executed", "--confounder", "ma"],
                        ["--bootstrap-noise", "--critic-action", "executed", "--env-id", "ConfoundedLQ-v0",
                         "--total-timesteps", "300", "--learning-starts", "100"])]  # a budget: were it accepted, it ends
CASES += [("sac_continuous_action.py", ["--bootstrap-marginal", "--critic-action", "executed", "--total-timesteps", "300",
                                        "--learning-starts", "100"], "--bootstrap-marginal needs --bootstrap-noise")]
CASES += [(script, ["--history", "1", "--history-pad", "mirror"], "--history-pad must be one of zero, reset")
          for script in ("sac_continuous_action.py", "ppo_continuous_action.py")]
CASES += [("sac_continuous_action.py", ["--history-gru", "8"], "--history-gru needs --history H >= 1"),
          ("sac_continuous_action.py", ["--history", "2", "--history-gru", "-1"], "--history-gru must be >= 0")]


@pytest.mark.parametrize("script, flags, message", CASES, ids=[f"{c[0][:5]}-{c[2][:30]}" for c in CASES])
def test_bad_input_one_line_no_traceback(script, flags, message, tmp_path):
    """Test that bad input exits with status 2 and one clear line on stderr, no traceback, before writing anything."""
    proc = run_script(script, "--env-id", "Pendulum-v1", *flags, cwd=tmp_path, check=False)
    assert proc.returncode == 2
    assert list(tmp_path.iterdir()) == []  # no runs/ folder, no events file, no checkpoint
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_shared_flags_reach_the_summary(workdir):
    """Test that the confounder mean, every --eval-confounder-* override, --torch-threads and --compile act: the
    summary records the confounders built from them and the torch threads the run used (one by default), and the
    compiled run times its compilation. --torch-threads 2 gets a run of its own, 50 updates long: two threads beside
    the other test worker make every op, and the compilation most of all, several times slower."""
    name = "flags_sac"
    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Pendulum-v1",
               "--confounder", "iid", "--confounder-mean", "0.3", "--confounder-std", "0.2", "--eval-confounder", "ar1",
               "--eval-confounder-mean", "-0.2", "--eval-confounder-std", "0.4", "--eval-confounder-rho", "0.5",
               "--eval-confounder-horizons", "1", "--compile", "--run-name", name, cwd=workdir)
    summary = read_summary(workdir, name)
    train, ev = summary["eval"]["train_confounder"], summary["eval"]["confounder"]
    assert (train["kind"], train["mean"], train["std"]) == ("iid", 0.3, 0.2)
    assert (ev["kind"], ev["mean"], ev["std"], ev["rho"]) == ("ar1", -0.2, 0.4, 0.5)
    assert summary["eval"]["sweep_horizon"][0]["confounder_horizon"] == 1
    assert summary["compile_seconds"] > 0 and summary["versions"]["torch_threads"] == 1
    # SAC's default --precision auto: the summary records what it ran, bf16 where this CPU has bf16 matrix units
    on_units = (torch.cuda.get_device_capability()[0] >= 8 if torch.cuda.is_available()
                else torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert summary["args"]["precision"] == ("bf16" if on_units else "fp32")
    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Pendulum-v1",
               "--total-timesteps", "300", "--eval-frequency", "0", "--eval-episodes", "1", "--eval-confounder-stds",
               "--torch-threads", "2", "--run-name", "threads_sac", cwd=workdir)
    summary = read_summary(workdir, "threads_sac")
    assert summary["args"]["torch_threads"] == 2 and summary["versions"]["torch_threads"] == 2


def test_eval_confounder_horizon_override(workdir):
    """Test that --eval-confounder-horizon sets the ma horizon of the confounded evaluation (DoSAC, PPO share it),
    and that DoSAC's --compile runs (and times its compilation)."""
    for script in ("dosac_continuous_action.py", "ppo_continuous_action.py"):
        name = f"horizon_{script}"
        run_script(script, *TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "ma",
                   "--confounder-horizon", "1", "--eval-confounder-horizon", "4", "--eval-frequency", "0",
                   *(["--compile"] if script.startswith("dosac") else []), "--run-name", name, cwd=workdir)
        summary = read_summary(workdir, name)
        ev = summary["eval"]
        assert ev["train_confounder"]["horizon"] == 1 and ev["confounder"]["horizon"] == 4
        assert ev["confounder"]["marginal_std"] == pytest.approx(5**0.5)
        if script.startswith("dosac"):
            assert summary["compile_seconds"] > 0


def test_late_failure_keeps_weights_and_summary(toy_envs, tmp_path):
    """Test that when the final evaluation fails, the weights are already saved and summary.json is written all the
    same (with the training figures), and the run exits non-zero."""
    proc = run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id",
                      "toy_envs:FailsInEvaluation-v0", "--confounder", "none", "--eval-frequency", "0",
                      "--save-model", "--run-name", "late", cwd=tmp_path, path=[toy_envs], check=False)
    assert proc.returncode != 0 and "evaluation episodes are refused" in proc.stderr
    summary = read_summary(tmp_path, "late")
    assert "eval" not in summary and summary["train"]["episodes"] > 0 and summary["global_step"] == 500
    assert (tmp_path / summary["model_path"]).is_file()
    assert not (tmp_path / "runs/late/checkpoint.pt").exists()


@pytest.mark.parametrize("script", PRECISION)
def test_bf16_runs_and_the_summary_says_so(script, workdir):
    """Test that --precision bf16 trains every script that has it to the end, and that the summary records the
    precision and what bf16 runs on here (the CPU's AMX / AVX-512 BF16 flags as /proc/cpuinfo lists them)."""
    run_script(script, "--env-id", "Pendulum-v1", *TINY_FLAGS[script], "--eval-confounder-stds", "--precision", "bf16",
               "--run-name", "bf16", cwd=workdir)
    summary = read_summary(workdir, "bf16")
    assert summary["args"]["precision"] == "bf16" and math.isfinite(summary["eval"]["clean"]["mean"])
    units = summary["versions"]["bf16_matrix_units"]
    try:
        flags = open("/proc/cpuinfo").read().split()
    except OSError:
        flags = []
    assert units["cpu_amx_bf16"] == ("amx_bf16" in flags) and units["cpu_avx512_bf16"] == ("avx512_bf16" in flags)


def test_a_forked_run_is_a_fresh_interpreters_run(workdir, tmp_path, monkeypatch):
    """Test the harness (tests/forkrun.py): a script forked from the preloaded server gives the same numbers, exit
    status and error line as in a fresh interpreter, for a run and for bad input."""
    flags = [*TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Pendulum-v1", "--eval-frequency", "0"]
    results = {}
    for mode in ("0", "1"):
        monkeypatch.setenv("DOSAC_TEST_SUBPROCESS", mode)
        run_script("sac_continuous_action.py", *flags, "--run-name", f"mode_{mode}", cwd=workdir)
        bad = run_script("sac_continuous_action.py", "--env-id", "Pendulum-v1", "--confounder-std", "-1", cwd=tmp_path,
                         check=False)
        summary = read_summary(workdir, f"mode_{mode}")
        results[mode] = summary["train"], summary["eval"]["clean"], summary["eval"]["sweep"], bad.returncode, bad.stderr
    assert results["0"] == results["1"]
    assert results["0"][3] == 2 and results["0"][4].startswith("error: --confounder: confounder std must be")


def test_a_forked_run_exits_as_an_interpreter_does(tmp_path, monkeypatch):
    """Test that a forked run ends as `python script` ends: its non-daemon threads are joined (their work is done
    before the exit), and the idle workers of a concurrent.futures pool that a module keeps alive are told to end
    first, as the interpreter's threading shutdown does (a --compile run hung at its exit here, two pool workers idle
    on one queue: most likely the pool torch 2.13 keeps in torch.utils._functools)."""
    script = tmp_path / "pooled.py"
    script.write_text("import sys, threading, time\nfrom concurrent.futures import ThreadPoolExecutor\n"
                      "sys.pool = ThreadPoolExecutor(2)\nprint(sys.pool.submit(sum, [1, 2]).result())\n"
                      "threading.Thread(target=lambda: (time.sleep(0.5), open('joined', 'w').close())).start()\n")
    for mode in ("0", "1"):
        monkeypatch.setenv("DOSAC_TEST_SUBPROCESS", mode)
        proc = run_script(str(script), cwd=tmp_path, timeout=60)
        assert proc.stdout == "3\n" and (tmp_path / "joined").is_file(), (mode, proc.stderr)
        (tmp_path / "joined").unlink()
