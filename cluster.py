"""Ray, the one way this project runs work in parallel: on this machine's cores (``--ray``) or on
a cluster started with ``ray start`` (``--ray ADDRESS``, or ``--ray`` with the RAY_ADDRESS
environment variable set). Without the flag nothing here runs and Ray is never imported.

What runs here: the games of a match (``evaluate.py match --ray``, and the evaluations of
``csp.py`` / ``hasp.py`` with ``--ray``), sharded by their seeds (``evaluate.MATCH_SHARD`` games a
shard, each seeded by its first game), so that one process and twenty play the same games and
report the same numbers; and the stages of ``csp.py`` / ``hasp.py`` (``Run.stage``): each training
stage is a task that gets its input files by content and returns its output files, and the
stages that do not depend on each other are submitted side by side (``Run.side_by_side``). The
driver alone writes the run directory; tasks need no shared disk.

A task whose worker dies (a lost node, a killed process) is retried by Ray, up to ``RETRIES``
times; Ctrl-C in the driver cancels the tasks still running. On a cluster, the workers get this
repository's folder as their working directory (Ray's ``runtime_env``), its checkpoints included,
so no shared disk is needed.
"""
from __future__ import annotations

import hashlib
import os
import socket
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence

LOCAL = "local"  # --ray without an address: a Ray of this machine's cores, started here
RETRIES = 3  # times Ray reruns a task whose worker died
ROOT = Path(__file__).resolve().parent
# what a cluster's workers need not receive: history, caches, outputs of other commands
UPLOAD_EXCLUDES = [".git", "**/__pycache__", "out", ".hypothesis", "runs", "**/*.state.pt", "**/state.pt",
                   "**/resume.pt"]  # runs/: the files a task reads travel by content (ship)


class RayError(RuntimeError):
    """Ray is missing, or the cluster asked for cannot be reached."""


def default_address() -> str:
    """What a bare ``--ray`` means: the cluster in RAY_ADDRESS if set, else a local Ray."""
    return os.environ.get("RAY_ADDRESS") or LOCAL


def connect(address: str) -> None:
    """Start Ray on this machine (``address`` ``local``) or join the cluster at ``address``, once
    per process. Raises RayError naming the problem when Ray is missing or unreachable."""
    ray = import_ray()
    if address != LOCAL:   # an address given must answer, whatever this process joined before
        check_reachable(address)
    if ray.is_initialized():
        return
    try:
        if address == LOCAL:
            ray.init(include_dashboard=False, log_to_driver=False, logging_level="warning")
        else:
            ray.init(address=address, log_to_driver=False, logging_level="warning",
                     runtime_env={"working_dir": str(ROOT), "excludes": UPLOAD_EXCLUDES})
    except ConnectionError as error:
        raise RayError(f"--ray {address}: no Ray cluster there ({error})") from None


REACH_SECONDS = 5.0   # how long --ray ADDRESS waits for its host to answer before it says no Ray is there


def check_reachable(address: str) -> None:
    """A RayError, within REACH_SECONDS, when nothing listens at ``address`` (host:port, or
    ray://host:port): Ray's own client would retry there for minutes."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return   # not host:port (e.g. "auto"): Ray resolves it
    try:
        socket.create_connection((host, int(port)), timeout=REACH_SECONDS).close()
    except OSError as error:
        raise RayError(f"--ray {address}: nothing answers there ({error.strerror or error}); start the cluster "
                       f"(ray start --head) or give its address") from None


def import_ray():
    try:
        import ray
    except ImportError:
        raise RayError("--ray needs Ray: pip install -r requirements.txt") from None
    return ray


def workers() -> int:
    """CPUs of the Ray this process is connected to."""
    return int(import_ray().cluster_resources().get("CPU", 1))


def call_with_threads(threads: int, fn: Callable, args: tuple):
    """fn(*args) on ``threads`` CPU threads (torch's and the simulator's): what each task runs, so
    that tasks side by side never oversubscribe a node's cores."""
    import generals_env
    import torch
    torch.set_num_threads(threads)
    generals_env.set_threads(threads)
    return fn(*args)


def ship(files: dict[str, str | Path]) -> dict:
    """{name: the file's bytes in Ray's object store} for ``files`` {name: path}: what a task reads,
    sent by content so that a worker on another node needs no shared disk (see unpack)."""
    ray = import_ray()
    return {name: ray.put(Path(path).read_bytes()) for name, path in files.items()}


def unpack(shipped: dict, folder: Path | None = None) -> Path:
    """Write the shipped files {name: object ref} under ``folder`` (default: a folder of this node
    named by their contents, so that tasks with the same files share one copy); returns it."""
    ray = import_ray()
    data = {name: ray.get(ref) for name, ref in shipped.items()}
    if folder is None:
        names = hashlib.sha256()
        for name in sorted(data):
            names.update(name.encode() + b"\0" + hashlib.sha256(data[name]).digest())
        folder = Path(tempfile.gettempdir()) / "hasp-ray-files" / names.hexdigest()[:16]
    for name, content in data.items():
        path = folder / name
        if not (path.is_file() and path.read_bytes() == content):
            import nets
            nets.atomic_write(path, lambda f: f.write(content))
    return folder


def gpus_for(device: str) -> int:
    """The GPUs a task on ``device`` asks Ray for: one for a CUDA device, else none."""
    return 1 if device.startswith("cuda") else 0


def call(fn: Callable, args: tuple, threads: int = 1, gpus: float = 0):
    """fn(*args) as one Ray task of ``threads`` CPUs (and ``gpus`` GPUs), retried if its worker dies;
    blocks until it returns (from a thread of the driver, so that several run side by side)."""
    ray = import_ray()
    task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=RETRIES)(call_with_threads)
    ref = task.remote(threads, fn, args)
    try:
        return ray.get(ref)
    finally:
        cancel_unfinished([ref])   # Ctrl-C, or the driver stopping: the task goes too


def ordered(fn: Callable, calls: Sequence[tuple], threads: int = 1, gpus: float = 0) -> Iterator:
    """fn(*args) for each args in ``calls``, as Ray tasks of ``threads`` CPUs (and ``gpus`` GPUs)
    each, all submitted at once; yields their results in the order of ``calls``. ``fn`` must be importable (a module's
    function), its arguments and results plain data. On Ctrl-C, or when the caller stops early,
    the tasks still running are cancelled."""
    ray = import_ray()
    task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=RETRIES)(call_with_threads)
    refs = [task.remote(threads, fn, args) for args in calls]
    received = 0
    try:
        for ref in refs:
            result = ray.get(ref)
            received += 1
            yield result
    finally:
        cancel_unfinished(refs[received:])  # only on Ctrl-C or an early stop: the workers stay up for the next call


def cancel_unfinished(refs: Sequence) -> None:
    """Cancel (and kill the workers of) the tasks of ``refs`` still running. A finished one is left
    alone: cancelling it races with Ray's own bookkeeping of its result and can crash the driver."""
    ray = import_ray()
    if refs:
        _, running = ray.wait(list(refs), num_returns=len(refs), timeout=0)
        for ref in running:
            ray.cancel(ref, force=True)
