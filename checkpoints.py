"""Checkpoints: a long run survives interruption.

``Checkpointer`` writes ``runs/{run_name}/checkpoint.pt`` atomically with a size and CRC-32 beside it, every
``--checkpoint-frequency`` steps and on SIGTERM / SIGINT (then the script exits with ``EXIT_INTERRUPTED``, 75); a
rerun of the same command resumes exactly where it was (networks, optimizers, replay buffer, RNG states, the envs'
simulator state), refuses a checkpoint written with other flags (a flag added to the script since it was written
agrees at its default), and falls back to the previous checkpoint when the latest is damaged. The SLURM template
of ``benchmark/`` requeues on exit 75.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import sys
import time
import zlib

import numpy as np

from confounding import ConfoundedAction, ConfoundedLQEnv
from experiment import fail

__all__ = ["EXIT_INTERRUPTED", "Checkpointer"]

EXIT_INTERRUPTED = 75
"""Exit status after SIGTERM / SIGINT once the checkpoint is written (EX_TEMPFAIL: try again; the SLURM template
requeues on it, and a rerun of the same command resumes)."""

CHECKPOINT_FORMAT = 1
# flags that may differ between the run that wrote a checkpoint and the one that resumes it
RESUMABLE_FLAGS = {"run_name", "progress", "track", "wandb_project_name", "wandb_entity", "checkpoint_frequency",
                   "resume", "capture_video", "save_model", "total_timesteps", "torch_threads", "compile",
                   "eval_confounder_stds", "eval_confounder_horizons", "eval_confounder_probs"}


def _alive(pid: int) -> bool:
    """Whether a process with this id exists (signal 0 checks without sending anything)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _crc32(path, chunk=1 << 24):
    crc = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            crc = zlib.crc32(block, crc)
    return crc


def _rng_states(envs) -> dict:
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "action_spaces": [e.action_space.np_random.bit_generator.state for e in envs.envs]}


def _set_rng_states(envs, state) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    for e, s in zip(envs.envs, state["action_spaces"]):
        e.action_space.np_random.bit_generator.state = s


def _layers(env):
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


def _env_state(env) -> dict:
    """What it takes to continue one env where it was: the wrappers' counters, the confounder's generator and memory,
    the simulator's state (MuJoCo's full integration state, ConfoundedLQ's, classic control's) and its generator."""
    layers = []
    for layer in _layers(env):
        st = {}
        for name in ("_elapsed_steps", "episode_returns", "episode_lengths", "episode_count", "_has_reset", "u",
                     "_history", "past", "last_obs", "s", "_moments", "_steps", "state", "last_u", "_seed"):
            if name in vars(layer) and not callable(vars(layer)[name]):
                st[name] = vars(layer)[name]
        if isinstance(layer, ConfoundedAction):
            st["rng"] = layer.rng.bit_generator.state
        if layer is env.unwrapped:
            st["np_random"] = layer.np_random.bit_generator.state
            if hasattr(layer, "model") and hasattr(layer, "data"):  # MuJoCo
                import mujoco

                spec = mujoco.mjtState.mjSTATE_INTEGRATION
                st["mujoco"] = np.empty(mujoco.mj_stateSize(layer.model, spec))
                mujoco.mj_getState(layer.model, layer.data, st["mujoco"], spec)
        layers.append(st)
    return {"types": [type(x).__name__ for x in _layers(env)], "layers": layers}


def _set_env_state(env, state) -> bool:
    """Restores _env_state; returns False (and leaves the freshly reset env) where the env kind is not restorable."""
    if [type(x).__name__ for x in _layers(env)] != state["types"]:
        return False
    base = env.unwrapped
    restorable = isinstance(base, ConfoundedLQEnv) or "mujoco" in state["layers"][-1] or "state" in state["layers"][-1]
    if not restorable:
        return False
    for layer, st in zip(_layers(env), state["layers"]):
        for name, value in st.items():
            if name == "rng":
                layer.rng.bit_generator.state = value
            elif name == "np_random":
                layer.np_random.bit_generator.state = value
            elif name == "mujoco":
                import mujoco

                mujoco.mj_setState(layer.model, layer.data, value, mujoco.mjtState.mjSTATE_INTEGRATION)
                mujoco.mj_forward(layer.model, layer.data)
            else:
                setattr(layer, name, value.copy() if isinstance(value, np.ndarray) else value)
    return True


