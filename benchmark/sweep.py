"""Sweeps algorithms x env ids x seeds, locally (N one-thread runs at a time) or as one SLURM job array.

Each run lands in runs/{name}/{env_id}__{algo}__{seed}/ with a log in runs/{name}/logs/. A run whose summary.json
exists is skipped and an unfinished one resumes from its checkpoint, so a stopped sweep restarts where it was; a
failed run does not stop the others, and the sweep exits non-zero naming the failures. Named experiments reproduce the paper's protocol (Tables 1-2, the appendix
tables, Fig. 4) at its budget, or at --total-timesteps.
"""
import argparse
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALGOS = {name: f"{name}_continuous_action.py" for name in ("dosac", "sac", "ace", "td3", "ddpg", "ppo", "rpo")}
PRECISION_ALGOS = {"dosac", "sac", "ace", "td3", "ddpg"}  # the scripts with --precision (experiment.PrecisionArgs)
PAPER_ENVS = ["Ant-v4", "Humanoid-v4", "Walker2d-v4", "LunarLanderContinuous-v3"]
EXPERIMENTS = {
    "custom": "no flags of its own: the algorithms' defaults and what follows --",
    "paper-confounded": "trained with iid confounders, evaluated clean and confounded (paper Tables 1-2)",
    "paper-clean": "trained clean, evaluated clean and with iid confounders (paper appendix tables)",
    "paper-sensitivity": "trained confounded, evaluated over the noise scales of the paper's Fig. 4",
    "confounded-lq": "ConfoundedLQ-v0 (sigma 0.5): every method and z source at rho 0.8, controls at rho 0, and "
                     "gamma 0.9; its own cells (--algos and --env-ids do not apply; --cells picks some)",
    "mujoco-memory": "Hopper-v4 under ar1 (rho 0.8; std by --confounder-std after --, default 0.5): SAC, DoSAC paper "
                     "mode, DoSAC buffer with the executed backdoor action, SAC with --critic-action executed and "
                     "iv, all at width 256 and equal learning rates, and SAC trained clean; 100k steps",
    "equal-hp": "Walker2d-v4 under the paper's iid std 1.0, evaluated clean, confounded and over Fig. 4's stds: SAC at "
                "CleanRL's defaults, SAC at the paper's (512, lr 1e-3), DoSAC at its defaults; 100k steps",
    "mujoco-map": "where confounding changes what SAC learns (issue 25): per env of --env-ids (default Reacher-v4), "
                  "SAC and the executed-action oracle under iid, ar1 rho 0.95 and episodic std 0.5, SAC with "
                  "--history 1 / 4 / 16, DoSAC paper mode at SAC's width and learning rates and at its own defaults, "
                  "and --critic-action iv; width 256, fp32, 20 evaluation episodes; Reacher 20k steps, others 100k",
    "bf16-parity": "--precision fp32 against bf16, trained clean: SAC (width 256) on Hopper-v4 and HalfCheetah-v4 at "
                   "50k steps, DoSAC (its width 512) on Hopper-v4 at 30k; the report pairs each seed's two runs",
}
LQ_ID = "ConfoundedLQ-v0"
LQ_BUDGET = 12_000
MUJOCO_BUDGET = 100_000
LQ_FLAGS = ["--confounder-std", "0.5", "--hidden-dim", "64", "--policy-lr", "1e-3",
            "--q-lr", "1e-3", "--learning-starts", "1000", "--eval-frequency", "2000", "--eval-episodes", "10"]


