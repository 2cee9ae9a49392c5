"""Update speed of our SAC and DoSAC, fp32 and bf16, against Stable-Baselines3's SAC: the same quantity for every
implementation, runs alternated, medians and spreads of several repeats; then DoSAC's cost against K and width.

Updates/s = U / (wall(W + U steps) - wall(W steps)), each wall the whole process's, measured from outside, with
learning from step W - 1 on (one update per step), so that start-up, imports, the W random steps and the final
one-episode evaluation cancel. Every process runs one torch thread (OMP_NUM_THREADS=1, SB3 included: torch's default
of several threads beside another busy process collapses). The machine's load is printed before and after.

    python benchmark/speed.py                       # Hopper-v4, U 500, 3 repeats (about 15 minutes on one core)
    python benchmark/speed.py --repeats 5 --cuda    # on a GPU machine

SB3 is installed, if missing, into its own venv (benchmark/.sb3-venv) so it never enters the project's.
"""
import argparse
import functools
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SB3_VENV = ROOT / "benchmark" / ".sb3-venv"
ONE_THREAD = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


@functools.cache
def sb3_python():
    """An interpreter with stable-baselines3: this one if it has it, else benchmark/.sb3-venv (made on first use)."""
    if subprocess.run([sys.executable, "-c", "import stable_baselines3"], capture_output=True).returncode == 0:
        return sys.executable
    python = SB3_VENV / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(SB3_VENV)], check=True)
        import torch  # take the same torch build as ours (a plain `pip install torch` may pull a CUDA one)

        subprocess.run([str(python), "-m", "pip", "install", "-q", f"torch=={torch.__version__.split('+')[0]}",
                        "stable-baselines3", "gymnasium[mujoco]>=1.1"], check=True)
    return str(python)


def ours_command(script, flags):
    """A command line of one of our scripts, given its total steps and learning start."""
    def command(args, total, starts):
        return [sys.executable, str(ROOT / script), "--env-id", args.env_id, "--total-timesteps", str(total),
                "--learning-starts", str(starts), "--eval-frequency", "0", "--eval-episodes", "1",
                "--checkpoint-frequency", "0", "--run-name", "speed", "--seed", "1",
                *(["--cuda"] if args.cuda else ["--no-cuda"]), *flags]
    return command


def sb3_command(hidden=256):
    def command(args, total, starts):  # SB3 is found, or installed, only when it is about to run
        return [sb3_python(), str(ROOT / "benchmark" / "sb3_sac.py"), "--env-id", args.env_id, "--total-timesteps",
                str(total), "--learning-starts", str(starts), "--hidden-dim", str(hidden),
                "--device", "cuda" if args.cuda else "cpu"]
    return command


def wall(cmd):
    """Whole-process wall time of one run, in a fresh working folder."""
    with tempfile.TemporaryDirectory() as cwd:
        start = time.perf_counter()
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, env=ONE_THREAD)
        return time.perf_counter() - start


def updates_per_second(command, args):
    """U / (wall(W + U) - wall(W)): learning starts at step W - 1 in both runs. NaN when the U updates took no
    measurable time beyond the noise of the two runs (long <= short): raise --updates."""
    short = wall(command(args, args.warmup, args.warmup - 1))
    long = wall(command(args, args.warmup + args.updates, args.warmup - 1))
    if long <= short:
        print(f"warning: W + U run took {long:.2f} s, W run {short:.2f} s: U too small to measure", file=sys.stderr)
        return math.nan
    return args.updates / (long - short)


def load():
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} CPUs"