class Checkpointer:
    """Atomic checkpoints of a run in ``runs/{run_name}/``, resuming, and SIGTERM / SIGINT handling.

    ``save`` writes ``checkpoint.pt`` through a temporary file and a rename, with a ``checkpoint.pt.sum`` beside it
    (size and CRC-32); the one before stays as ``checkpoint.prev.pt`` until the new one is complete. ``load`` checks
    the format, the script and the flags (a checkpoint of other flags is refused with one line), verifies the sum,
    and falls back to the previous checkpoint when the latest is damaged. ``capture`` / ``restore`` cover every
    object with a state_dict (networks, optimizers, replay buffer, PPO's normalisation statistics), tensors, the RNG
    states (python, numpy, torch, the action spaces'), the envs' state and the loop's own variables.
    """

    def __init__(self, run_dir: str, args, script: str):
        self.run_dir, self.args, self.script = run_dir, args, os.path.basename(script)
        self.path = os.path.join(run_dir, "checkpoint.pt")
        self.stop_requested, self.seconds, self.bytes, self.count = False, 0.0, 0, 0
        self.envs_restored = None
        self.next_step = args.checkpoint_frequency or None
        self.remove_orphans()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)

    def remove_orphans(self) -> list[str]:
        """Deletes the temporary files (``checkpoint.pt.tmp<pid>``, ``checkpoint.pt.sum.tmp<pid>``,
        ``summary.json.tmp<pid>``) of processes that no longer exist: a run killed mid-write leaves them. Returns
        what it removed."""
        removed = []
        if not os.path.isdir(self.run_dir):
            return removed
        for name in os.listdir(self.run_dir):
            stem, sep, pid = name.rpartition(".tmp")
            if not sep or not pid.isdigit() or stem not in ("checkpoint.pt", "checkpoint.pt.sum", "summary.json"):
                continue
            if int(pid) != os.getpid() and not _alive(int(pid)):
                os.remove(os.path.join(self.run_dir, name))
                removed.append(name)
        return removed

    def _on_signal(self, signum, frame):
        if self.stop_requested:  # a second signal: stop now
            raise KeyboardInterrupt
        self.stop_requested = True
        print(f"\n{signal.Signals(signum).name}: checkpointing at the end of this step, then exiting "
              f"({EXIT_INTERRUPTED})", file=sys.stderr, flush=True)

    def _flags(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self.args).items() if k not in RESUMABLE_FLAGS}

    def due(self, global_step: int) -> bool:
        """Whether to write a checkpoint now: the frequency was reached, or a signal asked for one."""
        if self.stop_requested:
            return True
        if self.next_step is not None and global_step >= self.next_step:
            while self.next_step <= global_step:
                self.next_step += self.args.checkpoint_frequency
            return True
        return False

    def save(self, state: dict, global_step: int) -> None:
        import torch

        start = time.time()
        os.makedirs(self.run_dir, exist_ok=True)
        meta = {"format": CHECKPOINT_FORMAT, "script": self.script, "flags": self._flags(), "global_step": global_step}
        tmp = f"{self.path}.tmp{os.getpid()}"
        with open(tmp, "wb") as f:
            torch.save({"meta": meta, "state": state}, f)
            f.flush()
            os.fsync(f.fileno())
        summary = {"size": os.path.getsize(tmp), "crc32": _crc32(tmp), "global_step": global_step}
        if os.path.exists(f"{self.path}.sum"):  # complete (its .sum is written last): keep it as the previous one
            os.replace(self.path, self.path.replace(".pt", ".prev.pt"))
            os.replace(f"{self.path}.sum", self.path.replace(".pt", ".prev.pt") + ".sum")
        os.replace(tmp, self.path)
        with open(f"{self.path}.sum.tmp{os.getpid()}", "w") as f:
            json.dump(summary, f)
        os.replace(f"{self.path}.sum.tmp{os.getpid()}", f"{self.path}.sum")
        self.seconds += time.time() - start
        self.bytes, self.count = summary["size"], self.count + 1

    def _valid(self, path) -> str | None:
        """None if path and its .sum agree, else what is wrong."""
        try:
            with open(f"{path}.sum") as f:
                summary = json.load(f)
        except (OSError, ValueError):
            return "no readable .sum beside it"
        if os.path.getsize(path) != summary["size"]:
            return f"size {os.path.getsize(path)} bytes, {summary['size']} expected (truncated?)"
        if _crc32(path) != summary["crc32"]:
            return "CRC-32 mismatch (corrupted)"
        return None

    def load(self) -> dict | None:
        """The state to resume from, or None to start fresh (no checkpoint, or --no-resume); exits with one line on
        a checkpoint of other flags or when no valid checkpoint is left."""
        import torch

        candidates = [p for p in (self.path, self.path.replace(".pt", ".prev.pt")) if os.path.exists(p)]
        if not self.args.resume or not candidates:
            if candidates:
                print(f"--no-resume: starting over; removing the checkpoints in {self.run_dir}", file=sys.stderr)
                self.remove()
            return None
        for path in candidates:
            problem = self._valid(path)
            if problem:
                print(f"warning: {path} is not usable: {problem}; trying the previous one", file=sys.stderr)
                continue
            data = torch.load(path, weights_only=False, mmap=True)  # mmap: a large buffer is not read in twice
            meta = data["meta"]
            if meta["format"] != CHECKPOINT_FORMAT or meta["script"] != self.script:
                fail(f"{path} was written by {meta['script']} (format {meta['format']}), not by {self.script} "
                      f"(format {CHECKPOINT_FORMAT}); use another --run-name or --no-resume")
            ours, theirs = self._flags(), meta["flags"]
            # a flag the script gained after the checkpoint was written agrees with it at its default (new flags
            # default to the behaviour before them)
            defaults = {f.name: f.default for f in dataclasses.fields(self.args)}
            changed = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k)
                             and not (k not in theirs and k in defaults and ours[k] == defaults[k]))
            if changed:
                k = changed[0]
                fail(f"{path} was written with other flags (--{k.replace('_', '-')} {theirs.get(k)!r}, "
                      f"not {ours.get(k)!r}{f' and {len(changed) - 1} more' if len(changed) > 1 else ''}); "
                      "use the same flags, another --run-name, or --no-resume")
            print(f"resuming from {path} at step {meta['global_step']}", file=sys.stderr)
            return data["state"]
        fail(f"no valid checkpoint left in {self.run_dir}; rerun with --no-resume to start clean")

    @staticmethod
    def capture(objects: dict, envs, **loop) -> dict:
        """A checkpoint's state: state_dict (or value) of every object, the RNGs, the envs, the loop variables."""
        import torch

        state = {"objects": {}, "rng": _rng_states(envs), "envs": [_env_state(e) for e in envs.envs], "loop": loop}
        for name, obj in objects.items():
            state["objects"][name] = obj.detach().clone() if isinstance(obj, torch.Tensor) else obj.state_dict()
        return state

    def restore(self, objects: dict, envs, state: dict) -> dict:
        """Loads a captured state into objects and envs (after envs.reset); returns the loop variables. Envs that
        cannot be restored exactly (Box2D, say) keep their fresh episode; ``envs_restored`` says which."""
        import torch

        for name, obj in objects.items():
            if isinstance(obj, torch.Tensor):
                with torch.no_grad():
                    obj.copy_(state["objects"][name])
            else:
                obj.load_state_dict(state["objects"][name])
        self.envs_restored = [_set_env_state(e, s) for e, s in zip(envs.envs, state["envs"])]
        _set_rng_states(envs, state["rng"])
        if not all(self.envs_restored):
            print("note: this env's state cannot be restored; its episode in progress restarts", file=sys.stderr)
        return state["loop"]

    def remove(self) -> None:
        """Deletes the checkpoints once the run is complete (its summary.json written): they can be large."""
        for p in (self.path, self.path.replace(".pt", ".prev.pt")):
            for f in (p, f"{p}.sum"):
                if os.path.exists(f):
                    os.remove(f)

    def report(self) -> dict:
        return {"count": self.count, "seconds": self.seconds, "bytes": self.bytes,
                "envs_restored": self.envs_restored}