def lq_cells():
    """The confounded-lq experiment's cells: {label: (env_id, algo, flags)}; the label is the run's --exp-name, so
    that the report keeps each one apart. On ConfoundedLQ-v0, iid is rho = 0 (the same process), so rho 0 is the
    control."""
    methods = {
        "sac": ("sac", []),
        "dosac": ("dosac", []),  # paper mode: recon_self, K = 0
        "dosac_shuffled": ("dosac", ["--z-source", "recon_shuffled"]),
        "dosac_buffer": ("dosac", ["--z-source", "buffer"]),
        "dosac_buffer_k4": ("dosac", ["--z-source", "buffer", "--n-pseudo-past", "4"]),
        "dosac_buffer_bdexec": ("dosac", ["--z-source", "buffer", "--backdoor-action", "executed"]),
        "sac_qexec": ("sac", ["--critic-action", "executed"]),
        "dosac_qexec": ("dosac", ["--critic-action", "executed"]),
        "sac_qiv": ("sac", ["--critic-action", "iv"]),  # the executed action estimated, u hidden (instruments.py)
        "dosac_qiv": ("dosac", ["--critic-action", "iv"]),
        "sac_h1": ("sac", ["--history", "1"]),  # the agent's own last transition(s) observed, u hidden (issue 25)
        "sac_h4": ("sac", ["--history", "4"]),
        "sac_h1_model": ("sac", ["--history", "1", "--model-loss", "1"]),  # and a next-state head on the critics
        "sac_h1_model_reset": ("sac", ["--history", "1", "--model-loss", "1", "--history-pad", "reset"]),  # still past
    }
    ar1 = ["--confounder", "ar1", "--confounder-rho"]
    settings = {  # label: (confounder flags, gamma, methods)
        "rho0.8_g0": ([*ar1, "0.8"], "0", list(methods)),
        "rho0_g0": ([*ar1, "0.0"], "0", ["sac", "dosac", "sac_qexec"]),
        "rho0.8_g0.9": ([*ar1, "0.8"], "0.9", ["sac", "dosac", "dosac_buffer_bdexec", "sac_qexec"]),
        "rho0.5_g0": ([*ar1, "0.5"], "0", ["sac", "dosac", "sac_qexec", "sac_qiv", "dosac_qiv"]),
        "episodic_g0": (["--confounder", "episodic"], "0", ["sac", "dosac", "sac_qexec", "sac_qiv", "dosac_qiv",
                                                             "sac_h1", "sac_h4", "sac_h1_model",
                                                             "sac_h1_model_reset"]),
    }
    cells = {}
    for setting, (confounder, gamma, names) in settings.items():
        for m in names:
            algo, flags = methods[m]
            cells[f"{setting}_{m}"] = (LQ_ID, algo, [*LQ_FLAGS, *confounder, "--gamma", gamma, *flags])
    return cells


def mujoco_memory_cells():
    """Hopper-v4 under an AR(1) confounder: only the method differs (width 256, policy lr 3e-4, q lr 1e-3)."""
    same = ["--hidden-dim", "256", "--policy-lr", "3e-4", "--q-lr", "1e-3"]
    ar1 = ["--confounder", "ar1", "--confounder-rho", "0.8", "--confounder-std", "0.5"]
    return {"sac": ("Hopper-v4", "sac", [*same, *ar1]),
            "dosac": ("Hopper-v4", "dosac", [*same, *ar1]),
            "dosac_buffer_bdexec": ("Hopper-v4", "dosac", [*same, *ar1, "--z-source", "buffer", "--backdoor-action",
                                                           "executed"]),
            "sac_qexec": ("Hopper-v4", "sac", [*same, *ar1, "--critic-action", "executed"]),
            "sac_qiv": ("Hopper-v4", "sac", [*same, *ar1, "--critic-action", "iv"]),
            "sac_trained_clean": ("Hopper-v4", "sac", [*same, "--confounder", "none", "--eval-confounder", "ar1",
                                                       "--eval-confounder-rho", "0.8", "--eval-confounder-std", "0.5"])}


