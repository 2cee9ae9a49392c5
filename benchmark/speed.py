"""Learning-phase steps/s of our SAC and DoSAC against Stable-Baselines3's SAC, same env, budget, network and batch,
runs alternated, medians of several runs; then DoSAC's cost against K, width and observation size.

    python benchmark/speed.py                      # Hopper-v4, 3 repeats (about 15 minutes on one core)
    python benchmark/speed.py --repeats 5 --cuda   # on a GPU machine

SB3 is installed, if missing, into its own venv (benchmark/.sb3-venv) so it never enters the project's.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SB3_VENV = ROOT / "benchmark" / ".sb3-venv"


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


def ours(script, args, extra=()):
    """Runs one of our scripts; returns its summary's learning-phase steps/s."""
    with tempfile.TemporaryDirectory() as cwd:
        cmd = [sys.executable, str(ROOT / script), "--env-id", args.env_id, "--total-timesteps", str(args.total_timesteps),
               "--learning-starts", str(args.learning_starts), "--eval-frequency", "0", "--eval-episodes", "1",
               "--run-name", "speed", "--seed", "1", *(["--cuda"] if args.cuda else ["--no-cuda"]), *extra]
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        return json.loads((Path(cwd) / "runs" / "speed" / "summary.json").read_text())["sps_learning"]


def sb3(python, args, hidden=256, env_id=None):
    out = subprocess.run([python, str(ROOT / "benchmark" / "sb3_sac.py"), "--env-id", env_id or args.env_id,
                          "--total-timesteps", str(args.total_timesteps), "--learning-starts", str(args.learning_starts),
                          "--hidden-dim", str(hidden), "--device", "cuda" if args.cuda else "cpu"],
                         check=True, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    return json.loads(out.stdout.strip().splitlines()[-1])["sps_learning"]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--total-timesteps", type=int, default=7000)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cuda", action="store_true")
    p.add_argument("--no-sb3", action="store_true", help="skip SB3 (no install)")
    p.add_argument("--no-variants", action="store_true", help="skip DoSAC's K / width / observation-size table")
    p.add_argument("--variants-only", action="store_true", help="only DoSAC's K / width / observation-size table")
    p.add_argument("--variant-envs", nargs="+", default=["Hopper-v4", "Humanoid-v4"], help="observation sizes")
    p.add_argument("--variant-widths", nargs="+", type=int, default=[256, 512])
    p.add_argument("--variant-ks", nargs="+", type=int, default=[0, 4, 16], help="DoSAC's --n-pseudo-past values")
    args = p.parse_args()
    if not args.variants_only:
        same = ["--hidden-dim", "256", "--policy-lr", "3e-4", "--q-lr", "3e-4", "--batch-size", "256"]
        contenders = {"sac": lambda: ours("sac_continuous_action.py", args, same),
                      "dosac": lambda: ours("dosac_continuous_action.py", args, same)}
        if not args.no_sb3:
            python = sb3_python()
            contenders["sb3_sac"] = lambda: sb3(python, args)
        results = {name: [] for name in contenders}
        for _ in range(args.repeats):  # alternate A B C A B C ... so drift hits all alike
            for name, run in contenders.items():
                results[name].append(run())
        med = {name: statistics.median(v) for name, v in results.items()}
        print(f"{args.env_id}, {args.total_timesteps} steps ({args.learning_starts} random), hidden 256, batch 256, "
              f"{'cuda' if args.cuda else '1 CPU thread'}, median of {args.repeats}")
        print("| implementation | learning steps/s (median) | runs | vs SB3 |\n|---|---|---|---|")
        for name, value in med.items():
            ratio = f"{value / med['sb3_sac']:.2f}x" if "sb3_sac" in med else ""
            print(f"| {name} | {value:.1f} | {' '.join(f'{v:.0f}' for v in results[name])} | {ratio} |")
        print(f"\nDoSAC / SAC cost at width 256: {med['sac'] / med['dosac']:.2f}x")
    if args.no_variants:
        return
    print("\n| DoSAC variant | learning steps/s | cost vs SAC, same width and env |\n|---|---|---|")
    for env_id in args.variant_envs:
        for hidden in args.variant_widths:
            base = ours("sac_continuous_action.py", argparse.Namespace(**{**vars(args), "env_id": env_id}),
                        ["--hidden-dim", str(hidden)])
            for k in args.variant_ks:
                v = ours("dosac_continuous_action.py", argparse.Namespace(**{**vars(args), "env_id": env_id}),
                         ["--hidden-dim", str(hidden), "--n-pseudo-past", str(k)])
                print(f"| {env_id} width {hidden} K={k} | {v:.1f} | {base / v:.2f}x (SAC {base:.1f}) |", flush=True)


if __name__ == "__main__":
    main()
