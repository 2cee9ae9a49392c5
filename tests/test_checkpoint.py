"""Long runs survive interruption: SIGTERM mid-run checkpoints and exits 75, a rerun resumes to the same numbers as an
uninterrupted run; damaged checkpoints are detected; other flags are refused; a killed sweep resumes its runs."""
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

import checkpoints
import forkrun

from conftest import ROOT, TINY_FLAGS, read_summary, run_script
from test_benchmark import SWEEP, sweep

EXIT_INTERRUPTED = 75
CASES = {
    "sac_continuous_action.py": ["--env-id", "Pendulum-v1", "--total-timesteps", "900"],
    "dosac_continuous_action.py": ["--env-id", "Hopper-v4", "--confounder", "ar1", "--n-pseudo-past", "2",
                                   "--z-source", "buffer", "--total-timesteps", "900"],
    "ppo_continuous_action.py": ["--env-id", "Pendulum-v1", "--total-timesteps", "1024"],
    "rpo_continuous_action.py": ["--env-id", "Pendulum-v1", "--total-timesteps", "1024"],
    "td3_continuous_action.py": ["--env-id", "Pendulum-v1", "--num-envs", "2", "--total-timesteps", "900"],
    "ddpg_continuous_action.py": ["--env-id", "Pendulum-v1", "--total-timesteps", "900"],
    "ace_continuous_action.py": ["--env-id", "Pendulum-v1", "--total-timesteps", "900"],
}


def flags(script):
    return [*TINY_FLAGS[script], *CASES[script], "--checkpoint-frequency", "100"]


def interrupt(script, args, run_name, cwd, sig=signal.SIGTERM, marker="checkpoint.pt.sum"):
    """Starts the run, sends sig once the file marker exists in its folder (its first checkpoint), and returns the
    process's exit status and stderr (the events file, written once the signal handlers are in place, marks a
    run under way)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = forkrun.start(str(ROOT / script), [*args, "--run-name", run_name], cwd, env)
    folder = Path(cwd) / "runs" / run_name
    deadline = time.time() + 120
    while not any(folder.glob(marker)) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def numbers(summary):
    return summary["train"], summary["eval"]["clean"], summary["eval"]["confounded"], summary["eval"]["sweep"], \
        summary["eval"]["periodic"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Each case run once without interruption (writing checkpoints all the same)."""
    cwd = tmp_path_factory.mktemp("straight")
    for script in CASES:
        run_script(script, *flags(script), "--run-name", f"straight_{script}", cwd=cwd)
    return cwd


@pytest.mark.parametrize("script", CASES)
def test_sigterm_then_resume_gives_the_same_numbers(script, straight, tmp_path):
    """Test that SIGTERM mid-run writes a checkpoint and exits 75, and the rerun resumes to identical numbers."""
    rc, err = interrupt(script, flags(script), "run", tmp_path)
    assert rc == EXIT_INTERRUPTED, err
    assert "SIGTERM: checkpointing" in err and not (tmp_path / "runs/run/summary.json").exists()
    step = json.loads((tmp_path / "runs/run/checkpoint.pt.sum").read_text())["global_step"]
    assert 0 < step < int(CASES[script][-1])
    proc = run_script(script, *flags(script), "--run-name", "run", cwd=tmp_path)
    assert f"resuming from runs/run/checkpoint.pt at step {step}" in proc.stderr
    resumed, reference = read_summary(tmp_path, "run"), read_summary(straight, f"straight_{script}")
    assert numbers(resumed) == numbers(reference)
    assert resumed["checkpoints"]["envs_restored"] == [True] * resumed["args"]["num_envs"]
    assert not (tmp_path / "runs/run/checkpoint.pt").exists()  # removed once the summary is written