def equal_hp_cells():
    """Walker2d-v4, the paper's iid std 1.0 and Fig. 4's sweep: is DoSAC's lead its method or its hyper-parameters?"""
    paper = ["--confounder", "iid", "--confounder-std", "1.0", "--eval-confounder-stds",
             *map(str, paper_levels("Walker2d-v4"))]
    return {"sac": ("Walker2d-v4", "sac", paper),
            "sac_paper_hp": ("Walker2d-v4", "sac", [*paper, "--hidden-dim", "512", "--policy-lr", "1e-3",
                                                    "--q-lr", "1e-3"]),
            "dosac": ("Walker2d-v4", "dosac", paper)}


MAP_CONFOUNDERS = {"iid": ["--confounder", "iid"], "ar1": ["--confounder", "ar1", "--confounder-rho", "0.95"],
                   "episodic": ["--confounder", "episodic"], "iidinnov": ["--confounder", "iid"],
                   "none": ["--confounder", "none"],
                   "iidrefund": ["--confounder", "iid", "--confounder-ctrl-cost", "nominal"],
                   "iidmean": ["--confounder", "iid", "--confounder-ctrl-cost", "mean"],
                   "iidexpected": ["--confounder", "iid", "--confounder-ctrl-cost", "expected"],
                   "iidboot": ["--confounder", "iid", "--bootstrap-noise"],
                   "iidmeanboot": ["--confounder", "iid", "--confounder-ctrl-cost", "mean", "--bootstrap-noise"],
                   "ar1boot": ["--confounder", "ar1", "--confounder-rho", "0.95", "--bootstrap-noise"],
                   "ar1margboot": ["--confounder", "ar1", "--confounder-rho", "0.95", "--bootstrap-noise",
                                   "--bootstrap-marginal"],
                   "episodicboot": ["--confounder", "episodic", "--bootstrap-noise"],
                   "episodicmargboot": ["--confounder", "episodic", "--bootstrap-noise", "--bootstrap-marginal"]}
# iidinnov: iid noise at the std of AR(1) rho 0.95's innovation, 0.5 sqrt(1 - 0.95^2), the part of u that no past
# reveals; SAC and the oracle only, to test the residual-share account's scaling (docs/results.md, Reacher)
MAP_STDS = {"iidinnov": round(0.5 * math.sqrt(1 - 0.95**2), 4)}  # every other confounder: std 0.5
# none: SAC trained without noise, the reference for what training under each noise costs (its evaluation under
# noise is the appendix protocol's iid at std 0.5); its oracle would be SAC itself; none_sac_h1: the same with
# --history 1, what the past's inputs cost where there is no noise to infer (docs/results.md, Ant)
# iidrefund: iid noise with the env's control cost charged on the nominal action (the noise's own cost refunded),
# SAC and the oracle, on Ant-v4 only: there the noise alone costs 0.9 a step against a healthy reward of 1
# (docs/results.md, Ant); Reacher has no control_cost to move, Hopper's and Walker2d's weights are 1e-3
# iidmean: the same noise on the env's own cost plus the noise's mean cost as a constant a step, a refund that the
# oracle's critic (on a + u) can see, where iidrefund's cost on a is one it cannot
# iidexpected: the cost on the nominal action plus that constant, the env's cost on average: for SAC without the
# randomness u adds to its reward, for the oracle (whose critic does not see a) with randomness its view lacked
# iidboot, iidmeanboot: the oracle bootstrapping at pi(s') plus a fresh draw of the noise (--bootstrap-noise), on the
# env's own cost and with its mean refunded: does the noise-free bootstrap shield the oracle from the mean cost?
# ar1boot: the same under AR(1), its next noise drawn given this step's u: is the shielding the same under both noises,
# as the map's difference-in-differences assumes?
# ar1margboot: the same with u' from the noise's marginal, as if it were iid: is what ar1boot gains under the noise
# its draw's dependence on this step's u?
# episodicboot: the same under the episodic bias, where the next noise is this one (u' = u): does the draw given u
# keep the oracle's return under the bias, where the noise persists longest? episodicmargboot: its control, u' from
# the marginal
MAP_ONLY = {"iidinnov": ("sac", "oracle"), "none": ("sac", "sac_h1"), "iidrefund": ("sac", "oracle"),
            "iidmean": ("sac", "oracle"), "iidexpected": ("sac", "oracle"), "iidboot": ("oracle",),
            "iidmeanboot": ("oracle",), "ar1boot": ("oracle",), "ar1margboot": ("oracle",),
            "episodicboot": ("oracle",), "episodicmargboot": ("oracle",)}  # only some methods