def contenders(args):
    """{name: command}: our SAC at width 256 and DoSAC at 256 and 512, K 0 and 4, each fp32 and bf16; SB3's SAC."""
    same = ["--policy-lr", "3e-4", "--q-lr", "3e-4", "--batch-size", "256"]
    out = {}
    for precision in args.precisions:
        out[f"sac 256 {precision}"] = ours_command("sac_continuous_action.py",
                                                   [*same, "--hidden-dim", "256", "--precision", precision])
        for hidden in args.dosac_widths:
            for k in args.dosac_ks:
                out[f"dosac {hidden} K={k} {precision}"] = ours_command(
                    "dosac_continuous_action.py",
                    [*same, "--hidden-dim", str(hidden), "--n-pseudo-past", str(k), "--precision", precision])
        if args.iv:  # the per-step moments, the refits and the per-batch estimate of --critic-action iv
            out[f"sac 256 {precision} iv"] = ours_command(
                "sac_continuous_action.py", [*same, "--hidden-dim", "256", "--precision", precision,
                                             "--critic-action", "iv"])
        if args.compile:  # compile time falls in both runs of the subtraction, so it cancels
            out[f"sac 256 {precision} compile"] = ours_command(
                "sac_continuous_action.py", [*same, "--hidden-dim", "256", "--precision", precision, "--compile"])
    if not args.no_sb3:
        out["sb3 sac 256 fp32"] = sb3_command()
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--warmup", type=int, default=5000, help="W: random steps before learning (timed out)")
    p.add_argument("--updates", type=int, default=500, help="U: the timed updates (one per step)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--dosac-widths", nargs="+", type=int, default=[256, 512])
    p.add_argument("--dosac-ks", nargs="+", type=int, default=[0, 4], help="DoSAC's --n-pseudo-past values")
    p.add_argument("--only", nargs="+", help="run these contenders only (names as printed)")
    p.add_argument("--compile", action="store_true", help="also our SAC with --compile, in each precision")
    p.add_argument("--iv", action="store_true", help="also our SAC with --critic-action iv, in each precision")
    p.add_argument("--cuda", action="store_true")
    p.add_argument("--no-sb3", action="store_true", help="skip SB3 (no install)")
    args = p.parse_args()
    runs = {name: c for name, c in contenders(args).items() if not args.only or name in args.only}
    print(f"{args.env_id}: U = {args.updates} updates after W = {args.warmup} random steps, batch 256, "
          f"{'cuda' if args.cuda else '1 CPU thread per process'}, {args.repeats} repeats alternated; before: {load()}",
          flush=True)
    results = {name: [] for name in runs}
    for _ in range(args.repeats):  # A B C ... A B C ...: drift hits every contender alike
        for name, command in runs.items():
            results[name].append(updates_per_second(command, args))
    print(f"after: {load()}\n")
    results = {name: [x for x in v if not math.isnan(x)] for name, v in results.items()}
    med = {name: statistics.median(v) if v else math.nan for name, v in results.items()}
    sb3 = med.get("sb3 sac 256 fp32")
    print("| implementation | updates/s (median) | min - max | vs SB3 | bf16 / fp32 |\n|---|---|---|---|---|")
    for name, value in med.items():
        fp32 = med.get(name.replace("bf16", "fp32")) if "bf16" in name else None
        spread = f"{min(results[name]):.1f} - {max(results[name]):.1f}" if results[name] else "unmeasured"
        print(f"| {name} | {value:.1f} | {spread} | "
              f"{f'{value / sb3:.2f}x' if sb3 else ''} | {f'{value / fp32:.2f}x' if fp32 else ''} |")
    print()
    for precision in args.precisions:
        sac = med.get(f"sac 256 {precision}")
        if sac and med.get(f"sac 256 {precision} iv"):
            print(f"SAC with --critic-action iv / SAC time per update, {precision}: "
                  f"{sac / med[f'sac 256 {precision} iv']:.2f}x")
        for hidden in args.dosac_widths:
            k0, k4 = med.get(f"dosac {hidden} K=0 {precision}"), med.get(f"dosac {hidden} K=4 {precision}")
            if sac and k0 and hidden == 256:
                print(f"DoSAC / SAC time per update, width 256, {precision}: {sac / k0:.2f}x")
            if k0 and k4:
                print(f"DoSAC K=4 / K=0 time per update, width {hidden}, {precision}: {k0 / k4:.2f}x")


if __name__ == "__main__":
    main()
