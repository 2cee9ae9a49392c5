"""benchmark.sh and the results report: a tiny local sweep, resuming, failures, bad input, and a real SLURM cluster."""
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import slurm_cluster
from benchmark import critic_value as critic_value_py
from benchmark import noise_cost as noise_cost_py
from benchmark import report as report_py
from benchmark import speed as speed_py
from conftest import ROOT, TINY_FLAGS, run_script

SWEEP = ["--algos", "sac", "td3", "--env-ids", "Pendulum-v1", "--seeds", "1", "2", "--workers", "2"]
TINY_RUN = ["--", "--total-timesteps", "500", "--learning-starts", "250", "--batch-size", "32", "--eval-frequency",
            "250", "--eval-episodes", "1", "--eval-confounder-stds", "0.5", "1.0"]


def sweep(*flags, cwd, env=None):
    env = dict(env or os.environ, PYTHON=sys.executable, PYTHONPATH=str(ROOT))
    return subprocess.run([str(ROOT / "benchmark.sh"), *flags], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=900)


def run_report(*flags, cwd, fresh=False):
    """benchmark/report.py with these arguments, run in cwd, its intervals from 200 bootstrap resamples (the
    default 2000 is most of a report's time; test_report_passes_reps_to_every_interval checks what --reps does):
    in this process through `report_py.main`, which the command line calls, or with fresh in a fresh interpreter as
    a user runs it (a tiny report's time is mostly that interpreter's imports). Asserts it succeeded; returns what it
    printed."""
    argv = [*map(str, flags), "--reps", "200"]
    if fresh:
        proc = subprocess.run([sys.executable, str(ROOT / "benchmark" / "report.py"), *argv], cwd=cwd,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout
    printed, back = io.StringIO(), os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(printed):
            assert report_py.main(argv) == 0
    finally:
        os.chdir(back)
    return printed.getvalue()


def report(folder, cwd, fresh=False):
    run_report(folder, cwd=cwd, fresh=fresh)
    out = Path(cwd) / folder / "report"
    return json.loads((out / "report.json").read_text()), (out / "report.md").read_text(), out


def summaries(cwd, name):
    return {p.parent.name: json.loads(p.read_text()) for p in (Path(cwd) / "runs" / name).glob("*/summary.json")}


def check_report_matches_runs(cwd, name, algos=("sac", "td3"), fresh=False):
    """Test that the report of the sweep of these algorithms (seeds 1 and 2 each) gives each cell its runs' scores,
    means, standard errors, intervals and sensitivity points, in report.json and in the tables."""
    cells, md, out = report(f"runs/{name}", cwd, fresh)
    runs = summaries(cwd, name)
    assert set(cells) == {f"{algo}|Pendulum-v1" for algo in algos}
    for key, cell in cells.items():
        algo = key.split("|")[0]
        assert cell["seeds"] == [1, 2] and cell["steps"] == [500]
        for name_ in ("clean", "confounded"):
            scores = [runs[f"Pendulum-v1__{algo}__{s}"]["eval"][name_]["mean"] for s in (1, 2)]
            assert cell[name_]["scores"] == scores
            mean, se = sum(scores) / 2, abs(scores[0] - scores[1]) / 2  # n = 2: SE = |x1 - x2| / 2
            assert cell[name_]["mean"] == pytest.approx(mean) and cell[name_]["se"] == pytest.approx(se)
            assert f"| {algo} | {mean:.1f} ± {se:.1f} |" in md
            lo, hi = cell[name_]["iqm_ci"]
            assert min(scores) <= lo <= cell[name_]["iqm"] <= hi <= max(scores)
        assert [p["value"] for p in cell["sweep"]] == [0.5, 1.0]  # --eval-confounder-stds 0.5 1.0
        for j, point in enumerate(cell["sweep"]):
            scores = [runs[f"Pendulum-v1__{algo}__{s}"]["eval"]["sweep"][j]["mean"] for s in (1, 2)]
            assert point["scores"] == scores and point["mean"] == pytest.approx(sum(scores) / 2)
            assert point["se"] == pytest.approx(abs(scores[0] - scores[1]) / 2)
        means = [f"{p['mean']:.1f} ± {p['se']:.1f}" for p in cell["sweep"]]
        assert f"| {algo} | Pendulum-v1 | {' | '.join(means)} |" in md.split("## Sensitivity to the evaluation")[1]
    assert (out / "learning_curves.png").stat().st_size > 10000 and (out / "sensitivity_std.png").is_file()
    assert "± " in md and not any(line.endswith(" * |") or " * |" in line for line in md.splitlines())  # 2 seeds each


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("sweep")
    proc = sweep(*SWEEP, "--name", "tiny", *TINY_RUN, cwd=cwd)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return cwd, proc


def test_local_sweep_then_report(tiny_sweep):
    """Test that a 2 x 1 x 2 sweep runs every run, one log each, and the report's cells equal the summaries."""
    cwd, proc = tiny_sweep
    assert "4 runs, 0 already done, 4 to run" in proc.stdout and proc.stdout.count(" ok ") == 4
    assert len(list((cwd / "runs" / "tiny" / "logs").glob("*.log"))) == 4
    check_report_matches_runs(cwd, "tiny", fresh=True)


def test_report_computes_improvement_over_each_baseline_asked(tiny_sweep, tmp_path):
    """Test that --baseline (repeatable) gives a probability-of-improvement table against each method named, the
    baseline itself left out of its own table, and P(X > Y) + P(Y > X) = 1 for the pair."""
    cwd = tiny_sweep[0]
    run_report("runs/tiny", "--out", str(tmp_path), "--no-plots", "--baseline", "td3", "--baseline", "sac", cwd=cwd)
    md = (tmp_path / "report.md").read_text()
    p = {}
    for baseline, other in (("td3", "sac"), ("sac", "td3")):
        section = md.split(f"## Probability of improvement over {baseline}, evaluation clean")[1].split("##")[0]
        assert f"| {baseline} |" not in section
        p[other] = float(section.split(f"| {other} | Pendulum-v1 | ")[1].split()[0])
    assert p["sac"] + p["td3"] == pytest.approx(1.0, abs=0.01)


def test_kept_runs_rebuild_the_report_and_resume_the_sweep(tiny_sweep, tmp_path):
    """Test that --keep-runs copies what the report reads, so that (1) a report from the kept copy alone has the same
    cells, curves included, (2) the copy passed beside the live runs counts each run once, and (3) restored into an
    empty runs/ the sweep finds every run done."""
    cwd = tiny_sweep[0]
    run_report("runs/tiny", "--out", str(tmp_path / "a"), "--keep-runs", cwd=cwd)
    kept = tmp_path / "a" / "runs"
    assert sorted(p.parent.name for p in kept.rglob("summary.json")) == sorted(summaries(cwd, "tiny"))
    assert not list(kept.rglob("*.log")) and not list(kept.rglob("checkpoint*"))
    expected = json.loads((tmp_path / "a" / "report.json").read_text())
    for folders in ([str(kept)], ["runs/tiny", str(kept)]):
        printed = run_report(*folders, "--out", str(tmp_path / "b"), cwd=cwd)
        assert json.loads((tmp_path / "b" / "report.json").read_text()) == expected
        assert "4 runs, 2 cells" in printed
    for run in report_py.load_runs(kept):  # the learning curves' events came too
        original = cwd / "runs" / run["summary"]["args"]["run_name"]
        steps = report_py.training_curve(run["dir"])[0]
        assert len(steps) > 0 and np.array_equal(steps, report_py.training_curve(original)[0])
    fresh = tmp_path / "fresh"
    shutil.copytree(kept, fresh / "runs")
    proc = sweep(*SWEEP, "--name", "tiny", *TINY_RUN, cwd=fresh)
    assert proc.returncode == 0 and "4 runs, 4 already done, 0 to run" in proc.stdout


def test_report_passes_reps_to_every_interval(tiny_sweep, tmp_path, monkeypatch, capsys):
    """Test that --reps reaches each bootstrap (the IQMs' and the probabilities of improvement), and that a
    non-positive one is refused with one line."""
    seen = []
    for name in ("_interval", "improvement"):
        real = getattr(report_py, name)
        monkeypatch.setattr(report_py, name, lambda *a, real=real, name=name, **k: seen.append(
            (name, k.get("reps", a[2] if len(a) > 2 else None))) or real(*a, **k))
    monkeypatch.chdir(tiny_sweep[0])
    assert report_py.main(["runs/tiny", "--out", str(tmp_path), "--no-plots", "--reps", "7"]) == 0
    assert {name for name, _ in seen} == {"_interval", "improvement"} and {reps for _, reps in seen} == {7}
    assert report_py.main(["runs/tiny", "--reps", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --reps must be a positive number of bootstrap resamples, got 0"]


def test_report_seeds_keeps_only_those_seeds_runs(tiny_sweep, tmp_path, capsys):
    """Test that --seeds reports the runs of the seeds named and no other (each cell's scores are that seed's), and
    that seeds with no run are refused with one line."""
    cwd = tiny_sweep[0]
    run_report("runs/tiny", "--out", str(tmp_path), "--no-plots", "--seeds", "2", cwd=cwd)
    cells = json.loads((tmp_path / "report.json").read_text())
    runs = summaries(cwd, "tiny")
    assert set(cells) == {"sac|Pendulum-v1", "td3|Pendulum-v1"}
    for key, cell in cells.items():
        assert cell["seeds"] == [2]
        assert cell["clean"]["scores"] == [runs[f"Pendulum-v1__{key.split('|')[0]}__2"]["eval"]["clean"]["mean"]]
    assert report_py.main([str(cwd / "runs/tiny"), "--out", str(tmp_path), "--seeds", "3", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: no finished run (summary.json with eval) of seeds 3 4 under {cwd / 'runs/tiny'}"]


def test_report_scores_from_pools_an_earlier_reports_seeds(tiny_sweep, tmp_path, capsys):
    """Test that --scores-from adds the seeds no run has from an earlier report.json (a run's own score wins), that
    the seeds table names them, that --keep-runs copies runs only, and that a missing or mixed report is refused."""
    cwd = tiny_sweep[0]
    run_report("runs/tiny", "--out", str(tmp_path / "prior"), "--no-plots", cwd=cwd)
    prior = json.loads((tmp_path / "prior" / "report.json").read_text())
    for cell in prior.values():  # seed 1's scores made recognisable; seed 2's must lose to seed 2's run
        cell["clean"]["scores"], cell["confounded"]["scores"] = [123.0, -999.0], [7.0, -999.0]
    (tmp_path / "prior.json").write_text(json.dumps(prior))
    for algo in ("sac", "td3"):
        shutil.copytree(cwd / "runs" / "tiny" / f"Pendulum-v1__{algo}__2", tmp_path / "two" / algo)
    run_report(tmp_path / "two", "--out", str(tmp_path / "out"), "--no-plots", "--keep-runs", "--scores-from",
               tmp_path / "prior.json", cwd=cwd)
    cells = json.loads((tmp_path / "out" / "report.json").read_text())
    runs = summaries(cwd, "tiny")
    for key, cell in cells.items():
        run = runs[f"Pendulum-v1__{key.split('|')[0]}__2"]["eval"]
        assert cell["seeds"] == [1, 2] and cell["steps"] == [500]
        assert cell["clean"]["scores"] == [123.0, run["clean"]["mean"]]
        assert cell["confounded"]["scores"] == [7.0, run["confounded"]["mean"]]
        assert cell["scores_from"] == {"1": str(tmp_path / "prior.json")}
    md = (tmp_path / "out" / "report.md").read_text()
    assert f"| sac | Pendulum-v1 | 1 2 (1: scores from {tmp_path / 'prior.json'}, runs not kept) | 500 |" in md
    assert sorted(p.name for p in (tmp_path / "out" / "runs").rglob("summary.json")) == ["summary.json"] * 2
    assert all(p.parent.name.endswith("__2") for p in (tmp_path / "out" / "runs").rglob("summary.json"))
    prior["sac|Pendulum-v1"]["steps"] = [500, 1000]
    (tmp_path / "mixed.json").write_text(json.dumps(prior))
    capsys.readouterr()
    for bad, why in ((tmp_path / "none.json", "No such file"), (tmp_path / "mixed.json", "mixes budgets")):
        assert report_py.main([str(tmp_path / "two"), "--out", str(tmp_path / "x"), "--scores-from", str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --scores-from: ") and why in err[0]


def test_cells_with_one_seed_are_marked(tiny_sweep, tmp_path):
    """Test that a cell resting on fewer than 2 seeds is marked * and has no standard error."""
    shutil.copytree(tiny_sweep[0] / "runs" / "tiny" / "Pendulum-v1__sac__1", tmp_path / "one" / "run")
    cells, md, _ = report("one", tmp_path)
    assert cells["sac|Pendulum-v1"]["seeds"] == [1]
    assert "± nan *" in md


def test_rerun_skips_done_and_reruns_missing(tiny_sweep):
    """Test that rerunning runs nothing new, and that deleting one summary reruns just that run."""
    cwd, _ = tiny_sweep
    proc = sweep(*SWEEP, "--name", "tiny", *TINY_RUN, cwd=cwd)
    assert proc.returncode == 0 and "4 runs, 4 already done, 0 to run" in proc.stdout
    (cwd / "runs" / "tiny" / "Pendulum-v1__td3__2" / "summary.json").unlink()
    proc = sweep(*SWEEP, "--name", "tiny", *TINY_RUN, cwd=cwd)
    assert proc.returncode == 0 and "3 already done, 1 to run" in proc.stdout
    assert "[1/1] ok tiny/Pendulum-v1__td3__2" in proc.stdout and proc.stdout.count(" ok ") == 1
    assert (cwd / "runs" / "tiny" / "Pendulum-v1__td3__2" / "summary.json").is_file()


def test_failed_run_leaves_others_and_exits_nonzero(tmp_path):
    """Test that a failing run does not stop the others, and the sweep exits non-zero naming it."""
    proc = sweep("--algos", "sac", "--env-ids", "NoSuchEnv-v0", "Pendulum-v1", "--seeds", "1", "--name", "mixed",
                 *TINY_RUN, cwd=tmp_path)
    assert proc.returncode == 1
    assert "FAILED (exit 2) mixed/NoSuchEnv-v0__sac__1" in proc.stdout and "ok mixed/Pendulum-v1__sac__1" in proc.stdout
    assert "1 failed" in proc.stderr and "mixed/NoSuchEnv-v0__sac__1" in proc.stderr
    log = (tmp_path / "runs/mixed/logs/NoSuchEnv-v0__sac__1.log").read_text()
    assert "is not a gymnasium environment that gym.make can build" in log


@pytest.mark.parametrize("flags, message", [
    (["--algos", "sac", "a2c"], "unknown algorithm a2c"),
    (["--env-ids"], "--env-ids is empty"),
    (["--seeds", "x"], "invalid int value"),
    (["--slurm"], "--slurm needs sbatch on PATH"),
])
def test_bad_input_one_line(flags, message, tmp_path):
    """Test that bad input gives one clear line on stderr and exit status 2."""
    bin_dir = tmp_path / "bin"  # a PATH with what benchmark.sh needs and no sbatch
    bin_dir.mkdir()
    for tool in ("bash", "dirname"):
        (bin_dir / tool).symlink_to(shutil.which(tool))
    proc = sweep(*flags, cwd=tmp_path, env=dict(os.environ, PATH=str(bin_dir)))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr


def test_named_experiment_and_slurm_dry_run(tmp_path):
    """Test that a named experiment passes the paper's flags and --slurm --dry-run renders the array script only."""
    proc = sweep("--experiment", "paper-sensitivity", "--algos", "dosac", "sac", "--env-ids", "Ant-v4",
                 "LunarLanderContinuous-v3", "--seeds", "1", "2", "3", "--slurm", "--dry-run", "--concurrency", "4",
                 "--partition", "cpu", "--time", "02:00:00", "--total-timesteps", "1000", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    script = proc.stdout
    assert "#SBATCH --array=0-11%4" in script and "#SBATCH --partition=cpu" in script
    assert "#SBATCH --time=02:00:00" in script and "12 runs" in script
    assert "--eval-confounder-stds 0.3 0.6 0.9 1.2 1.5 1.8 2.1 2.4" in script
    assert "--eval-confounder-stds 0.1 0.2 0.3 0.4 0.5 0.6 0.7" in script
    assert "LunarLanderContinuous-v3 --seed 1 --exp-name dosac" in script and "--confounder-std 0.2" in script
    assert not (tmp_path / "runs").exists()  # a dry run writes nothing
    bash = subprocess.run(["bash", "-n"], input=script, text=True, capture_output=True)
    assert bash.returncode == 0, bash.stderr


@pytest.fixture
def slurm():
    if not slurm_cluster.available():
        pytest.skip("SLURM or munge is not installed here, or not as root (.ci/run installs them)")
    # munged wants every folder above its socket world-executable, which pytest's tmp_path is not
    root = Path(tempfile.mkdtemp(prefix="dosac-slurm-", dir="/tmp"))
    env = slurm_cluster.start(root)
    yield env
    slurm_cluster.stop(root)
    shutil.rmtree(root, ignore_errors=True)


def test_sweep_on_a_real_slurm_cluster(slurm, tmp_path):
    """Test that --slurm submits one job array to a real one-node cluster, every run finishes, the report reads them.
    One algorithm's two seeds: the node's two cores run the array in one wave."""
    cwd = tmp_path / "work"
    cwd.mkdir()
    flags = [*SWEEP[:1], "sac", *SWEEP[3:], "--name", "tiny", "--slurm"]
    proc = sweep(*flags, "--wait", *TINY_RUN, cwd=cwd, env=slurm)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "submitted job array" in proc.stdout and "2 runs, 0 already done, 2 to run" in proc.stdout
    assert (cwd / "runs" / "tiny" / "sweep.sbatch").is_file()
    assert len(summaries(cwd, "tiny")) == 2
    check_report_matches_runs(cwd, "tiny", algos=("sac",))
    again = sweep(*flags, *TINY_RUN, cwd=cwd, env=slurm)
    assert again.returncode == 0 and "0 to run" in again.stdout


@pytest.mark.parametrize("experiment, expected", [
    ("paper-confounded", ["--total-timesteps 2000000", "--confounder iid --confounder-mean 0 --confounder-std 1.0"]),
    ("paper-clean", ["--total-timesteps 2000000", "--confounder none --eval-confounder iid --eval-confounder-std 1.0"]),
])
def test_paper_experiments_pass_the_papers_protocol(experiment, expected, tmp_path):
    """Test that paper-confounded (Tables 1-2) and paper-clean (the appendix tables) give every run the paper's
    budget and confounders, and no sensitivity sweep."""
    proc = sweep("--experiment", experiment, "--algos", "sac", "--env-ids", "Walker2d-v4", "--seeds", "1",
                 "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    command = proc.stdout.splitlines()[1]
    assert all(e in command for e in expected), command
    assert "--eval-confounder-stds" not in command and not (tmp_path / "runs").exists()


def test_confounded_lq_experiment_cells(tmp_path):
    """Test that confounded-lq plans its own cells (each its --exp-name) at its budget, and --cells picks some."""
    proc = sweep("--experiment", "confounded-lq", "--seeds", "1", "2", "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "confounded-lq: 70 runs, 0 already done, 70 to run"
    qexec = [line for line in lines if "--exp-name rho0.8_g0_sac_qexec " in line]
    assert len(qexec) == 2 and "sac_continuous_action.py --env-id ConfoundedLQ-v0" in qexec[0]
    assert "--critic-action executed" in qexec[0] and "--confounder-rho 0.8 --gamma 0" in qexec[0]
    assert all("--total-timesteps 12000" in line for line in lines[1:])
    qiv = next(line for line in lines if "--exp-name episodic_g0_sac_qiv " in line)
    assert "--confounder episodic --gamma 0 --critic-action iv" in qiv and "--confounder-rho" not in qiv
    model = next(line for line in lines if "--exp-name rho0.8_g0_sac_h1_model " in line)
    assert "--confounder-rho 0.8 --gamma 0 --history 1 --model-loss 1" in model
    still = next(line for line in lines if "--exp-name episodic_g0_sac_h1_model_reset " in line)
    assert "--confounder episodic --gamma 0 --history 1 --model-loss 1 --history-pad reset" in still
    picked = sweep("--experiment", "confounded-lq", "--cells", "rho0_g0_sac", "--seeds", "1", "--dry-run", cwd=tmp_path)
    assert picked.stdout.splitlines()[0] == "confounded-lq: 1 runs, 0 already done, 1 to run"
    bad = sweep("--experiment", "confounded-lq", "--cells", "rho9_sac", "--dry-run", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.startswith("error: unknown cell rho9_sac")


def test_mujoco_evidence_experiments_plan_their_cells(tmp_path):
    """Test that mujoco-memory (Hopper, ar1, equal widths and learning rates) and equal-hp (Walker2d, the paper's iid
    noise and Fig. 4 sweep, SAC at both hyper-parameter sets) plan their cells at 100k steps."""
    memory = sweep("--experiment", "mujoco-memory", "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert memory[0] == "mujoco-memory: 6 runs, 0 already done, 6 to run"
    assert all("--env-id Hopper-v4" in line and "--total-timesteps 100000" in line and "--hidden-dim 256" in line
               for line in memory[1:])
    assert sum("--confounder ar1 --confounder-rho 0.8" in line for line in memory[1:]) == 5
    assert "--critic-action iv" in next(line for line in memory if "--exp-name sac_qiv " in line)
    assert "--critic-action executed" in next(line for line in memory if "--exp-name sac_qexec " in line)
    equal = sweep("--experiment", "equal-hp", "--seeds", "1", "2", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert equal[0] == "equal-hp: 6 runs, 0 already done, 6 to run"
    paper_sac = next(line for line in equal if "--exp-name sac_paper_hp " in line)
    assert "--hidden-dim 512 --policy-lr 1e-3 --q-lr 1e-3" in paper_sac and "--eval-confounder-stds 0.3" in paper_sac


def test_updates_per_second_subtracts_the_short_run(capsys):
    """Test that updates/s is U over the extra wall time of the W + U run, on stand-in processes that sleep 10 ms per
    step (startup cancels: 100/s); and that a W + U run shorter than the W run (a stand-in that sleeps 0.8 s less
    for its extra steps, well beyond start-up jitter) gives NaN and a warning."""
    def sleeper(ms, base=0.0):
        return lambda args, total, starts: [sys.executable, "-c",
                                            f"import time; time.sleep({base} + {total} * {ms} / 1000)"]
    args = speed_py.argparse.Namespace(warmup=50, updates=150)
    assert speed_py.updates_per_second(sleeper(10), args) == pytest.approx(100, rel=0.25)
    assert speed_py.math.isnan(speed_py.updates_per_second(sleeper(-5.4, base=1.1), args))
    assert "U too small to measure" in capsys.readouterr().err


def test_speed_benchmark_measures_updates_per_second(monkeypatch, capsys):
    """Test that benchmark/speed.py times U updates by the subtraction of two whole runs and prints a row per
    contender and precision, with bf16 / fp32, and the cost of --critic-action iv. Its main() runs here, each of its
    command lines in a forked child (tests/forkrun.py) instead of a fresh interpreter: the same runs, without six
    imports of torch; `wall` itself, the fresh process, is the subtraction test's above."""
    def forked_wall(cmd):
        assert cmd[0] == sys.executable
        with tempfile.TemporaryDirectory() as cwd:
            start = time.perf_counter()
            run_script(cmd[1], *cmd[2:], cwd=cwd)
            return time.perf_counter() - start

    monkeypatch.setattr(speed_py, "wall", forked_wall)
    monkeypatch.setattr(sys, "argv", ["speed.py", "--env-id", "Pendulum-v1", "--warmup", "300", "--updates", "300",
                                      "--repeats", "1", "--no-sb3", "--iv", "--only", "sac 256 fp32", "sac 256 bf16",
                                      "sac 256 fp32 iv"])
    speed_py.main()
    out = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line.split("|") for line in out.splitlines() if line.startswith("| sac")}
    assert set(rows) == {"sac 256 fp32", "sac 256 bf16", "sac 256 fp32 iv"}
    assert "SAC with --critic-action iv / SAC time per update, fp32: " in out
    assert all(float(r[2]) > 0 for r in rows.values())
    assert rows["sac 256 bf16"][5].strip().endswith("x")
    assert "load average" in out


def test_update_overheads_times_each_variant_in_its_own_process():
    """Test that benchmark/update_overheads.py runs every variant's update (the scripts' own in fp32 and bf16, and
    the two prototypes; here in this process, where torch is imported already), and that the whole script runs each
    variant in a process of its own and prints a row per width and variant, paired against bf16 autocast."""
    from benchmark import update_overheads

    for variant in update_overheads.VARIANTS:
        assert update_overheads.one(16, variant, 3) > 0
    out = subprocess.run([sys.executable, str(ROOT / "benchmark" / "update_overheads.py"), "--widths", "16",
                          "--variants", "fp32", "bf16", "--updates", "3", "--repeats", "1"], capture_output=True,
                         text=True, check=True).stdout
    rows = {line.split("|")[2].strip(): line.split("|") for line in out.splitlines() if line.startswith("| 16 ")}
    assert set(rows) == {"fp32", "bf16"}
    assert all(float(r[3]) > 0 for r in rows.values())
    assert rows["bf16"][5].strip() == "1.00x [1.00 - 1.00]" and rows["fp32"][5].strip().endswith("]")


def test_named_experiments_pin_fp32_and_custom_sweeps_keep_the_defaults(tmp_path):
    """Test that every run of a named experiment is fp32 where its script has --precision (their committed runs
    were, before SAC's default became auto), that a custom sweep passes no precision (each script's default), and
    that a precision given after -- is the one the runs get."""
    for experiment in ("mujoco-map", "confounded-lq", "paper-confounded"):
        lines = sweep("--experiment", experiment, "--algos", "sac", "ppo", "--env-ids", "Hopper-v4", "--seeds", "1",
                      "--dry-run", cwd=tmp_path).stdout.splitlines()[1:]
        assert lines and all(line.count("--precision") == ("ppo_continuous" not in line) for line in lines), experiment
        assert all("--precision fp32" in line for line in lines if "ppo_continuous" not in line), experiment
    custom = sweep("--algos", "sac", "dosac", "--env-ids", "Hopper-v4", "--seeds", "1", "--dry-run", cwd=tmp_path)
    assert len(custom.stdout.splitlines()) == 3 and "--precision" not in custom.stdout
    given = sweep("--experiment", "paper-clean", "--algos", "sac", "--env-ids", "Hopper-v4", "--seeds", "1",
                  "--dry-run", "--", "--precision", "bf16", cwd=tmp_path).stdout.splitlines()[1:]
    assert len(given) == 1 and given[0].count("--precision") == 1 and "--precision bf16" in given[0]


def test_bf16_parity_experiment_pairs_precisions_with_budgets_of_their_own(tmp_path):
    """Test that bf16-parity plans each cell in fp32 and bf16 side by side, clean, at the cell's own budget (SAC 50k,
    DoSAC 30k) unless --total-timesteps says otherwise."""
    lines = sweep("--experiment", "bf16-parity", "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert lines[0] == "bf16-parity: 6 runs, 0 already done, 6 to run"
    labels = [line.split("--exp-name ")[1].split()[0] for line in lines[1:]]
    assert labels == ["sac_fp32", "sac_bf16", "sac_halfcheetah_fp32", "sac_halfcheetah_bf16", "dosac512_fp32",
                      "dosac512_bf16"]
    for label, line in zip(labels, lines[1:]):
        assert f"--precision {label.rsplit('_', 1)[1]}" in line and "--confounder none" in line
        assert line.count("--precision") == 1  # the cell's own, not the pin of pinned_precision
        assert f"--total-timesteps {30000 if 'dosac' in label else 50000}" in line
    short = sweep("--experiment", "bf16-parity", "--seeds", "1", "--total-timesteps", "2000", "--dry-run", cwd=tmp_path)
    assert all("--total-timesteps 2000" in line for line in short.stdout.splitlines()[1:])


def test_report_intervals_depend_on_their_seed_only():
    """Test that the report's rliable intervals (IQM, mean, probability of improvement) are the same whatever state
    numpy's global RNG is in (rliable's bootstrap draws from it), that they still follow their own seed, and that
    the global RNG is left as it was."""
    rng = np.random.default_rng(1)
    x, y = rng.normal(0.0, 1.0, 8), rng.normal(0.5, 1.0, 8)

    def intervals(seed=0):
        return [report_py.iqm_ci(x, reps=200, seed=seed), report_py.mean_ci(x, reps=200, seed=seed),
                report_py.improvement(x, y, reps=200, seed=seed)]

    np.random.seed(7)
    first, after = intervals(), np.random.random()
    np.random.seed(8)
    assert intervals() == first and intervals(seed=1) != first
    np.random.seed(7)
    assert np.random.random() == after  # the calls left the global stream where it was


def test_parity_table_pairs_seeds_and_bounds_the_difference():
    """Test that the report's fp32-vs-bf16 table takes each seed's pair, and that its interval holds the paired mean
    difference and excludes 0 only for a consistent shift."""
    def cell(seeds, scores):
        return {"seeds": seeds, "clean": {"scores": scores}}
    shifted = {("sac_fp32", "Hopper-v4"): cell([1, 2, 3, 4], [100.0, 200.0, 300.0, 400.0]),
               ("sac_bf16", "Hopper-v4"): cell([1, 2, 3, 4, 5], [110.0, 212.0, 309.0, 411.0, 9999.0])}
    row = next(line for line in report_py.parity_markdown(shifted) if line.startswith("| sac |"))
    assert "| 4 |" in row and "+10.5 [" in row and "higher with bf16 (n = 4 < 5" in row
    d, lo, hi = report_py.paired_difference([100, 200, 300, 400], [110, 212, 309, 411])
    assert d == 10.5 and 9.0 <= lo < d < hi <= 12.0
    noisy = {("sac_fp32", "Hopper-v4"): cell([1, 2, 3, 4, 5], [100.0, 200.0, 300.0, 400.0, 500.0]),
             ("sac_bf16", "Hopper-v4"): cell([1, 2, 3, 4, 5], [150.0, 160.0, 310.0, 380.0, 520.0])}
    assert next(line for line in report_py.parity_markdown(noisy) if line.startswith("| sac |")).endswith(
        "no difference resolved |")


def test_mujoco_map_plans_each_cell_on_each_env_at_its_budget(tmp_path):
    """Test that mujoco-map runs its cells on Reacher-v4 by default at 20k steps, on each of --env-ids otherwise
    (100k for the others), SAC and the oracle under each confounder at std 0.5, history cells with their H, SAC
    and the oracle only under iid noise at the std of AR(1) rho 0.95's innovation, 0.5 sqrt(1 - 0.95^2), SAC
    alone, and with --history 1, trained without noise, and SAC and the oracle with the noise's control cost
    refunded (on the nominal action, or its mean as a constant) on Ant-v4 only."""
    lines = sweep("--experiment", "mujoco-map", "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert lines[0] == "mujoco-map: 40 runs, 0 already done, 40 to run"
    clean = [line for line in lines[1:] if "--confounder none" in line]
    assert sorted(line.split("--exp-name ")[1].split()[0] for line in clean) == ["none_sac", "none_sac_h1"]
    assert all("--critic-action" not in line for line in clean)
    assert "--history 1" in clean[1] and "--history" not in clean[0]
    assert all("--env-id Reacher-v4" in line and "--total-timesteps 20000" in line for line in lines[1:])
    innov = [line for line in lines[1:] if "--exp-name iidinnov_" in line]
    assert sorted(line.split("--exp-name ")[1].split()[0] for line in innov) == ["iidinnov_oracle", "iidinnov_sac"]
    assert all("--confounder-std 0.1561 " in line and "--confounder iid" in line for line in innov)
    assert all("--confounder-std 0.5 " in line for line in lines[1:] if line not in innov)
    oracle = next(line for line in lines if "--exp-name episodic_oracle " in line)
    assert "--confounder episodic --critic-action executed" in oracle
    assert "--confounder ar1 --confounder-rho 0.95" in next(line for line in lines if "--exp-name ar1_sac " in line)
    assert "--history 16" in next(line for line in lines if "--exp-name iid_sac_h16 " in line)
    assert "--history 16 --history-gru 32 --model-loss 1 --history-pad reset" in next(
        line for line in lines if "--exp-name episodic_sac_h16_gru_model_reset " in line)
    assert "--history 1 --model-loss 1" in next(line for line in lines if "--exp-name episodic_sac_h1_model " in line)
    assert "--history 1 --model-loss 1 --history-pad reset" in next(
        line for line in lines if "--exp-name episodic_sac_h1_model_reset " in line)
    two = sweep("--experiment", "mujoco-map", "--env-ids", "Reacher-v4", "HalfCheetah-v4", "--cells", "iid_sac",
                "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert two[0] == "mujoco-map: 2 runs, 0 already done, 2 to run"
    assert "--env-id HalfCheetah-v4" in two[2] and "--total-timesteps 100000" in two[2]
    assert "runs/mujoco-map/logs/HalfCheetah-v4__iid_sac__1.log" in two[2]
    refund = sweep("--experiment", "mujoco-map", "--env-ids", "Reacher-v4", "Ant-v4", "--cells", "iidrefund_sac",
                   "iidrefund_oracle", "iid_sac", "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert refund[0] == "mujoco-map: 4 runs, 0 already done, 4 to run"  # iid_sac on both, the refund on Ant only
    refunded = [line for line in refund[1:] if "--exp-name iidrefund_" in line]
    assert len(refunded) == 2 and all("--env-id Ant-v4" in line for line in refunded)
    assert all("--confounder iid --confounder-ctrl-cost nominal" in line for line in refunded)
    assert "--critic-action executed" in next(line for line in refunded if "iidrefund_oracle" in line)
    assert all("--confounder-ctrl-cost" not in line for line in refund[1:] if line not in refunded)
    ant = sweep("--experiment", "mujoco-map", "--env-ids", "Ant-v4", "--seeds", "1", "--dry-run",
                cwd=tmp_path).stdout.splitlines()
    assert ant[0] == "mujoco-map: 52 runs, 0 already done, 52 to run"  # Reacher's 40, 6 refunded, 6 noisy bootstraps
    assert sorted(line.split("--exp-name ")[1].split()[0] for line in ant[1:] if "--confounder-ctrl-cost" in line) \
        == ["iidexpected_oracle", "iidexpected_sac", "iidmean_oracle", "iidmean_sac", "iidmeanboot_oracle",
            "iidrefund_oracle", "iidrefund_sac"]
    boot = [line for line in ant[1:] if "--bootstrap-noise" in line]
    assert sorted(line.split("--exp-name ")[1].split()[0] for line in boot) == [
        "ar1boot_oracle", "ar1margboot_oracle", "episodicboot_oracle", "episodicmargboot_oracle", "iidboot_oracle",
        "iidmeanboot_oracle"]
    assert sorted(line.split("--exp-name ")[1].split()[0] for line in boot if "--bootstrap-marginal" in line) == [
        "ar1margboot_oracle", "episodicmargboot_oracle"]
    assert all("--critic-action executed" in line for line in boot)
    assert all("--confounder ar1 --confounder-rho 0.95" in line for line in boot if "ar1" in line)
    assert "--confounder-ctrl-cost mean" in next(line for line in boot if "iidmeanboot_oracle" in line)
    assert "--confounder episodic --bootstrap-noise " in next(line for line in boot if "episodicboot_oracle" in line)
    cheetah = sweep("--experiment", "mujoco-map", "--env-ids", "HalfCheetah-v4", "--cells", "iidboot_oracle",
                    "iidmeanboot_oracle", "--seeds", "1", "--dry-run", cwd=tmp_path).stdout.splitlines()
    assert cheetah[0] == "mujoco-map: 1 runs, 0 already done, 1 to run" and "--exp-name iidboot_oracle " in cheetah[1]
    assert "--critic-action executed" in next(line for line in ant if "iidexpected_oracle" in line)
    assert "--confounder iid --confounder-ctrl-cost expected" in next(line for line in ant if "iidexpected_sac" in line)
    mean = [line for line in ant[1:] if "--exp-name iidmean_" in line]
    assert all("--confounder iid --confounder-ctrl-cost mean" in line for line in mean)
    assert "--critic-action executed" in next(line for line in mean if "iidmean_oracle" in line)


def test_every_map_method_has_a_figure_name_and_a_colour():
    """Test that each method of the mujoco-map cells is named in words on the figures (report.DISPLAY) and has a
    fixed colour of its own (METHOD_COLORS), so no panel falls back to a cell label or a borrowed colour."""
    from benchmark import sweep as sweep_py

    methods = {report_py.split_label(label)[1] for label in sweep_py.mujoco_map_cells()}
    assert {"sac", "oracle", "sac_h16", "dosac_own"} <= methods
    assert all(report_py.display(f"episodic_{m}") != m for m in methods), methods - set(report_py.DISPLAY)
    assert all(m in report_py.METHOD_COLORS for m in methods), methods - set(report_py.METHOD_COLORS)


def map_cell(scores, std=0.5):
    """A report cell of the map whose runs score ``scores`` clean and under the noise, trained under iid noise of
    ``std``."""
    return {"seeds": list(range(len(scores))), "train_confounder": [json.dumps({"kind": "iid", "std": std})],
            "clean": {"scores": list(scores), "mean": float(np.mean(scores)), "se": 0.1},
            "confounded": {"scores": list(scores), "mean": float(np.mean(scores)), "se": 0.1}}


def test_residual_share_row_scales_the_iid_gap_by_the_variance_ratio():
    """Test that the residual-share section gives the oracle's lead at the smaller iid std with Welch's two-sample
    interval, predicts it as (s / s_0)^2 times the lead at s_0, tests the difference with one Welch interval over the
    four cells (the s_0 cells' variances scaled by the ratio squared), says which side of the account a resolved
    difference lies on, and appears only where all four cells are there."""
    from scipy import stats

    rng = np.random.default_rng(1)
    sac, oracle = rng.normal(-8.0, 0.3, 5), rng.normal(-4.0, 0.3, 5)  # a lead of about 4 at std 0.5
    small_sac, small_oracle = rng.normal(-5.0, 0.1, 10), rng.normal(-4.0, 0.1, 10)  # about 1 at 0.25: 4 x 0.25
    cells = {("iid_sac", "Reacher-v4"): map_cell(sac, 0.5), ("iid_oracle", "Reacher-v4"): map_cell(oracle, 0.5),
             ("iidinnov_sac", "Reacher-v4"): map_cell(small_sac, 0.25),
             ("iidinnov_oracle", "Reacher-v4"): map_cell(small_oracle, 0.25)}
    row = next(line for line in report_py.map_markdown(cells, reps=50) if line.startswith("| clean | 0.25 / 0.5 |"))
    gap, big = small_oracle.mean() - small_sac.mean(), oracle.mean() - sac.mean()
    ci = stats.ttest_ind(small_oracle, small_sac, equal_var=False).confidence_interval()
    assert f"| 10/10, 5/5 | {gap:+.2f} [{ci.low:+.2f}, {ci.high:+.2f}] | {big:+.2f} | 0.2500 | {0.25 * big:+.2f} |" in row
    d, lo, hi, _ = report_py.did(small_sac, small_oracle, sac, oracle, 0.25)
    v = np.array([small_sac.var(ddof=1) / 10, small_oracle.var(ddof=1) / 10,
                  0.0625 * sac.var(ddof=1) / 5, 0.0625 * oracle.var(ddof=1) / 5])
    df = v.sum() ** 2 / (v**2 / np.array([9, 9, 4, 4])).sum()
    assert d == pytest.approx(gap - 0.25 * big) and hi - d == pytest.approx(stats.t.ppf(0.975, df) * np.sqrt(v.sum()))
    assert f"| {d:+.2f} [{lo:+.2f}, {hi:+.2f}] |" in row and row.endswith("| not resolved |")  # the account holds
    level = {**cells, ("iidinnov_oracle", "Reacher-v4"): map_cell(small_sac + rng.normal(0, 0.1, 10), 0.25)}
    row = next(line for line in report_py.map_markdown(level, reps=50) if line.startswith("| clean | 0.25 / 0.5 |"))
    assert row.endswith("| below the account |")  # no lead at the small std where the account predicts about 1
    pilot = {**cells, ("iidinnov_sac", "Reacher-v4"): map_cell(small_sac[:1], 0.25)}  # one seed: no interval
    row = next(line for line in report_py.map_markdown(pilot, reps=50) if line.startswith("| clean | 0.25 / 0.5 |"))
    assert row.endswith("| n/a | a cell with one seed: a pilot, not resolved |")
    del cells[("iid_oracle", "Reacher-v4")]
    assert not any("residual-share" in line for line in report_py.map_markdown(cells, reps=50))


def test_noise_cost_rows_compare_each_cell_with_sac_trained_without_noise():
    """Test that the map's cost section gives each of SAC and the oracle trained under a noise (the refunded one too),
    evaluated clean, less SAC trained without noise, with Welch's two-sample interval, a verdict on each side, no
    interval for a one-seed cell, and no section without the noise-free cell."""
    from scipy import stats

    rng = np.random.default_rng(2)
    clean, iid_sac, ar1_oracle = rng.normal(10.0, 1.0, 5), rng.normal(4.0, 1.0, 4), rng.normal(10.5, 1.0, 3)
    refund = rng.normal(9.5, 1.0, 4)  # trained with the noise's control cost refunded
    cells = {("none_sac", "Ant-v4"): map_cell(clean), ("iid_sac", "Ant-v4"): map_cell(iid_sac),
             ("ar1_oracle", "Ant-v4"): map_cell(ar1_oracle), ("episodic_sac", "Ant-v4"): map_cell([3.0]),
             ("iidrefund_sac", "Ant-v4"): map_cell(refund), ("iidmean_oracle", "Ant-v4"): map_cell(refund - 8.0)}
    lines = report_py.map_markdown(cells, reps=50)

    def row(c, m):
        return next(line for line in lines if line.startswith(f"| {c} | {m} |"))

    for (c, m), x, verdict in ((("iid", "sac"), iid_sac, "below SAC without noise"),
                               (("ar1", "oracle"), ar1_oracle, "not resolved"),
                               (("iidrefund", "sac"), refund, "not resolved"),
                               (("iidmean", "oracle"), refund - 8.0, "below SAC without noise")):
        ci = stats.ttest_ind(x, clean, equal_var=False).confidence_interval()
        d = x.mean() - clean.mean()
        assert f"| {len(x)}/5 | {x.mean():.2f} | {clean.mean():.2f} | {d:+.2f} [{ci.low:+.2f}, {ci.high:+.2f}] |" in row(c, m)
        assert row(c, m).endswith(f"| {verdict} |")
    assert row("episodic", "sac").endswith("| n/a | a cell with one seed: a pilot, not resolved |")
    above = {**cells, ("iid_sac", "Ant-v4"): map_cell(clean + 5.0 + rng.normal(0, 0.1, 5))}
    assert next(line for line in report_py.map_markdown(above, reps=50)
                if line.startswith("| iid | sac |")).endswith("| above SAC without noise |")
    del cells[("none_sac", "Ant-v4")]
    assert not any("trained without it" in line for line in report_py.map_markdown(cells, reps=50))


def test_refund_rows_compare_each_refunded_cell_with_its_own_on_the_envs_cost():
    """Test that the map's refund section gives each of SAC and the oracle trained with the noise's control cost
    refunded less the same trained on the env's own cost, per evaluation, with Welch's two-sample interval and a
    verdict on each side, the oracle's lead refunded less its lead on the env's cost with the interval of ``did``, and
    no section without the refunded cells."""
    from scipy import stats

    rng = np.random.default_rng(3)
    sac, oracle = rng.normal(1.0, 1.0, 5), rng.normal(6.0, 1.0, 3)
    refund_sac, refund_oracle = rng.normal(7.0, 1.0, 4), rng.normal(6.5, 1.0, 3)
    cells = {("iid_sac", "Ant-v4"): map_cell(sac), ("iid_oracle", "Ant-v4"): map_cell(oracle),
             ("iidrefund_sac", "Ant-v4"): map_cell(refund_sac), ("iidrefund_oracle", "Ant-v4"): map_cell(refund_oracle)}
    lines = report_py.map_markdown(cells, reps=50)

    def row(first, n="clean", refund="nominal"):
        return next(line for line in lines if line.startswith(f"| {refund} | {first} | {n} |"))

    for m, x, ref, verdict in (("sac", refund_sac, sac, "the refund raises it"),
                               ("oracle", refund_oracle, oracle, "not resolved")):
        ci = stats.ttest_ind(x, ref, equal_var=False).confidence_interval()
        d = x.mean() - ref.mean()
        assert f"| {len(x)}/{len(ref)} | {x.mean():.2f} | {ref.mean():.2f} | {d:+.2f} [{ci.low:+.2f}, {ci.high:+.2f}] |" \
            in row(m)
        assert row(m).endswith(f"| {verdict} |") and row(m, "confounded").endswith(f"| {verdict} |")
    d, lo, hi, mde = report_py.did(refund_sac, refund_oracle, sac, oracle)
    lead, lead_iid = refund_oracle.mean() - refund_sac.mean(), oracle.mean() - sac.mean()
    assert d == pytest.approx(lead - lead_iid) and lo < d < hi < 0
    assert row("oracle - SAC") == (f"| nominal | oracle - SAC | clean | 4/3/5/3 | {lead:+.2f} | {lead_iid:+.2f} | "
                                   f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}] | {mde:.2f} | the refund lowers the lead |")
    lower = {**cells, ("iidrefund_oracle", "Ant-v4"): map_cell(oracle - 5.0 + rng.normal(0, 0.1, 3))}
    assert next(line for line in report_py.map_markdown(lower, reps=50)
                if line.startswith("| nominal | oracle | clean |")).endswith("| the refund lowers it |")
    # the mean refund's cells in rows of their own, against the same cells on the env's cost
    mean_sac, mean_oracle = rng.normal(7.0, 1.0, 3), rng.normal(12.0, 1.0, 3)
    both = {**cells, ("iidmean_sac", "Ant-v4"): map_cell(mean_sac), ("iidmean_oracle", "Ant-v4"): map_cell(mean_oracle)}
    lines = report_py.map_markdown(both, reps=50)
    assert row("sac", refund="mean").startswith(f"| mean | sac | clean | 3/5 | {mean_sac.mean():.2f} | {sac.mean():.2f} |")
    assert row("sac", refund="mean").endswith("| the refund raises it |")
    d, lo, hi, mde = report_py.did(mean_sac, mean_oracle, sac, oracle)
    assert row("oracle - SAC", refund="mean").startswith(
        f"| mean | oracle - SAC | clean | 3/3/5/3 | {mean_oracle.mean() - mean_sac.mean():+.2f} | {lead_iid:+.2f} | {d:+.2f} ")
    assert sum(line.startswith("| nominal | ") for line in lines) == sum(line.startswith("| mean | ") for line in lines) == 6
    # the expected cost's SAC alone (no oracle cell yet): its own rows, and no lead
    expected_sac = rng.normal(9.0, 1.0, 4)
    lines = report_py.map_markdown({**both, ("iidexpected_sac", "Ant-v4"): map_cell(expected_sac)}, reps=50)
    assert row("sac", n="confounded", refund="expected").startswith(
        f"| expected | sac | confounded | 4/5 | {expected_sac.mean():.2f} |")
    assert row("sac", refund="expected").endswith("| the refund raises it |")
    assert sum(line.startswith("| expected | ") for line in lines) == 2
    # the seeds table says how the refunded runs were trained, and runs from before the field existed as one entry
    import dataclasses

    import confounding

    now = dataclasses.asdict(confounding.Confounder("iid", std=0.5))
    before = {k: v for k, v in now.items() if k != "ctrl_cost"}
    assert report_py._describe({**now, "ctrl_cost": "nominal"}) == "iid mean=0.0 std=0.5 ctrl_cost=nominal"
    both = [json.dumps(before), json.dumps(now)]
    cell = {**map_cell(sac), "steps": [100000], "train_confounder": both}
    for n in ("clean", "confounded"):
        cell[n] = {**cell[n], "iqm": 1.0, "iqm_ci": [0.0, 2.0]}
    seeds_table = report_py.markdown({("iid_sac", "Ant-v4"): cell}, "runs/x", reps=50)
    assert "| 100k | iid mean=0.0 std=0.5 |" in seeds_table
    del cells[("iidrefund_sac", "Ant-v4")]
    lines = report_py.map_markdown(cells, reps=50)
    assert not any(line.startswith(("| nominal | sac | clean |", "| nominal | oracle - SAC |")) for line in lines)
    del cells[("iidrefund_oracle", "Ant-v4")]
    assert not any("refunded" in line for line in report_py.map_markdown(cells, reps=50))


def test_bootstrap_noise_rows_against_the_oracle_on_the_same_cost():
    """Test the report's --bootstrap-noise section: each noisy-bootstrap oracle cell against the oracle under the
    same noise and control cost (Welch's interval of the difference, its verdict), each interaction only where its
    four cells are there, as (paid effect) - (refunded effect), (AR(1) effect) - (iid effect) and (episodic effect)
    - (iid effect), the map's difference-in-differences with both oracles bootstrapping under the noise (under AR(1)
    and the episodic bias, u' = u), the AR(1) draw given u against the marginal one (``--bootstrap-marginal``), and
    no section without the noisy cells."""
    from scipy import stats

    rng = np.random.default_rng(3)
    oracle, boot = rng.normal(550.0, 20.0, 5), rng.normal(150.0, 20.0, 4)
    mean_oracle, mean_boot = rng.normal(690.0, 20.0, 4), rng.normal(680.0, 20.0, 4)
    cells = {("iid_oracle", "Ant-v4"): map_cell(oracle), ("iidboot_oracle", "Ant-v4"): map_cell(boot)}

    def rows(table):
        return [line for line in report_py.map_markdown(table, reps=50)
                if line.startswith(("| iid, ", "| ar1, ", "| episodic, executed", "| episodic, u' ",
                                    "| paid less refunded |", "| AR(1) less iid |", "| episodic less iid |"))]

    def pair(label, seeds, cell, ref, verdict):  # one cell against another, clean, as the report writes it
        ci = stats.ttest_ind(cell, ref, equal_var=False).confidence_interval()
        return (f"| {label} | clean | {seeds} | {cell.mean():.2f} | {ref.mean():.2f} | {cell.mean() - ref.mean():+.2f} "
                f"[{ci.low:+.2f}, {ci.high:+.2f}] | {report_py.did(ref, cell, ref, cell, 0.0)[3]:.2f} | {verdict} |")

    def contrast(label, seeds, cell, ref, cell2, ref2, verdict):  # (cell - ref) - (cell2 - ref2), clean, its interval
        d, lo, hi, mde = report_py.did(ref, cell, ref2, cell2)
        assert d == pytest.approx((cell.mean() - ref.mean()) - (cell2.mean() - ref2.mean()))
        return (f"| {label} | clean | {seeds} | {cell.mean() - ref.mean():+.2f} | {cell2.mean() - ref2.mean():+.2f} | "
                f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}] | {mde:.2f} | {verdict} |"), lo, hi

    one = rows(cells)
    assert one[0] == pair("iid, executed (the env's own)", "4/5", boot, oracle, "the noisy bootstrap lowers it")
    assert len(one) == 2 and one[1].startswith("| iid, executed (the env's own) | confounded |")
    full = rows({**cells, ("iidmean_oracle", "Ant-v4"): map_cell(mean_oracle),
                 ("iidmeanboot_oracle", "Ant-v4"): map_cell(mean_boot)})
    assert len(full) == 6 and not any(line.startswith(("| ar1, ", "| AR(1) less iid |")) for line in full)
    row, lo, hi = contrast("paid less refunded", "5/4/4/4", boot, oracle, mean_boot, mean_oracle,
                           "it does worse with the mean paid")
    assert full[2] == row and hi < 0
    assert full[1].startswith("| iid, mean refunded | clean | 4/4 |") and full[1].endswith("| not resolved |")
    ar1_oracle, ar1_boot = rng.normal(770.0, 20.0, 3), rng.normal(700.0, 20.0, 3)
    sac, ar1_sac = rng.normal(94.0, 20.0, 5), rng.normal(103.0, 20.0, 3)
    ar1 = {**cells, ("ar1_oracle", "Ant-v4"): map_cell(ar1_oracle), ("ar1boot_oracle", "Ant-v4"): map_cell(ar1_boot)}
    both = rows(ar1)
    assert both[1].startswith("| ar1, executed (the env's own) | clean | 3/3 |")
    row, lo, hi = contrast("AR(1) less iid", "3/3/5/4", ar1_boot, ar1_oracle, boot, oracle, "it does better under AR(1)")
    assert both[2] == row and lo > 0
    lines = report_py.map_markdown({**ar1, ("iid_sac", "Ant-v4"): map_cell(sac),
                                    ("ar1_sac", "Ant-v4"): map_cell(ar1_sac)}, reps=50)
    assert sum(line.startswith("| ar1, noisy bootstrap | ") for line in lines) == 2
    row = contrast("ar1, noisy bootstrap", "3/3, iid 5/4", ar1_boot, ar1_sac, boot, sac, "oracle gains more")[0]
    assert next(line for line in lines if line.startswith("| ar1, noisy bootstrap | clean |")) == row
    marginal = rng.normal(500.0, 20.0, 4)
    three = rows({**ar1, ("ar1margboot_oracle", "Ant-v4"): map_cell(marginal)})
    assert len(three) == 10 and three[2].startswith("| ar1, u' from the marginal | clean | 4/3 |")
    assert three[4] == pair("ar1, u' given u against from the marginal", "3/4", ar1_boot, marginal,
                            "the draw given u raises it")
    episodic_oracle, episodic_boot, episodic_sac = (rng.normal(mu, 20.0, 3) for mu in (345.0, 100.0, 581.0))
    episodic = {**ar1, ("episodic_oracle", "Ant-v4"): map_cell(episodic_oracle),
                ("episodicboot_oracle", "Ant-v4"): map_cell(episodic_boot)}
    four = rows(episodic)
    assert len(four) == 10 and four[2].startswith("| episodic, executed (the env's own) | clean | 3/3 |")
    row, lo, hi = contrast("episodic less iid", "3/3/5/4", episodic_boot, episodic_oracle, boot, oracle,
                           "it does better under the episodic bias")
    assert four[4] == row and lo > 0
    lines = report_py.map_markdown({**episodic, ("iid_sac", "Ant-v4"): map_cell(sac),
                                    ("episodic_sac", "Ant-v4"): map_cell(episodic_sac)}, reps=50)
    row, lo, hi = contrast("episodic, noisy bootstrap", "3/3, iid 5/4", episodic_boot, episodic_sac, boot, sac,
                           "SAC gains more")
    assert next(line for line in lines if line.startswith("| episodic, noisy bootstrap | clean |")) == row and hi < 0
    episodic_marginal = rng.normal(10.0, 20.0, 2)
    five = rows({**episodic, ("episodicmargboot_oracle", "Ant-v4"): map_cell(episodic_marginal)})
    assert len(five) == 14 and five[3].startswith("| episodic, u' from the marginal | clean | 2/3 |")
    assert five[6] == pair("episodic, u' given u against from the marginal", "3/2", episodic_boot,
                           episodic_marginal, "the draw given u raises it")
    assert rows({("iid_oracle", "Ant-v4"): map_cell(oracle)}) == []


def test_difference_in_differences_and_its_table(tmp_path):
    """Test that the map's effect is (oracle - SAC) under memory noise minus the same under iid, that its interval
    is Welch's (centred on it, half-width t_0.975 standard errors at the Welch-Satterthwaite degrees of freedom),
    excludes 0 for a clear effect only and holds the true effect about 95% of the time even at 2 seeds a cell
    (where a percentile bootstrap holds it about 78% of the time), that the detectable effect is (t_0.975 + t_0.80)
    standard errors, and that the table names each verdict and compares a history cell with its confounder's SAC
    and oracle, also without the iid cells (then with no effect), and, where the method has its own iid cell, the
    same contrast of its gain over SAC."""
    from scipy import stats

    rng = np.random.default_rng(0)
    sac_m, oracle_m, sac_i, oracle_i = (rng.normal(mu, 1.0, 8) for mu in (0.0, 3.0, 0.0, 0.5))
    d, lo, hi, mde = report_py.did(sac_m, oracle_m, sac_i, oracle_i)
    expected = (oracle_m.mean() - sac_m.mean()) - (oracle_i.mean() - sac_i.mean())
    assert d == pytest.approx(expected) and lo < d < hi and lo > 0
    v = np.array([x.var(ddof=1) / 8 for x in (sac_m, oracle_m, sac_i, oracle_i)])
    df = v.sum() ** 2 / (v**2 / 7).sum()
    assert hi - d == pytest.approx(d - lo) and hi - d == pytest.approx(stats.t.ppf(0.975, df) * np.sqrt(v.sum()))
    assert mde == pytest.approx((stats.t.ppf(0.975, df) + stats.t.ppf(0.8, df)) * np.sqrt(v.sum()))
    _, lo0, hi0, _ = report_py.did(sac_m, sac_m + 0.5, sac_i, sac_i + 0.5)
    assert lo0 <= 0 <= hi0
    held = [lo <= 1.0 <= hi for lo, hi in (report_py.did(*rng.normal([0, 1, 0, 0], 1.0, (2, 4)).T)[1:3]
                                           for _ in range(400))]
    assert 0.93 <= np.mean(held) <= 1.0  # the true effect is 1.0; 2 seeds a cell
    assert np.isnan(report_py.did([1.0], [2.0, 3.0], [0.0, 1.0], [1.0, 2.0])[1])  # one seed: no interval

    cells = {("iid_sac", "Reacher-v4"): map_cell(sac_i), ("iid_oracle", "Reacher-v4"): map_cell(oracle_i),
             ("episodic_sac", "Reacher-v4"): map_cell(sac_m), ("episodic_oracle", "Reacher-v4"): map_cell(oracle_m),
             ("episodic_sac_h4", "Reacher-v4"): map_cell(oracle_m + 1.0)}
    md = "\n".join(report_py.map_markdown(cells, reps=200))
    row = next(line for line in md.splitlines() if line.startswith("| episodic | clean |"))
    assert f"{expected:+.2f} [" in row and row.endswith("oracle gains more |") and "| 8/8, iid 8/8 |" in row
    h4 = next(line for line in md.splitlines() if line.startswith("| episodic_sac_h4 |"))
    assert h4.count("1.00 [") >= 2  # above SAC and the oracle on every seed
    without_iid = "\n".join(report_py.map_markdown({k: c for k, c in cells.items() if not k[0].startswith("iid_")},
                                                    reps=200))
    assert "difference-in-differences" not in without_iid  # no control, no effect; the history row stays
    assert next(line for line in without_iid.splitlines() if line.startswith("| episodic_sac_h4 |")) == h4
    assert "gain over SAC" not in md  # no iid_sac_h4 cell: no control for the method's gain
    h4_iid = sac_i[:5] + 0.5  # fewer seeds than SAC's iid cell: the row counts each of the four cells
    gains = "\n".join(report_py.map_markdown({**cells, ("iid_sac_h4", "Reacher-v4"): map_cell(h4_iid)}, reps=200))
    row = next(line for line in gains.splitlines() if line.startswith("| sac_h4 | episodic | clean |"))
    gain = ((oracle_m + 1.0).mean() - sac_m.mean()) - (h4_iid.mean() - sac_i.mean())
    gaps = f"{(oracle_m + 1.0).mean() - sac_m.mean():+.2f} | {h4_iid.mean() - sac_i.mean():+.2f}"
    assert f"| 8/8, iid 8/5 | {gaps} | {gain:+.2f} [" in row
    assert row.endswith("sac_h4 gains more |")  # its gain over SAC about 4 under memory noise, 0.5 under iid
    one_seed = "\n".join(report_py.map_markdown({**cells, ("iid_sac", "Reacher-v4"): map_cell(sac_i[:1])}, reps=200))
    row = next(line for line in one_seed.splitlines() if line.startswith("| episodic | clean |"))
    assert row.endswith("(no interval) | n/a | a cell with one seed: a pilot, not resolved |")

    assert report_py.split_label("episodic_sac_h4") == ("episodic", "sac_h4")
    assert report_py.split_label("episodicboot_oracle") == ("episodicboot", "oracle")
    assert report_py.split_label("episodicmargboot_oracle") == ("episodicmargboot", "oracle")
    assert report_py.split_label("rho0.8_g0.9_dosac_buffer") == ("rho0.8_g0.9", "dosac_buffer")
    assert report_py.split_label("sac_paper_hp") == (None, "sac_paper_hp")
    assert report_py.method_color("iid_oracle") == report_py.method_color("rho0.5_g0_sac_qexec")  # one colour
    assert report_py.map_plot(cells, tmp_path) == ["map_returns.png"] and (tmp_path / "map_returns.png").is_file()
    import matplotlib.pyplot as plt  # after map_plot chose the Agg backend

    one_env = plt.imread(tmp_path / "map_returns.png").shape
    (tmp_path / "two").mkdir()  # a row of panels per env, also for an env without the iid control
    report_py.map_plot({**cells, ("episodic_sac", "Hopper-v4"): map_cell(sac_m)}, tmp_path / "two")
    two_envs = plt.imread(tmp_path / "two" / "map_returns.png").shape
    assert two_envs[0] > 1.8 * one_env[0] and two_envs[1] == one_env[1]


def noise_cost_cli(*flags, timeout=300):
    """benchmark/noise_cost.py run as a user runs it, its output captured."""
    return subprocess.run([sys.executable, str(ROOT / "benchmark" / "noise_cost.py"), *flags], capture_output=True,
                          text=True, timeout=timeout, check=False)


def test_noise_cost_measures_the_control_cost_of_the_zero_action_under_the_noise():
    """Test that benchmark/noise_cost.py charges the env's control cost on what the zero action executes: nothing
    without noise (Ant-v4 stands for 1000 steps, a healthy reward of 1 a step, and earns nearly nothing else); under
    iid noise of std 0.1 Ant's 0.5 |u|^2 on 8 actuators, 4 std^2 = 0.04 a step (clipping is negligible there); at
    std 0.5, where clipping at 1 bites, 4 E[min(u^2, 1)] = 0.92; no healthy reward where the task pays none
    (HalfCheetah-v4); that the three parts of an episode's reward a step, healthy less cost plus the rest, add up to
    its return over its length; and that an env without a control cost or an unknown id is one error line, its
    last, and a non-zero exit."""
    import confounding

    clean = noise_cost_py.noise_cost("Ant-v4", confounding.Confounder("none"), episodes=1)
    assert clean["cost_per_step"] == 0.0 and clean["healthy_per_step"] == 1.0 and clean["length"] == 1000
    small = noise_cost_py.noise_cost("Ant-v4", confounding.Confounder("iid", std=0.1), episodes=1)
    assert small["cost_per_step"] == pytest.approx(0.04, abs=0.002)  # about 3 standard errors over 8000 draws
    big = noise_cost_py.noise_cost("Ant-v4", confounding.Confounder("iid", std=0.5), episodes=5)
    assert big["cost_per_step"] == pytest.approx(0.9205, abs=0.04) and big["length"] < 1000
    cheetah = noise_cost_py.noise_cost("HalfCheetah-v4", confounding.Confounder("iid", std=0.1), episodes=1)
    assert np.isnan(cheetah["healthy_per_step"]) and cheetah["cost_per_step"] == pytest.approx(0.006, abs=0.001)
    assert abs(clean["rest_per_step"]) < 0.01 and small["rest_per_step"] != 0.0
    for one, healthy in ((clean, 1.0), (small, 1.0), (cheetah, 0.0)):  # one episode each: the parts add up
        parts = healthy - one["cost_per_step"] + one["rest_per_step"]
        assert one["return"] / one["length"] == pytest.approx(parts, rel=1e-6)  # the cost of float32 actions
    for env_id in ("Reacher-v4", "Foo-v0"):
        out = noise_cost_cli("--env-id", env_id, "--stds", "0.5", "--episodes", "1", timeout=120)
        lines = [line for line in out.stderr.splitlines() if line.strip()]  # gymnasium warns of v4 ids first
        assert out.returncode != 0 and "Traceback" not in out.stderr, (env_id, lines)
        assert [line for line in lines if line.startswith("noise_cost.py: ")] == lines[-1:], (env_id, lines)


def test_noise_cost_lean_is_the_share_of_the_noise_the_action_cancels(monkeypatch):
    """Test that benchmark/noise_cost.py's lean is -sum(a . u) / sum(u . u): under the episodic bias (std 0.3, so
    -u stays inside the box), 1 for a policy that sends -u (read off the env's wrapper, which no agent can), 0.5 for
    one that sends -u / 2 and -1 for one that sends u, 0 for the zero action, nan without noise."""
    import confounding

    made, real = [], confounding.make
    monkeypatch.setattr(noise_cost_py.confounding, "make", lambda *a, **k: made.append(real(*a, **k)) or made[-1])

    def sends(share):
        return lambda obs: -share * np.asarray(made[-1].get_wrapper_attr("u"))[None]

    bias = confounding.Confounder("episodic", std=0.3)
    leans = [noise_cost_py.noise_cost("Ant-v4", bias, episodes=2, policy=sends(k))["lean"] for k in (1.0, 0.5, -1.0)]
    assert leans == pytest.approx([1.0, 0.5, -1.0], abs=1e-6)
    assert noise_cost_py.noise_cost("Ant-v4", bias, episodes=2)["lean"] == 0.0
    assert np.isnan(noise_cost_py.noise_cost("Ant-v4", confounding.Confounder("none"), episodes=1)["lean"])


def test_noise_cost_of_a_saved_policy_repeats_its_runs_clean_evaluation(tmp_path):
    """Test that benchmark/noise_cost.py --run measures a saved SAC actor (trained with the noise's control cost
    refunded) over the run's own evaluation episodes: its clean return there is the run's clean evaluation, the
    episodes and seeds the run's; the zero action's figures are not what it reports; that a run trained with
    --history (its empty past padded as a still one, read by a GRU) is measured with its past, its clean return its
    run's again; and that a run without a saved model is one error line and a non-zero exit."""
    import confounding

    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Ant-v4",
               "--confounder-std", "0.5", "--confounder-ctrl-cost", "nominal", "--eval-episodes", "2", "--save-model",
               "--run-name", "agent", cwd=tmp_path)
    run = tmp_path / "runs" / "agent"
    policy, summary = noise_cost_py.load_policy(run)
    clean = summary["eval"]["clean"]
    assert summary["eval"]["train_confounder"]["ctrl_cost"] == "nominal"
    assert summary["eval"]["confounder"]["ctrl_cost"] == "executed"  # the evaluation scores the env's own reward
    seed = summary["args"]["seed"] + 10_000  # experiment.EVAL_SEED_OFFSET
    ours = noise_cost_py.noise_cost("Ant-v4", confounding.Confounder("none"), 2, seed, policy)
    assert ours["return"] == pytest.approx(clean["mean"], abs=1e-6) and ours["length"] == np.mean(clean["lengths"])
    assert ours["cost_per_step"] > 0.0  # the policy's own actions, not the zero action's nothing
    out = noise_cost_cli("--run", str(run), "--stds", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"(its clean evaluation: {clean['mean']:.1f}) under iid noise, 2 episodes (reset seeds {seed}-{seed + 1})" \
        in out.stdout
    assert (f"| {ours['cost_per_step']:.3f} | 1.000 | {ours['rest_per_step']:.3f} | nan | {ours['length']:.0f} | "
            f"{ours['return']:.1f} |") in out.stdout
    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Ant-v4", "--history",
               "1", "--history-pad", "reset", "--history-gru", "8", "--confounder", "episodic", "--confounder-std", "0.5",
               "--eval-episodes", "1", "--eval-confounder-stds", "--save-model", "--run-name", "memory", cwd=tmp_path)
    memory = tmp_path / "runs" / "memory"
    out = noise_cost_cli("--run", str(memory), "--confounder", "episodic", "--stds", "0", "0.5")
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads((memory / "summary.json").read_text())
    clean, confounded = (summary["eval"][k] for k in ("clean", "confounded"))
    rows = [line.split(" | ") for line in out.stdout.splitlines() if line.startswith(("| 0 |", "| 0.5 |"))]
    assert [float(r[-1].rstrip(" |")) for r in rows] == [round(clean["mean"], 1), round(confounded["mean"], 1)]
    assert [float(r[-2]) for r in rows] == [np.mean(clean["lengths"]), np.mean(confounded["lengths"])]
    bare = tmp_path / "bare"  # a run's summary without its model
    bare.mkdir()
    (bare / "summary.json").write_text((run / "summary.json").read_text())
    out = noise_cost_cli("--run", str(bare))
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("noise_cost.py: ")


def direct_return_to_go(reward, cost, length, gamma, horizon=None):
    """The mean over t of an episode's soft return-to-go, summed step by step: r on every step, the entropy cost c on
    every step after the first, to the end (or to ``horizon`` steps for an episode that goes on)."""
    total = 0.0
    for t in range(length):
        steps = horizon if horizon else length - t
        total += sum(gamma**k * reward for k in range(steps)) - sum(gamma**k * cost for k in range(1, steps))
    return total / length


def test_critic_value_return_to_go_is_the_discounted_sum_to_the_episode_end():
    assert critic_value_py.soft_return_to_go(-0.5, 0.3, 7, 0.9, cut=False) == pytest.approx(
        direct_return_to_go(-0.5, 0.3, 7, 0.9))
    # a cut episode goes on for ever: the sum over a long horizon, from every step alike
    assert critic_value_py.soft_return_to_go(0.7, 0.2, 5, 0.9, cut=True) == pytest.approx(
        direct_return_to_go(0.7, 0.2, 5, 0.9, horizon=400))


def test_critic_value_reads_the_window_of_a_runs_events(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(tmp_path))
    for step in range(100, 1100, 100):  # the critic's value and alpha as the scripts log them, every 100 steps
        inside = 200 <= step <= 800
        writer.add_scalar("losses/qf1_values", 10.0 if inside else 99.0, step)
        writer.add_scalar("losses/alpha", 0.1, step)
        writer.add_scalar("losses/alpha_loss", -0.1 * (2.5 - 1), step)  # log pi 2.5, |A| = 1
    for step, ret, length in [(150, 500.0, 10), (400, -25.0, 50), (700, 40.0, 200), (900, 700.0, 10)]:
        writer.add_scalar("charts/episodic_return", ret, step)
        writer.add_scalar("charts/episodic_length", length, step)
    writer.close()
    got = critic_value_py.critic_gap(tmp_path, (200, 800), 0.99, act_dim=1, max_steps=200)
    # the two episodes that ended in the window: one ended at 50 steps, one was cut at the limit of 200
    mc = (direct_return_to_go(-0.5, 0.25, 50, 0.99) + direct_return_to_go(0.2, 0.25, 200, 0.99, horizon=3000)) / 2
    assert got["q"] == pytest.approx(10.0) and got["mc"] == pytest.approx(mc, rel=1e-4)
    assert got["gap"] == pytest.approx(10.0 - mc, rel=1e-4)
    with pytest.raises(ValueError, match="no charts/episodic_return between steps 1000 and 1100"):
        critic_value_py.critic_gap(tmp_path, (1000, 1100), 0.99, act_dim=1, max_steps=200)


def test_critic_value_of_a_sac_run_and_its_bad_input(tmp_path):
    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "Pendulum-v1",
               "--exp-name", "tiny", cwd=tmp_path)
    cli = [sys.executable, str(ROOT / "benchmark" / "critic_value.py"), str(tmp_path / "runs"), "--env-id",
           "Pendulum-v1", "--window", "0", "500"]
    out = subprocess.run([*cli, "--cells", "tiny"], check=False, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    run = next((tmp_path / "runs").iterdir())
    got = critic_value_py.critic_gap(run, (0, 500), 0.99, act_dim=1, max_steps=200)
    row = f"| tiny | 1 | {got['q']:.1f} | {got['mc']:.1f} | {got['gap']:+.1f} (one seed: no interval) | {got['gap']:+.0f} |"
    assert row in out.stdout
    for flags, message in [(["--cells", "other"], "no finished run of other on Pendulum-v1"),
                           (["--cells", "tiny", "--window", "600", "700"], "no losses/qf1_values between steps 600"),
                           (["--cells", "tiny", "--env-id", "Nope-v0"], "unknown env id 'Nope-v0'")]:
        out = subprocess.run([*cli, *flags], check=False, capture_output=True, text=True, timeout=300)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        assert out.stderr.strip().splitlines()[-1].startswith("critic_value.py: ") and message in out.stderr


def test_critic_value_soft_returns_are_the_critic_targets_sum():
    rng = np.random.default_rng(0)
    rewards, log_pis, alpha, gamma = rng.normal(size=9), rng.normal(size=9), 0.3, 0.9
    direct = [sum(gamma**k * rewards[t + k] for k in range(9 - t))
              - alpha * sum(gamma**k * log_pis[t + k] for k in range(1, 9 - t)) for t in range(9)]
    assert critic_value_py.soft_returns(rewards, log_pis, alpha, gamma) == pytest.approx(direct)


def test_critic_value_run_sets_a_saved_critic_against_its_own_episodes(tmp_path):
    import torch

    run_script("sac_continuous_action.py", *TINY_FLAGS["sac_continuous_action.py"], "--env-id", "InvertedPendulum-v4",
               "--no-autotune", "--alpha", "0", "--confounder", "episodic", "--confounder-std", "0.5",
               "--save-model", "--run-name", "saved", cwd=tmp_path)
    run = tmp_path / "runs" / "saved"
    model = next(run.glob("*.cleanrl_model"))
    actor, qf1, qf2 = torch.load(model, weights_only=True)
    qf1["fc3.weight"].zero_(), qf1["fc3.bias"].fill_(3.0)  # a critic that says 3 everywhere
    torch.save((actor, qf1, qf2), model)
    got = critic_value_py.rollout_gap(run, episodes=3, seed=50)
    # InvertedPendulum pays 1 a step and this policy falls long before the limit: with alpha 0 the return-to-go
    # of step t of an episode of L steps is sum_{k < L - t} gamma^k
    assert all(length < 1000 for length in got["lengths"]) and got["steps"] == sum(got["lengths"])
    g = np.mean([(1 - 0.99 ** (length - t)) / (1 - 0.99) for length in got["lengths"] for t in range(length)])
    assert got["q"] == pytest.approx(3.0) and got["g"] == pytest.approx(g) and got["gap"] == pytest.approx(3.0 - g)
    assert got == critic_value_py.rollout_gap(run, episodes=3, seed=50)  # the same seed, the same episodes
    cli = [sys.executable, str(ROOT / "benchmark" / "critic_value.py")]
    out = subprocess.run([*cli, "--run", str(run), "--episodes", "3", "--seed", "50"], check=False,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"| 3.0 | {g:.1f} | {3.0 - g:+.1f} |" in out.stdout
    (tmp_path / "bare").mkdir()  # a run's summary without its model
    (tmp_path / "bare" / "summary.json").write_text((run / "summary.json").read_text())
    oracle = tmp_path / "oracle"  # the same run as if its critic took the executed action
    shutil.copytree(run, oracle)
    summary = json.loads((oracle / "summary.json").read_text())
    summary["args"]["critic_action"] = "executed"
    (oracle / "summary.json").write_text(json.dumps(summary))
    for flags, message in [(["--run", str(tmp_path / "bare")], "has no .cleanrl_model"),
                           (["--run", str(oracle)], "its critic takes the executed action"),
                           (["--run", str(run), "--episodes", "0"], "--episodes must be >= 1"),
                           (["--env-id", "Ant-v4"], "give folders, --env-id and --cells")]:
        out = subprocess.run([*cli, *flags], check=False, capture_output=True, text=True, timeout=300)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        assert out.stderr.strip().splitlines()[-1].startswith("critic_value.py: ") and message in out.stderr