# on some envs only; every other confounder on each of --env-ids
MAP_ENVS = {c: ("Ant-v4",) for c in ("iidrefund", "iidmean", "iidexpected", "iidmeanboot", "ar1boot", "ar1margboot",
                                          "episodicboot", "episodicmargboot")}
# iidboot also on HalfCheetah-v4, the control: without termination the mean cost cannot change what surviving is worth
MAP_ENVS["iidboot"] = ("Ant-v4", "HalfCheetah-v4")
MAP_BUDGETS = {"Reacher-v4": 20_000}  # quiet and fast; every other env MUJOCO_BUDGET


def mujoco_map_cells():
    """The map of issue 25: the effect of confounding is the oracle-minus-SAC gap under a confounder with memory
    minus the same gap under iid noise of the same std (report.py's difference-in-differences). The env of each cell
    is None or the tuple of MAP_ENVS: the sweep runs it on each of --env-ids (those in the tuple), with MAP_BUDGETS'
    budget."""
    def same(c):
        return ["--hidden-dim", "256", "--policy-lr", "3e-4", "--q-lr", "1e-3", "--confounder-std",
                str(MAP_STDS.get(c, 0.5)), "--eval-episodes", "20", "--eval-frequency", "5000"]

    methods = {"sac": ("sac", []), "oracle": ("sac", ["--critic-action", "executed"]),
               "sac_h1": ("sac", ["--history", "1"]), "sac_h4": ("sac", ["--history", "4"]),
               "sac_h16": ("sac", ["--history", "16"]), "sac_qiv": ("sac", ["--critic-action", "iv"]),
               "sac_h16_gru": ("sac", ["--history", "16", "--history-gru", "32"]),  # the same past, one GRU's weights
               "sac_h16_gru_model_reset": ("sac", ["--history", "16", "--history-gru", "32", "--model-loss", "1",
                                                   "--history-pad", "reset"]),
               "sac_h1_model": ("sac", ["--history", "1", "--model-loss", "1"]),  # untuned weight 1
               "sac_h1_model_reset": ("sac", ["--history", "1", "--model-loss", "1", "--history-pad", "reset"]),
               "dosac": ("dosac", []),  # paper mode at SAC's width and learning rates (same)
               "dosac_own": ("dosac", ["--hidden-dim", "512", "--policy-lr", "1e-3", "--q-lr", "1e-3"])}
    return {f"{c}_{m}": (MAP_ENVS.get(c), algo, [*same(c), *MAP_CONFOUNDERS[c], *flags])
            for c in MAP_CONFOUNDERS for m, (algo, flags) in methods.items() if m in MAP_ONLY.get(c, methods)}


def bf16_parity_cells():
    """Does bf16 change learning? Each cell in both precisions, same seeds (so the same initial weights and random
    phase), a budget of its own (the fourth element), evaluated every 5k steps, checkpointed every 10k."""
    flags = ["--confounder", "none", "--eval-frequency", "5000", "--checkpoint-frequency", "10000"]
    base = {"sac": ("Hopper-v4", "sac", 50_000), "sac_halfcheetah": ("HalfCheetah-v4", "sac", 50_000),
            "dosac512": ("Hopper-v4", "dosac", 30_000)}  # DoSAC at its default width, 512
    return {f"{name}_{precision}": (env_id, algo, [*flags, "--precision", precision], budget)
            for name, (env_id, algo, budget) in base.items() for precision in ("fp32", "bf16")}


