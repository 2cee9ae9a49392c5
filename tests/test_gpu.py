"""The --cuda path, whenever a CUDA GPU is present: every script for a few hundred steps on the GPU, in fp32 and in
bf16 where the script has it, with finite results, the networks on the GPU, and a resumed run that continues.
Skipped, saying so, on a machine without CUDA (CI's and this project's CPU machines)."""
import math

import pytest
import torch

from conftest import TINY_FLAGS, read_summary, run_script
from test_checkpoint import EXIT_INTERRUPTED, interrupt
from test_scripts import PRECISION

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU here: the --cuda smoke did not run")
CASES = [(script, precision) for script in TINY_FLAGS
         for precision in (("fp32", "bf16") if script in PRECISION else ("fp32",))]


def gpu_flags(script, precision):
    flags = [*TINY_FLAGS[script], "--env-id", "Pendulum-v1", "--confounder", "ar1", "--cuda"]
    return flags + (["--precision", precision] if script in PRECISION else [])


@pytest.mark.parametrize("script, precision", CASES, ids=[f"{s[:5]}-{p}" for s, p in CASES])
def test_cuda_smoke(script, precision, tmp_path):
    """Test that a tiny --cuda run trains on the GPU and writes finite returns."""
    run_script(script, *gpu_flags(script, precision), "--run-name", "gpu", cwd=tmp_path)
    summary = read_summary(tmp_path, "gpu")
    assert summary["device"].startswith("cuda"), summary["device"]
    assert summary["versions"]["bf16_matrix_units"].get("cuda_bf16") is not None
    for name in ("clean", "confounded"):
        assert all(math.isfinite(r) for r in summary["eval"][name]["returns"])
    assert math.isfinite(summary["sps"])


@pytest.mark.parametrize("script", ["sac_continuous_action.py", "dosac_continuous_action.py",
                                    "ppo_continuous_action.py"])
def test_cuda_run_resumes(script, tmp_path):
    """Test that a --cuda run stopped by SIGTERM resumes from its checkpoint on the GPU and finishes."""
    flags = [*gpu_flags(script, "fp32"), "--checkpoint-frequency", "100"]
    rc, err = interrupt(script, flags, "run", tmp_path)
    assert rc == EXIT_INTERRUPTED, err
    proc = run_script(script, *flags, "--run-name", "run", cwd=tmp_path)
    assert "resuming from runs/run/checkpoint.pt" in proc.stderr
    assert read_summary(tmp_path, "run")["device"].startswith("cuda")
