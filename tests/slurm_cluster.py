"""A real one-node SLURM cluster on 127.0.0.1 for the tests (facts in ../shared/notes/slurm.md): munged, slurmctld
and slurmd started by hand under one folder, stopped by their PIDs."""
import os
import shutil
import subprocess
import time
from pathlib import Path


def available():
    return all(shutil.which(c) for c in ("munged", "slurmctld", "slurmd", "sbatch", "sinfo")) and os.geteuid() == 0


def _node_line():
    out = subprocess.run(["slurmd", "-C"], capture_output=True, text=True, check=True).stdout
    fields = dict(f.split("=", 1) for f in out.split()[:8] if "=" in f)
    keys = ("NodeName", "CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket", "ThreadsPerCore", "RealMemory")
    return " ".join(f"{k}={fields[k]}" for k in keys if k in fields) + " NodeAddr=127.0.0.1 State=UNKNOWN", fields["NodeName"]


def start(root: Path) -> dict:
    """Starts the cluster in `root`; returns the environment (SLURM_CONF) clients need, and the PID files."""
    root.mkdir(parents=True, exist_ok=True)
    for d in ("munge", "state", "spool", "log"):
        (root / d).mkdir(exist_ok=True)
    munge = root / "munge"
    shutil.chown(munge, "munge", "munge")
    os.chmod(munge, 0o755)  # munged refuses a socket folder that is not world-executable
    os.chmod(root, 0o755)
    socket = munge / "munge.socket"
    if not Path("/etc/munge/munge.key").exists():
        subprocess.run(["mungekey", "--create"], check=True)
    subprocess.run(["runuser", "-u", "munge", "--", "munged", f"--socket={socket}", f"--pid-file={munge}/munged.pid",
                    f"--log-file={munge}/munged.log", f"--seed-file={munge}/munged.seed"], check=True)
    node, name = _node_line()
    conf = root / "slurm.conf"
    conf.write_text(f"""ClusterName=test
SlurmctldHost={name}(127.0.0.1)
SlurmctldPort=6817
SlurmdPort=6818
AuthType=auth/munge
AuthInfo=socket={socket}
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SwitchType=switch/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
EnforcePartLimits=ALL
{node}
PartitionName=debug Nodes={name} Default=YES MaxTime=INFINITE State=UP
""")
    env = dict(os.environ, SLURM_CONF=str(conf))
    subprocess.run(["slurmctld"], env=env, check=True)
    subprocess.run(["slurmd"], env=env, check=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True).stdout.strip()
        if state in ("idle", "mixed", "allocated"):
            return env
        time.sleep(0.5)
    stop(root)
    raise RuntimeError(f"the test SLURM node did not come up (state {state!r}); see {root}/log")


def stop(root: Path) -> None:
    for pid_file in (root / "slurmd.pid", root / "slurmctld.pid", root / "munge" / "munged.pid"):
        try:
            os.kill(int(pid_file.read_text().strip()), 15)
        except (FileNotFoundError, ProcessLookupError, ValueError):
            pass