CELLS = {"confounded-lq": lq_cells, "mujoco-memory": mujoco_memory_cells, "equal-hp": equal_hp_cells,
         "bf16-parity": bf16_parity_cells, "mujoco-map": mujoco_map_cells}
CELL_BUDGETS = {"confounded-lq": LQ_BUDGET, "mujoco-memory": MUJOCO_BUDGET, "equal-hp": MUJOCO_BUDGET}


def paper_std(env_id):
    """The paper's confounder std: 0.2 for LunarLander, 1.0 for the MuJoCo tasks (paper Table 3)."""
    return 0.2 if "LunarLander" in env_id else 1.0


def paper_budget(env_id):
    return 1_000_000 if "LunarLander" in env_id else 2_000_000


def paper_levels(env_id):
    """Fig. 4's noise scales: 0.1 ... 0.7 for LunarLander, 0.3 ... 2.4 for MuJoCo."""
    return [round(0.1 * i, 1) for i in range(1, 8)] if "LunarLander" in env_id else [round(0.3 * i, 1) for i in range(1, 9)]


def experiment_flags(experiment, env_id, total_timesteps):
    flags = []
    if experiment != "custom" or total_timesteps:
        flags += ["--total-timesteps", str(total_timesteps or paper_budget(env_id))]
    std = str(paper_std(env_id))
    if experiment in ("paper-confounded", "paper-sensitivity"):
        flags += ["--confounder", "iid", "--confounder-mean", "0", "--confounder-std", std]
    if experiment == "paper-clean":
        flags += ["--confounder", "none", "--eval-confounder", "iid", "--eval-confounder-std", std]
    if experiment == "paper-sensitivity":
        flags += ["--eval-confounder-stds", *map(str, paper_levels(env_id))]
    return flags


def pinned_precision(experiment, algo, flags):
    """A named experiment's runs are fp32 unless its cell says otherwise: its committed runs were, before SAC's
    default became --precision auto, and a resumed or added seed must match them on any machine."""
    return ["--precision", "fp32"] if experiment != "custom" and algo in PRECISION_ALGOS and "--precision" not in flags \
        else []


def plan(args):
    """The runs of the sweep: (run_name, log path, command) for each algorithm x env x seed, or for each seed x
    cell of an experiment with cells of its own."""
    runs = []
    if args.experiment in CELLS:  # seed-major: a sweep stopped early has whole seeds of every cell
        cells = [(label, cell) for label, cell in CELLS[args.experiment]().items() if not args.cells or label in args.cells]
        # a cell without an env runs on each of --env-ids (mujoco-map), one with a tuple on those of them in it, at
        # its env's budget
        cells = [(label, (e, *rest)) for label, (env_id, *rest) in cells
                 for e in ([env_id] if isinstance(env_id, str) else
                           [x for x in args.env_ids if env_id is None or x in env_id])]
        for seed in args.seeds:
            for label, (env_id, algo, flags, *own_budget) in cells:  # a cell may carry its own budget
                run_name = f"{args.name}/{env_id}__{label}__{seed}"
                budget = args.total_timesteps or (own_budget[0] if own_budget else CELL_BUDGETS.get(
                    args.experiment, MAP_BUDGETS.get(env_id, MUJOCO_BUDGET)))
                cmd = [args.python, str(ROOT / ALGOS[algo]), "--env-id", env_id, "--seed", str(seed), "--exp-name",
                       label, "--run-name", run_name, "--total-timesteps", str(budget), *flags, *args.extra]
                cmd += pinned_precision(args.experiment, algo, cmd)
                runs.append((run_name, Path("runs") / args.name / "logs" / f"{env_id}__{label}__{seed}.log", cmd))
        return runs
    for env_id in args.env_ids:
        for algo in args.algos:
            for seed in args.seeds:
                run_name = f"{args.name}/{env_id}__{algo}__{seed}"
                cmd = [args.python, str(ROOT / ALGOS[algo]), "--env-id", env_id, "--seed", str(seed),
                       "--exp-name", algo, "--run-name", run_name,
                       *experiment_flags(args.experiment, env_id, args.total_timesteps), *args.extra]
                cmd += pinned_precision(args.experiment, algo, cmd)
                runs.append((run_name, Path("runs") / args.name / "logs" / f"{env_id}__{algo}__{seed}.log", cmd))
    return runs