def test_sigint_and_no_periodic_checkpoints_still_resume(straight, tmp_path):
    """Test that SIGINT (Ctrl-C) checkpoints and exits 75 as SIGTERM does, with --checkpoint-frequency 0 (no periodic
    checkpoint was written before the signal), and that the rerun resumes to the uninterrupted numbers."""
    script = "sac_continuous_action.py"
    args = [*flags(script), "--checkpoint-frequency", "0"]
    rc, err = interrupt(script, args, "run", tmp_path, sig=signal.SIGINT, marker="events.out.tfevents.*")
    assert rc == EXIT_INTERRUPTED and "SIGINT: checkpointing" in err, err
    assert not (tmp_path / "runs/run/checkpoint.prev.pt").exists()  # one checkpoint only: the signal's
    proc = run_script(script, *args, "--run-name", "run", cwd=tmp_path)
    assert "resuming from runs/run/checkpoint.pt" in proc.stderr
    assert numbers(read_summary(tmp_path, "run")) == numbers(read_summary(straight, f"straight_{script}"))


def test_damaged_checkpoint_falls_back_then_refuses_then_starts_clean(straight, tmp_path):
    """Test that a truncated latest checkpoint is detected and the previous one used (same final numbers); with both
    damaged the run refuses with one line; --no-resume then starts clean and also ends with the same numbers."""
    script = "sac_continuous_action.py"
    rc, _ = interrupt(script, flags(script), "run", tmp_path)
    assert rc == EXIT_INTERRUPTED
    runs = tmp_path / "runs" / "run"
    backup = tmp_path / "backup"
    shutil.copytree(runs, backup)
    latest = runs / "checkpoint.pt"
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])
    if not (runs / "checkpoint.prev.pt").exists():
        pytest.skip("the signal came before a second checkpoint was written")
    proc = run_script(script, *flags(script), "--run-name", "run", cwd=tmp_path)
    assert "checkpoint.pt is not usable: size" in proc.stderr and "resuming from runs/run/checkpoint.prev.pt" in proc.stderr
    assert numbers(read_summary(tmp_path, "run")) == numbers(read_summary(straight, f"straight_{script}"))

    shutil.rmtree(runs)
    shutil.copytree(backup, runs)
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        data = bytearray((runs / name).read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte: same size, wrong CRC
        (runs / name).write_bytes(bytes(data))
    proc = run_script(script, *flags(script), "--run-name", "run", cwd=tmp_path, check=False)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "CRC-32 mismatch" in proc.stderr
    assert len(errors) == 1 and "no valid checkpoint left" in errors[0] and "--no-resume" in errors[0]
    proc = run_script(script, *flags(script), "--run-name", "run", "--no-resume", cwd=tmp_path)
    assert "starting over" in proc.stderr
    assert numbers(read_summary(tmp_path, "run")) == numbers(read_summary(straight, f"straight_{script}"))


def test_checkpoint_of_other_flags_is_refused(tmp_path):
    """Test that resuming with other flags (a wider network) is refused with one line, before anything is loaded."""
    script = "sac_continuous_action.py"
    rc, _ = interrupt(script, flags(script), "run", tmp_path)
    assert rc == EXIT_INTERRUPTED
    proc = run_script(script, *flags(script), "--hidden-dim", "64", "--run-name", "run", cwd=tmp_path, check=False)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(errors) == 1 and "other flags (--hidden-dim 32, not 64)" in errors[0]


@dataclasses.dataclass
class OldArgs:
    checkpoint_frequency: int = 0
    resume: bool = True
    hidden_dim: int = 32


@dataclasses.dataclass
class NewArgs(OldArgs):
    iv_lags: int = 0  # a flag added after the checkpoint was written


@pytest.fixture
def own_signal_handlers():
    """A Checkpointer made in the test process installs its SIGTERM / SIGINT handlers there: put pytest's back."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    yield
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


def test_checkpointer_schedule_files_and_report(tmp_path, own_signal_handlers, capsys, monkeypatch):
    """Test the Checkpointer in this process (mutation testing maps these lines; the subprocess tests check the
    scripts' use of it): a fresh one reports nothing saved and nothing restored, is due at each multiple of
    --checkpoint-frequency reached (once, however far a step jumps) and never at 0 unless a signal asked (saying so on
    stderr; a second signal stops at once), and writes runs/<name>/checkpoint.pt with its .sum, whose size the report
    gives. Then what save writes (the .sum's size, CRC-32 and step; the one before kept as checkpoint.prev.pt; the
    seconds spent, summed) and what load does with each state of the run folder: the latest checkpoint, numpy state
    included; the previous one when the latest is truncated or its .sum is gone; one error line when both are damaged,
    or the checkpoint is another script's, naming how many flags differ; with --no-resume nothing loaded and every
    checkpoint removed."""
    run_dir = tmp_path / "runs" / "r"
    ckpt = checkpoints.Checkpointer(str(run_dir), NewArgs(checkpoint_frequency=10), "sac_continuous_action.py")
    assert ckpt.report() == {"count": 0, "seconds": 0.0, "bytes": 0, "envs_restored": None}
    assert [s for s in range(1, 41) if ckpt.due(s)] == [10, 20, 30, 40]
    assert ckpt.due(75) and not ckpt.due(79) and ckpt.due(80)
    ckpt.save({"x": 1}, 80)
    assert sorted(os.listdir(run_dir)) == ["checkpoint.pt", "checkpoint.pt.sum"]
    report = ckpt.report()
    assert report["count"] == 1 and report["bytes"] == os.path.getsize(run_dir / "checkpoint.pt")
    never = checkpoints.Checkpointer(str(tmp_path / "n"), NewArgs(), "sac_continuous_action.py")
    assert not any(never.due(s) for s in range(0, 100))
    never._on_signal(signal.SIGTERM, None)
    assert never.stop_requested and never.due(1)
    assert capsys.readouterr().err == f"\nSIGTERM: checkpointing at the end of this step, then exiting ({EXIT_INTERRUPTED})\n"
    with pytest.raises(KeyboardInterrupt):
        never._on_signal(signal.SIGINT, None)

    # save and load, in a run folder of their own
    run_dir = tmp_path / "run"
    script = "sac_continuous_action.py"

    def load(args=NewArgs(), by=script):
        state = checkpoints.Checkpointer(str(run_dir), args, by).load()
        return state, capsys.readouterr().err

    clock = iter(range(100))  # each save's time is its own end minus start: one tick here
    monkeypatch.setattr(checkpoints.time, "time", lambda: float(next(clock)))
    ckpt = checkpoints.Checkpointer(str(run_dir), NewArgs(), script)
    for x, step in ((1, 10), (2, 20)):  # numpy in the state, as the RNG states are: not torch's weights_only
        ckpt.save({"x": x, "rng": np.random.default_rng(x).bit_generator.state, "a": np.arange(x)}, step)
    assert ckpt.report()["seconds"] == 2.0 and ckpt.report()["count"] == 2
    assert sorted(os.listdir(run_dir)) == ["checkpoint.prev.pt", "checkpoint.prev.pt.sum", "checkpoint.pt",
                                           "checkpoint.pt.sum"]
    latest, previous = run_dir / "checkpoint.pt", run_dir / "checkpoint.prev.pt"
    whole = latest.read_bytes()
    assert json.loads((run_dir / "checkpoint.pt.sum").read_text()) == {"size": len(whole), "crc32": zlib.crc32(whole),
                                                                       "global_step": 20}
    assert checkpoints._crc32(latest, chunk=7) == zlib.crc32(whole)  # carried over the chunks
    state, err = load()
    assert (state["x"], state["a"].tolist(), err) == (2, [0, 1], f"resuming from {latest} at step 20\n")
    assert state["rng"] == np.random.default_rng(2).bit_generator.state
    latest.write_bytes(whole[:100])
    state, err = load()
    assert state["x"] == 1 and err == (f"warning: {latest} is not usable: size 100 bytes, {len(whole)} expected "
                                         f"(truncated?); trying the previous one\n"
                                         f"resuming from {previous} at step 10\n")
    latest.write_bytes(whole)
    os.rename(f"{latest}.sum", tmp_path / "sum")
    state, err = load()
    assert state["x"] == 1 and f"{latest} is not usable: no readable .sum beside it" in err
    os.rename(tmp_path / "sum", f"{latest}.sum")
    with pytest.raises(SystemExit) as other_script:
        load(by="td3_continuous_action.py")
    assert other_script.value.code == 2
    assert (f"{latest} was written by {script} (format {checkpoints.CHECKPOINT_FORMAT}), not by "
            f"td3_continuous_action.py (format {checkpoints.CHECKPOINT_FORMAT})") in capsys.readouterr().err
    with pytest.raises(SystemExit):
        load(NewArgs(hidden_dim=64, iv_lags=3))
    assert "other flags (--hidden-dim 32, not 64 and 1 more);" in capsys.readouterr().err
    for path in (latest, previous):
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF  # same size, wrong CRC
        path.write_bytes(bytes(data))
    with pytest.raises(SystemExit) as none_left:
        load()
    err = capsys.readouterr().err
    assert none_left.value.code == 2 and err.count("CRC-32 mismatch (corrupted); trying the previous one") == 2
    assert f"no valid checkpoint left in {run_dir}; rerun with --no-resume" in err
    assert load(NewArgs(resume=False)) == (None, f"--no-resume: starting over; removing the checkpoints in {run_dir}\n")
    assert os.listdir(run_dir) == []
    assert load() == (None, "")  # nothing to resume from


def test_flag_added_since_the_checkpoint_agrees_at_its_default(tmp_path, own_signal_handlers, capsys):
    """Test that a checkpoint written before a script gained a flag resumes when the flag has its default (the old
    behaviour), and is refused when it has another value, or when a flag the checkpoint has is gone."""
    run_dir = str(tmp_path / "run")
    checkpoints.Checkpointer(run_dir, OldArgs(), "sac_continuous_action.py").save({"x": 1}, 10)
    assert checkpoints.Checkpointer(run_dir, NewArgs(), "sac_continuous_action.py").load() == {"x": 1}
    with pytest.raises(SystemExit) as refused:
        checkpoints.Checkpointer(run_dir, NewArgs(iv_lags=3), "sac_continuous_action.py").load()
    assert refused.value.code == 2 and "other flags (--iv-lags None, not 3)" in capsys.readouterr().err
    checkpoints.Checkpointer(run_dir, NewArgs(), "sac_continuous_action.py").save({"x": 2}, 20)
    with pytest.raises(SystemExit):
        checkpoints.Checkpointer(run_dir, OldArgs(), "sac_continuous_action.py").load()
    assert "other flags (--iv-lags 0, not None)" in capsys.readouterr().err


def test_killed_sweep_resumes_its_runs(tmp_path):
    """Test that a local sweep killed in the middle and rerun finishes every run, none started over from zero."""
    args = [*SWEEP[:5], "--seeds", "1", "--workers", "1", "--name", "k", "--", *TINY_FLAGS["td3_continuous_action.py"],
            "--total-timesteps", "600", "--checkpoint-frequency", "100"]
    env = dict(os.environ, PYTHON=sys.executable, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([str(ROOT / "benchmark.sh"), *args], cwd=tmp_path, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    marker = tmp_path / "runs/k/Pendulum-v1__sac__1/checkpoint.pt.sum"
    deadline = time.time() + 120
    while not marker.exists() and time.time() < deadline:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGTERM)  # the whole sweep, as a terminal's Ctrl-C or a cluster's kill would
    proc.communicate(timeout=120)
    assert not (tmp_path / "runs/k/Pendulum-v1__sac__1/summary.json").exists()
    again = sweep(*args, cwd=tmp_path)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "2 runs, 0 already done, 2 to run" in again.stdout
    for algo in ("sac", "td3"):
        assert (tmp_path / f"runs/k/Pendulum-v1__{algo}__1/summary.json").is_file()
    log = (tmp_path / "runs/k/logs/Pendulum-v1__sac__1.log").read_text()
    assert "SIGTERM: checkpointing" in log and "resuming from runs/k/Pendulum-v1__sac__1/checkpoint.pt" in log
