"""The shared run module: one definition of the flags every script takes, and the progress bar."""
import dataclasses
import fcntl
import importlib
import math
import os
import pty
import struct
import subprocess
import sys
import termios
import threading

import pytest

import experiment
from conftest import ROOT, TINY_FLAGS, run_script

SCRIPTS = ["sac", "dosac", "td3", "ddpg", "ppo", "rpo", "ace"]


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_takes_the_shared_flags_with_the_same_defaults(name, tmp_path, monkeypatch):
    """Test that each script's Args inherits RunArgs without overriding a shared default, and that its --help lists
    every shared flag (tyro keeps inherited fields as flat --flags)."""
    args_cls = importlib.import_module(f"{name}_continuous_action").Args
    assert issubclass(args_cls, experiment.RunArgs)
    ours = {f.name: f for f in dataclasses.fields(args_cls)}
    for f in dataclasses.fields(experiment.RunArgs):
        assert ours[f.name].default == f.default and ours[f.name].type == f.type, f.name
    monkeypatch.setenv("COLUMNS", "200")  # tyro wraps --help to the terminal's width
    proc = run_script(f"{name}_continuous_action.py", "--help", cwd=tmp_path)
    assert proc.returncode == 0
    for f in dataclasses.fields(experiment.RunArgs):
        assert f"--{f.name.replace('_', '-')}" in proc.stdout, f.name


def test_confounder_from_args_trains_on_the_training_flags_and_evaluates_on_the_eval_ones():
    """Test that by default the confounder is the training one, whatever the --eval-confounder-* flags say; that the
    evaluation one takes each eval flag given and the training value of the rest; and that clean training is
    evaluated under the paper's iid noise unless an evaluation kind is given."""
    args = dataclasses.replace(experiment.RunArgs(), confounder="ar1", confounder_std=0.4, confounder_rho=0.7,
                               eval_confounder="episodic", eval_confounder_std=0.9)
    assert experiment.confounder_from_args(args) == experiment.Confounder("ar1", std=0.4, rho=0.7)
    assert experiment.confounder_from_args(args, evaluation=True) == experiment.Confounder("episodic", std=0.9,
                                                                                            rho=0.7)
    clean = dataclasses.replace(experiment.RunArgs(), confounder="none", confounder_std=0.4)
    assert experiment.confounder_from_args(clean, evaluation=True) == experiment.Confounder("iid", std=0.4, rho=0.8)
    # every training field off its default reaches both, in its own place; a memory kind is evaluated as trained
    every = dataclasses.replace(experiment.RunArgs(), confounder="ma", confounder_mean=0.1, confounder_std=0.3,
                                confounder_rho=0.6, confounder_clip=False, confounder_horizon=7,
                                confounder_ma_average=True, confounder_shared=True, confounder_prob=0.25,
                                confounder_ctrl_cost="nominal")
    trained = experiment.Confounder("ma", 0.1, 0.3, 0.6, clip=False, horizon=7, ma_average=True, shared=True,
                                    prob=0.25, ctrl_cost="nominal")
    assert experiment.confounder_from_args(every) == trained
    # but the evaluation scores the env's own reward, its control cost on the executed action
    assert experiment.confounder_from_args(every, evaluation=True) == dataclasses.replace(trained, ctrl_cost="executed")


def test_progress_time_left_follows_the_recent_speed(monkeypatch):
    """Test that the time left comes from a smoothed rate of the recent steps: after 100 fast steps (100/s) and 100
    slow ones (10/s), 800 steps are about 80 s away, not the 44 s the average since the start would say, and one fast
    step more does not make it 8 s; that the bar shows the steps, the rate and the last return; nan without a rate."""
    import tqdm

    # tqdm's default write lock holds a multiprocessing lock that forked processes share: one killed while writing
    # (a mutation test's worker at its time limit) would leave it held for every later fork; a lock of this one's own
    monkeypatch.setattr(tqdm.tqdm, "_lock", threading.RLock(), raising=False)
    progress = experiment.Progress(1000, enabled=True, interval=0)
    clock = [0.0]
    progress.bar._time = lambda: clock[0]
    progress.bar.fp = open(os.devnull, "w")
    progress.update(0)
    for step, dt in [(i, 0.01) for i in range(1, 101)] + [(i, 0.1) for i in range(101, 201)]:
        clock[0] += dt
        progress.update(step, last_return=-1.0)
    assert 70 < progress.seconds_left() < 90, progress.seconds_left()
    clock[0] += 0.01
    progress.update(201, last_return=-2.5)  # one fast step moves the smoothed rate a little, not to 100/s
    assert 60 < progress.seconds_left() < 90, progress.seconds_left()
    shown = str(progress.bar)  # what the terminal shows now
    assert "201/1000" in shown and "step/s" in shown and "return -2.5" in shown, shown
    progress.close()
    assert math.isnan(experiment.Progress(10, enabled=True, interval=0).seconds_left())  # no rate yet
    assert math.isnan(experiment.Progress(10, enabled=False).seconds_left())