def is_done(run_name):
    return (Path("runs") / run_name / "summary.json").is_file()


def clear_unresumable(run_name):
    """An unfinished attempt without a checkpoint starts afresh (rather than mix two runs' events); one with a
    checkpoint is left for the script to resume."""
    run_dir = Path("runs") / run_name
    if run_dir.exists() and not (run_dir / "checkpoint.pt.sum").exists() and not (run_dir / "checkpoint.prev.pt.sum").exists():
        shutil.rmtree(run_dir)


def run_local(run, env):
    run_name, log, cmd = run
    clear_unresumable(run_name)
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with open(log, "a") as f:  # appended: a resumed run's log follows its interrupted part
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    return run_name, rc, time.time() - start


def local(args, todo):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    failed = []
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        for i, (run_name, rc, seconds) in enumerate(pool.map(lambda r: run_local(r, env), todo), 1):
            ok = rc == 0 and is_done(run_name)
            print(f"[{i}/{len(todo)}] {'ok' if ok else f'FAILED (exit {rc})'} {run_name} ({seconds:.0f} s)", flush=True)
            if not ok:
                failed.append(run_name)
    return failed


def render_slurm(args, todo):
    template = (ROOT / "benchmark" / "slurm_template.sbatch").read_text()
    extra = [f"#SBATCH --partition={args.partition}"] if args.partition else []
    extra += [f"#SBATCH --mem={args.mem}"] if args.mem else []
    commands = [shlex.quote(f"{shlex.join(cmd)} >> {shlex.quote(str(log))} 2>&1") for _, log, cmd in todo]
    fill = {
        "job_name": args.name.replace("/", "_"),
        "array": f"0-{len(todo) - 1}%{args.concurrency or args.workers}",
        "cpus_per_task": str(args.cpus_per_task),
        "time": args.time,
        "log_dir": str(Path.cwd() / "runs" / args.name / "logs"),
        "extra_sbatch": "\n".join(extra),
        "n_runs": str(len(todo)),
        "concurrency": str(args.concurrency or args.workers),
        "workdir": shlex.quote(str(Path.cwd())),
        "commands": "\n".join(f"  {c}" for c in commands),
    }
    for key, value in fill.items():
        template = template.replace("{{" + key + "}}", value)
    return template


