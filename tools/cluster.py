"""`--cluster ADDRESS`: the sweeps, training and evaluations on a Ray cluster (optional extra).

`pip install -e ".[cluster]"` adds Ray; nothing else imports it (the agents never do). An
executor here is what the local commands already use, a `concurrent.futures` pool: `submit`
returns a Future, `map` keeps the order. `executor(None, workers)` is the local process pool;
`executor("auto" | "local" | "HOST:PORT" | "ray://HOST:10001", ...)` runs each job as a Ray task
(`max_retries`: a task whose worker died is run again, from its arguments alone). Every job is
deterministic from its arguments (seeds and config travel with it), so a cluster gives the local
result bit for bit, and the outputs are written here, by the driver, where the local command
writes them. Workers import this project by name: on a multi-host cluster install it on every
node (README, "Beyond one machine").
"""

from __future__ import annotations

import contextlib
from concurrent.futures import Executor, Future, ProcessPoolExecutor

TASK_RETRIES = 3


class ClusterError(RuntimeError):
    """No Ray, or no cluster at the address."""


def executor(address: str | None, workers: int) -> Executor:
    """A local process pool of `workers` (address None) or a Ray cluster's executor."""
    if address is None:
        return ProcessPoolExecutor(workers)
    return RayExecutor(address)


@contextlib.contextmanager
def _quiet_stderr():
    """Ray's C++ core logs connection failures to file descriptor 2 on its own; while connecting,
    that goes to a scratch file (kept if the connection succeeds, so nothing is lost) and a
    failure is reported in one line instead."""
    import os
    import tempfile
    saved = os.dup(2)
    with tempfile.TemporaryFile() as scratch:
        os.dup2(scratch.fileno(), 2)
        ok = False
        try:
            yield
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                scratch.seek(0)
                os.write(2, scratch.read())


class RayExecutor(Executor):
    """Jobs as Ray tasks (one CPU each, retried when their worker dies)."""

    def __init__(self, address: str):
        try:
            import ray
        except ImportError:
            raise ClusterError("--cluster needs Ray: pip install -e \".[cluster]\"") from None
        self._ray = ray
        self._remote = {}
        self._started = False
        if not ray.is_initialized():
            try:
                with _quiet_stderr():
                    self._init(address)
            except Exception as e:  # noqa: BLE001 - ray raises ConnectionError, RuntimeError, ...
                first = (str(e).splitlines() or [""])[0].split(". ")[0]
                hint = (" (this driver needs the cluster's token: RAY_AUTH_TOKEN or "
                        "~/.ray/auth_token, from `ray get-auth-token` on the head)"
                        if "AuthToken" in str(e) else "")
                raise ClusterError(f"no Ray cluster at {address!r}: {e.__class__.__name__}: "
                                   f"{first}{hint}") from None
            self._started = True

    def _init(self, address: str) -> None:
        host, sep, port = address.removeprefix("ray://").rpartition(":")
        if sep and port.isdigit():       # fail in seconds, not after Ray's minutes of retries
            import socket
            try:
                socket.create_connection((host, int(port)), timeout=5.0).close()
            except OSError as e:
                raise ConnectionError(f"{host}:{port} does not answer ({e.strerror or e})")
        if address == "local":
            self._ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
        else:
            self._ray.init(address=address, log_to_driver=False, configure_logging=False)

    def submit(self, fn, /, *args, **kwargs) -> Future:
        task = self._remote.get(fn)
        if task is None:
            task = self._remote[fn] = self._ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(fn)
        return task.remote(*args, **kwargs).future()

    def map(self, fn, *iterables, timeout=None, chunksize=1):
        futures = [self.submit(fn, *args) for args in zip(*iterables)]
        return (f.result(timeout) for f in futures)

    def shutdown(self, wait=True, *, cancel_futures=False):
        if self._started:
            self._ray.shutdown()
            self._started = False

    @property
    def nodes(self) -> int:
        return len([n for n in self._ray.nodes() if n.get("Alive")])


def train_remote(job) -> dict[str, bytes]:
    """One training run as a task: (TrainConfig, {file name: bytes} of its folder so far) ->
    the folder's files afterwards. The driver writes them where the local command would, so a
    worker on another host needs no shared file system, and a partial run resumes."""
    import tempfile
    from pathlib import Path

    from v2x_mass.simulator.mappo import train

    config, files = job
    with tempfile.TemporaryDirectory(prefix="v2x-mass-train-") as tmp:
        out = Path(tmp) / "run"
        out.mkdir()
        for name, data in files.items():
            (out / name).write_bytes(data)
        train(config, out)
        return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def folder_files(out) -> dict[str, bytes]:
    """A run folder's files (flat), for `train_remote`."""
    from pathlib import Path
    out = Path(out)
    if not out.is_dir():
        return {}
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