def run_on_a_terminal(*flags):
    """Runs a tiny SAC (one evaluation episode each, no sweep: the bar is training's) with stderr on a
    pseudo-terminal; returns what the terminal received."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a terminal's size: 24 x 120
    chunks = []

    def read():
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, str(ROOT / "sac_continuous_action.py"), *TINY_FLAGS["sac_continuous_action.py"],
                           "--env-id", "Pendulum-v1", "--eval-frequency", "0", "--eval-episodes", "1",
                           "--eval-confounder-stds", "--run-name", "tty", *flags],
                          stderr=slave, stdout=subprocess.DEVNULL, env=env, timeout=300, cwd=os.environ.get("TMPDIR", "/tmp"))
    os.close(slave)
    reader.join(timeout=10)
    os.close(master)
    assert proc.returncode == 0
    return b"".join(chunks).decode(errors="replace")


def test_progress_bar_on_a_terminal_and_off_with_no_progress(tmp_path, monkeypatch):
    """Test that on a terminal the run shows tqdm's bar (steps of the total, steps/s), and --no-progress hides it."""
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    shown = run_on_a_terminal("--no-resume")
    assert "/500" in shown and "step/s" in shown, shown[-500:]
    assert "step/s" not in run_on_a_terminal("--no-resume", "--no-progress")