def slurm(args, todo):
    script = render_slurm(args, todo)
    if args.dry_run:
        print(script)
        return []
    path = Path("runs") / args.name / "sweep.sbatch"
    (path.parent / "logs").mkdir(parents=True, exist_ok=True)
    for run_name, _, _ in todo:  # as locally: unfinished attempts resume, or start afresh without a checkpoint
        clear_unresumable(run_name)
    path.write_text(script)
    cmd = ["sbatch", "--parsable", *(["--wait"] if args.wait else []), str(path)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    job_id = proc.stdout.strip().split(";")[0]
    if job_id:
        print(f"submitted job array {job_id} ({len(todo)} runs): {path}", flush=True)
    if proc.returncode != 0 and not args.wait or not job_id:
        detail = " | ".join((proc.stderr.strip() or proc.stdout.strip()).splitlines())
        fail(f"sbatch failed (exit {proc.returncode}): {detail}")
    return [run_name for run_name, _, _ in todo if not is_done(run_name)] if args.wait else []


def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        fail(f"{message} (see ./benchmark.sh --help)")


def parse(argv):
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
               epilog="experiments:\n" + "\n".join(f"  {k}: {v}" for k, v in EXPERIMENTS.items())
               + "\n\nflags after -- pass through to every run, e.g. -- --total-timesteps 200000 --eval-episodes 5")
    p.add_argument("--algos", nargs="+", default=["dosac", "sac"], help=f"among {', '.join(ALGOS)}")
    p.add_argument("--env-ids", nargs="*", default=None, help="gymnasium ids (default: the paper's four tasks)")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5], help="default: the paper's 5 seeds")
    p.add_argument("--experiment", choices=list(EXPERIMENTS), default="custom")
    p.add_argument("--cells", nargs="+", default=None, help="with an experiment that has cells (confounded-lq): "
                   "run these only")
    p.add_argument("--name", default=None, help="the sweep's folder under runs/ (default: the experiment's name)")
    p.add_argument("--total-timesteps", type=int, default=None, help="budget of every run (default: the paper's)")
    p.add_argument("--workers", type=int, default=1, help="runs at a time, each with one torch thread")
    p.add_argument("--dry-run", action="store_true", help="print the commands (or the sbatch script) only")
    p.add_argument("--python", default=sys.executable, help="the interpreter that runs the scripts")
    s = p.add_argument_group("SLURM")
    s.add_argument("--slurm", action="store_true", help="submit one sbatch job array instead of running locally")
    s.add_argument("--partition", default=None, help="default: the cluster's default partition")
    s.add_argument("--time", default="24:00:00", help="time limit of each array task")
    s.add_argument("--cpus-per-task", type=int, default=1)
    s.add_argument("--mem", default=None, help="memory of each task, e.g. 4G (default: the cluster's)")
    s.add_argument("--concurrency", type=int, default=None, help="the array's %%N: tasks at a time (default --workers)")
    s.add_argument("--wait", action="store_true", help="wait for the job array to end, then report failures")
    args = p.parse_args(argv)
    args.extra = extra
    args.env_ids = (["Reacher-v4"] if args.experiment == "mujoco-map" else PAPER_ENVS) if args.env_ids is None \
        else args.env_ids
    args.name = args.name or args.experiment
    if args.cells and args.experiment not in CELLS:
        fail(f"--cells applies to {', '.join(CELLS)} only")
    unknown_cells = set(args.cells or ()) - set(CELLS[args.experiment]()) if args.experiment in CELLS else set()
    if unknown_cells:
        fail(f"unknown cell {', '.join(sorted(unknown_cells))}: choose among {', '.join(CELLS[args.experiment]())}")
    unknown = [a for a in args.algos if a not in ALGOS]
    if unknown:
        fail(f"unknown algorithm {', '.join(unknown)}: choose among {', '.join(ALGOS)}")
    missing = [a for a in args.algos if not (ROOT / ALGOS[a]).is_file()]
    if missing:
        fail(f"algorithm {', '.join(missing)} has no script here ({', '.join(ALGOS[a] for a in missing)})")
    if not args.env_ids:
        fail("--env-ids is empty: give at least one environment id")
    if args.workers < 1 or (args.concurrency is not None and args.concurrency < 1):
        fail("--workers and --concurrency must be >= 1")
    if args.slurm and not args.dry_run and shutil.which("sbatch") is None:
        fail("--slurm needs sbatch on PATH (is this a SLURM login node?); --dry-run prints the script anyway")
    return args


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    runs = plan(args)
    todo = [r for r in runs if not is_done(r[0])]
    print(f"{args.name}: {len(runs)} runs, {len(runs) - len(todo)} already done, {len(todo)} to run", flush=True)
    if not todo:
        return 0
    if args.dry_run and not args.slurm:
        for _, log, cmd in todo:
            print(f"{shlex.join(cmd)} >> {shlex.quote(str(log))} 2>&1")
        return 0
    failed = slurm(args, todo) if args.slurm else local(args, todo)
    if failed:
        print(f"{len(failed)} failed (logs in runs/{args.name}/logs/): {' '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
