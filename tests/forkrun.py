"""Runs a script as `python script flags...` would, in a process forked from a server that has already imported
torch (and torch._dynamo, which the first optimizer step imports), numpy, gymnasium, tyro and TensorBoard's writer.

The smoke tests run the scripts a few hundred times; a fresh interpreter spends about 5 s of CPU on those imports
each time, more than most tiny runs train. Here each run is still its own process (its own pid, environment,
working folder, modules of this project and exit status), started by multiprocessing's forkserver
(https://docs.python.org/3/library/multiprocessing.html#contexts-and-start-methods). MuJoCo is not preloaded:
`experiment.prepare_rendering` picks its GL backend before it is imported. `DOSAC_TEST_SUBPROCESS=1` runs every
script in a fresh interpreter instead."""
import atexit
import multiprocessing
import os
import runpy
import subprocess
import sys
import tempfile
import threading
import traceback
from pathlib import Path

PRELOAD = ["numpy", "torch", "torch._dynamo", "torch.utils.tensorboard", "gymnasium", "tyro", "forkrun"]


def _main(script, flags, cwd, env, out_path, err_path):
    """The child: the environment, folder, argv and standard streams of `python script flags...`, then its exit."""
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    sys.path[:0] = [os.path.dirname(script), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    for fd, path in ((1, out_path), (2, err_path)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.argv = [script, *flags]
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:  # as the interpreter reads it: None is 0, an int is the status, anything else printed
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    # what the interpreter does at exit (and multiprocessing's own children): threading._shutdown() runs the
    # threading atexit hooks, which tell concurrent.futures' pool threads to end (a --compile run leaves some idle,
    # in a pool a torch module keeps alive: joining them without it waited forever), and joins the non-daemon
    # threads; then the atexit functions
    threading._shutdown()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


_ctx = None


class Child:
    """A started run, with the part of subprocess.Popen's interface the tests use: pid, poll, send_signal, kill,
    communicate and returncode."""

    def __init__(self, script, flags, cwd, env):
        global _ctx
        if _ctx is None:
            _ctx = multiprocessing.get_context("forkserver")
            _ctx.set_forkserver_preload(PRELOAD)
        self.args = [sys.executable, script, *flags]
        self._streams = tempfile.TemporaryDirectory()  # outside cwd, which some tests check is left untouched
        self._paths = [os.path.join(self._streams.name, name) for name in ("stdout", "stderr")]
        self._proc = _ctx.Process(target=_main, args=(script, list(flags), str(cwd), env, *self._paths))
        self._proc.start()
        self.pid = self._proc.pid

    @property
    def returncode(self):
        return self._proc.exitcode

    def poll(self):
        return self._proc.exitcode

    def send_signal(self, sig):
        os.kill(self.pid, sig)

    def kill(self):
        self._proc.kill()

    def communicate(self, timeout=None):
        """Waits for the exit (killing the child after timeout seconds, then raising TimeoutExpired) and returns its
        stdout and stderr."""
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            self._proc.kill()
            self._proc.join()
            raise subprocess.TimeoutExpired(self.args, timeout)
        # a child that died before it took its streams (in multiprocessing's start-up) leaves none
        out, err = (Path(path).read_text() if os.path.exists(path) else "" for path in self._paths)
        self._streams.cleanup()
        return out, err


def start(script, flags, cwd, env):
    """`subprocess.Popen([sys.executable, script, *flags], cwd=cwd, env=env, stdout=PIPE, stderr=PIPE, text=True)`,
    as a forked child."""
    if os.environ.get("DOSAC_TEST_SUBPROCESS") == "1":
        return subprocess.Popen([sys.executable, script, *flags], cwd=cwd, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    return Child(script, flags, cwd, env)


def run(script, flags, cwd, env, timeout):
    """`subprocess.run([sys.executable, script, *flags], cwd=cwd, env=env, capture_output=True, text=True,
    timeout=timeout)`, as a forked child; returns a CompletedProcess."""
    proc = start(script, flags, cwd, env)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:  # as subprocess.run: kill, reap, re-raise
        proc.kill()
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