def headless_env(tmp_path):
    """The environment of a headless machine: no display, no MUJOCO_GL of the user's, nothing else in the way."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL",
                                                            "PYOPENGL_PLATFORM")}
    return env | {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "WANDB_MODE": "offline", "HOME": str(tmp_path)}


def run_headless(tmp_path, *flags, env_id="InvertedPendulum-v4"):
    """A tiny SAC run in a fresh interpreter on a headless machine, with one evaluation episode each, clean and
    confounded, and no sweep: the tests that use it are about the machine, not the evaluation."""
    return subprocess.run([sys.executable, str(ROOT / "sac_continuous_action.py"), *TINY_FLAGS["sac_continuous_action.py"],
                           "--env-id", env_id, "--eval-frequency", "0", "--eval-episodes", "1", "--eval-confounder-stds",
                           "--run-name", "h", *flags],
                          cwd=tmp_path, env=headless_env(tmp_path), capture_output=True, text=True, timeout=600)


def egl_renders():
    probe = ("import os; os.environ['MUJOCO_GL'] = 'egl'; import gymnasium as gym; "
             "e = gym.make('InvertedPendulum-v4', render_mode='rgb_array'); e.reset(seed=0); print(e.render().shape)")
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120).returncode == 0


def test_capture_video_on_a_headless_machine(tmp_path):
    """Test that --capture-video with no display and no MUJOCO_GL renders (EGL is picked before MuJoCo loads) and
    writes videos/{run_name}/rl-video-episode-*.mp4, and that the v4 model leaves no MUJOCO_LOG.TXT behind."""
    if not egl_renders():
        pytest.skip("no EGL here: MuJoCo cannot render headless on this machine")
    proc = run_headless(tmp_path, "--capture-video")
    assert proc.returncode == 0, proc.stderr[-2000:]
    videos = list((tmp_path / "videos" / "h").glob("rl-video-episode-*.mp4"))
    assert videos and all(v.stat().st_size > 1000 for v in videos)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_capture_video_without_moviepy_is_one_line(tmp_path):
    """Test that --capture-video without the video extra stops before training with one line naming the extra."""
    (tmp_path / "moviepy.py").write_text("raise ImportError('moviepy is hidden by this test')\n")
    env = headless_env(tmp_path) | {"PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    proc = subprocess.run([sys.executable, str(ROOT / "sac_continuous_action.py"), "--env-id", "Pendulum-v1",
                           "--capture-video"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == 'error: --capture-video needs moviepy: pip install -e ".[video]"'
    assert not (tmp_path / "runs").exists()


def test_no_mujoco_log_file_in_the_working_folder(tmp_path):
    """Test that a run on a v4 model whose XML mujoco 4 warns about (HalfCheetah's settotalmass) writes no
    MUJOCO_LOG.TXT into the working folder."""
    proc = run_headless(tmp_path, "--total-timesteps", "300", "--learning-starts", "200", env_id="HalfCheetah-v4")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_track_offline_writes_a_wandb_run(tmp_path):
    """Test that --track with WANDB_MODE=offline trains and leaves an offline run under wandb/."""
    proc = run_headless(tmp_path, "--track", "--wandb-project-name", "test", env_id="Pendulum-v1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and any(runs[0].rglob("*.wandb"))


def test_auto_precision_follows_the_devices_bf16_units(monkeypatch):
    """Test that --precision auto becomes bf16 where the run's device has bf16 matrix units and fp32 where it has not
    (a CPU run: torch's oneDNN bf16 test, also --no-cuda beside a GPU; a CUDA run: compute capability 8.0 or more),
    that fp32 and bf16 stay as given, and that auto is SAC's default and no other script's."""
    import torch

    monkeypatch.setenv("MUJOCO_GL", "egl")  # check_args picks a GL backend: keep this process's as it was
    sac = importlib.import_module("sac_continuous_action")
    assert sac.Args().precision == "auto"
    for script in ("dosac", "td3", "ddpg", "ace"):
        assert importlib.import_module(f"{script}_continuous_action").Args().precision == "fp32", script
    #     CPU has them, GPU present, its major capability, --cuda, what auto becomes
    for cpu_fast, gpu, major, cuda, expected in ((False, False, 8, True, "fp32"), (True, False, 7, True, "bf16"),
                                                 (False, True, 8, True, "bf16"), (True, True, 7, True, "fp32"),
                                                 (False, True, 8, False, "fp32"), (True, True, 7, False, "bf16")):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda f=cpu_fast: f)
        monkeypatch.setattr(torch.cuda, "is_available", lambda g=gpu: g)
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None, m=major: (m, 0))
        for given in ("auto", "fp32", "bf16"):
            args = sac.Args(env_id="Pendulum-v1", cuda=cuda, precision=given)
            experiment.check_args(args)
            assert args.precision == (expected if given == "auto" else given), (cpu_fast, gpu, major, cuda, given)


# experiment.check_args's refusals beyond test_scripts.BAD_INPUT's (each: flags, the start of the message)
SHARED_REFUSALS = [
    (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
    (["--eval-frequency", "-1"], "--eval-frequency must be >= 0 (0 turns periodic evaluation off), got -1"),
    (["--eval-confounder-stds", "inf"], "--eval-confounder-stds must be finite and >= 0, got [inf]"),
    (["--eval-confounder-horizons", "-1"], "--eval-confounder-horizons must be >= 0, got [-1]"),
    (["--env-id", "ConfoundedLQ-v0", "--eval-confounder-probs", "0.5"], "ConfoundedLQ-v0 carries its own AR(1)"),
    (["--precision", "fp16"], "--precision must be one of fp32, bf16, auto, got 'fp16'"),
    (["--critic-action", "oracle"], "--critic-action must be one of nominal, executed, iv, got 'oracle'"),
    (["--iv-frequency", "0"], "--iv-lags must be >= 0 and --iv-frequency >= 1, got 0, 0"),
    (["--iv-lags", "-1"], "--iv-lags must be >= 0 and --iv-frequency >= 1, got -1, "),
    (["--env-id", "NoSuchEnv-v9"], "--env-id 'NoSuchEnv-v9' is not a gymnasium environment that gym.make can build "
                                   "(NameNotFound: "),
    (["--confounder", "ar1", "--confounder-rho", "1.5"], "--confounder: "),
    (["--eval-confounder", "ar1", "--eval-confounder-rho", "1.5"], "--eval-confounder: "),
    (["--confounder-ctrl-cost", "nominal"], "--confounder: ctrl_cost 'nominal' needs an env with a control_cost"),
    (["--confounder-ctrl-cost", "both"], "--confounder: confounder ctrl_cost must be one of executed, nominal, mean, expected"),
    (["--capture-video"], '--capture-video needs moviepy: pip install -e ".[video]"'),
]
# values at the edges of what check_args allows, each accepted
SHARED_EDGES = [["--eval-frequency", "0", "--eval-confounder-stds", "0", "--eval-confounder-horizons", "0",
                 "--eval-confounder-probs", "0", "1"], ["--critic-action", "executed"],
                ["--critic-action", "iv", "--iv-lags", "0", "--iv-frequency", "1"]]


def test_check_args_refuses_in_the_test_process(monkeypatch, capsys):
    """Test ``experiment.check_args`` itself, in this process (where mutation testing sees it; test_scripts runs
    the refusals through the scripts): each refusal exits with status 2 and one line on stderr (its start as
    written, for the refusals of SHARED_REFUSALS), the values at each limit pass, TD3's Args (no IV) refuse
    --critic-action iv, and the Args of a script without --precision or --critic-action (PPO) pass as they are."""
    import tyro

    from test_scripts import BAD_INPUT

    monkeypatch.setenv("MUJOCO_GL", "egl")  # check_args picks a GL backend: keep this process's as it was
    sac, td3, ppo = (importlib.import_module(f"{name}_continuous_action") for name in ("sac", "td3", "ppo"))
    monkeypatch.setitem(sys.modules, "moviepy", None)  # an import of moviepy now raises ImportError
    cases = [(sac, flags, message, False) for flags, message in BAD_INPUT]
    cases += [(sac, flags, message, True) for flags, message in SHARED_REFUSALS]
    cases += [(td3, ["--critic-action", "iv"], "--critic-action iv is implemented in sac_continuous_action.py", True)]
    for module, flags, message, at_start in cases:
        args = tyro.cli(module.Args, args=["--env-id", "Pendulum-v1", *flags])
        with pytest.raises(SystemExit) as exit_info:
            experiment.check_args(args)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1, (flags, err)
        assert err.startswith("error: " + (message if at_start else "")) and message in err, (flags, err)
    for flags in SHARED_EDGES:
        experiment.check_args(tyro.cli(sac.Args, args=["--env-id", "Pendulum-v1", *flags]))
        assert capsys.readouterr().err == "", flags
    args = ppo.Args(env_id="Pendulum-v1")
    experiment.check_args(args)
    assert not hasattr(args, "precision") and capsys.readouterr().err == ""


def test_prepare_rendering_picks_egl_only_without_a_display_or_a_choice(monkeypatch, capsys):
    """Test that ``prepare_rendering`` sets MUJOCO_GL=egl where there is no X or Wayland display and the user chose no
    backend, leaves MUJOCO_GL alone otherwise, and hands MuJoCo's warnings to one stderr line each."""
    import mujoco

    args = experiment.RunArgs()
    for display, wayland, chosen, expected in ((None, None, None, "egl"), (":0", None, None, None),
                                               (None, "wayland-0", None, None), (None, None, "osmesa", "osmesa")):
        for name, value in (("DISPLAY", display), ("WAYLAND_DISPLAY", wayland), ("MUJOCO_GL", chosen)):
            if value is None:
                monkeypatch.delenv(name, raising=False)
            else:
                monkeypatch.setenv(name, value)
        experiment.prepare_rendering(args)
        assert os.environ.get("MUJOCO_GL") == expected, (display, wayland, chosen)
    mujoco.get_mju_user_warning()("a test warning")
    captured = capsys.readouterr()
    assert captured.err == "MuJoCo warning: a test warning\n" and captured.out == ""


def test_bf16_on_a_cpu_without_bf16_matmuls_warns(monkeypatch, capsys):
    """Test that --precision bf16 warns, one line on stderr and the run goes on, where torch has no fast bf16 matmul
    on the CPU (as on the AMD EPYC of docs/speed.md), also for --cuda without a GPU and --no-cuda beside one; and
    says nothing for fp32, on a CPU with one, or on a CUDA run."""
    import torch

    monkeypatch.setenv("MUJOCO_GL", "egl")  # check_args picks a GL backend: keep this process's as it was
    args = importlib.import_module("sac_continuous_action").Args(env_id="Pendulum-v1", precision="bf16", cuda=False)
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    experiment.check_args(args)
    err = capsys.readouterr().err
    assert err.startswith("warning: --precision bf16 on a CPU without bf16 matmul support") and err.count("\n") == 1
    assert experiment.slow_bf16_warning(dataclasses.replace(args, cuda=True)) == err.strip()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # --no-cuda beside a GPU runs on the CPU
    assert experiment.slow_bf16_warning(args) == err.strip()
    for changes, supported, gpu in ((dict(precision="fp32"), False, False), ({}, True, False),
                                    (dict(cuda=True), False, True)):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda supported=supported: supported)
        monkeypatch.setattr(torch.cuda, "is_available", lambda gpu=gpu: gpu)
        assert experiment.slow_bf16_warning(dataclasses.replace(args, **changes)) is None, changes
