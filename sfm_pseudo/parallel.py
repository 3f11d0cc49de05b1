"""One scene per task, in parallel through joblib, with a progress bar and a run report.

A task receives paths (never open handles) and returns a SceneResult. Inside the backend's
worker, each scene runs in a child process of its own (forked from a forkserver that has the
stages imported: ~0.15 s a scene): an exception, a crash, an out-of-memory kill or a timeout
then fails that scene only, and the worker goes on with the next. Like any start method but
fork, this re-imports the main module in the child: scripts that call run_scenes need the
`if __name__ == "__main__":` guard. (A daemonic worker cannot
have children, as dask's are by default: there the scene runs in the worker itself, without
crash isolation or timeout; start dask workers with distributed.worker.daemon = False, as the
LocalCluster here does.) OpenCV's and torch's thread pools are sized so that -j N uses the
cores once, not N x cores.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import socket
import sys
import threading
import time
import traceback
import urllib.parse
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import joblib
from tqdm import tqdm

from .atomic import write_json
from .errors import InputError


@dataclass
class SceneResult:
    manifest: str
    status: str  # done | skipped | failed
    seconds: float = 0.0
    output: str | None = None
    error: str | None = None
    stats: dict = field(default_factory=dict)
    chunk: int | None = None  # the chunk of the scene's frames, for units finer than a scene


# Imported once by the forkserver, so that a scene's process starts with them; a stage adds its
# own (extract-matches: torch, a 1.8 s import; calibrate and triangulate: scipy.optimize, 0.45 s).
PRELOAD = (
    "cv2",
    "h5py",
    "sfm_pseudo.extract_matches",
    "sfm_pseudo.triangulate",
    "sfm_pseudo.evaluate_pseudo",
)


def _run_one(
    task: Callable[[Path], tuple[str, Path, dict]],
    manifest: Path,
    threads: int,
    timeout: float | None = None,
    owner: int | None = None,
    preload: tuple[str, ...] = (),
) -> SceneResult:
    """Run one scene in a child process (isolated), or here when this process is daemonic or
    SFM_PSEUDO_IN_PROCESS=1 asks for it (debuggers, profilers; then without a timeout)."""
    if multiprocessing.current_process().daemon or os.environ.get("SFM_PSEUDO_IN_PROCESS") == "1":
        return _run_here(task, manifest, threads)
    if (
        multiprocessing.get_start_method(allow_none=True)
        not in multiprocessing.get_all_start_methods()
    ):
        # A loky worker names its own start method, which a forkserver child cannot restore.
        multiprocessing.set_start_method("forkserver", force=True)
    # A forkserver, not fork: the server is a fresh interpreter without thread pools (OpenCV's
    # and OpenMP's do not survive a fork), forked once per scene with the stages imported.
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([*PRELOAD, *preload])
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(task, manifest, threads, send, owner))
    # inherited by the forkserver (started here the first time) and its children
    with _interrupts_ignored():
        multiprocessing.forkserver.ensure_running()
    t0 = time.perf_counter()
    proc.start()
    send.close()
    try:
        if not recv.poll(timeout):
            proc.kill()
            proc.join()
            return SceneResult(
                str(manifest),
                "failed",
                time.perf_counter() - t0,
                None,
                f"TimeoutError: no result after {timeout:g} s; the scene's process was killed",
            )
        try:
            return recv.recv()
        except EOFError:  # the child died before it could answer
            proc.join()
            return SceneResult(
                str(manifest), "failed", time.perf_counter() - t0, None, _death(proc.exitcode)
            )
    # Ctrl-C or SIGTERM of the run: its scene goes with it (it ignores SIGINT)
    except BaseException:
        proc.kill()
        raise
    finally:
        recv.close()
        proc.join()


def _child(task, manifest: Path, threads: int, conn, owner: int | None = None) -> None:
    _leave_interrupts_to_the_run()
    if owner is not None:
        threading.Thread(target=_exit_with, args=(owner,), daemon=True).start()
    result = _run_here(task, manifest, threads)
    try:
        conn.send(result)
        conn.close()
    except OSError:  # BrokenPipeError: the worker that waits for it is gone (the run was stopped)
        os._exit(70)


@contextlib.contextmanager
def _interrupts_ignored() -> Iterator[None]:
    """SIGINT ignored while a process is spawned (milliseconds): it then ignores it from its first
    instruction (Python installs no KeyboardInterrupt handler where SIGINT is ignored), so that
    Ctrl-C during the forkserver's imports prints no traceback either."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _leave_interrupts_to_the_run() -> None:
    """In a scene's process or a local worker: ignore Ctrl-C, which the terminal sends to every
    process of the group. The run's own process handles it (one line, the lock released) and
    its scenes end with it (_exit_with), instead of each printing a KeyboardInterrupt traceback."""
    if (
        multiprocessing.parent_process() is not None
        and threading.current_thread() is threading.main_thread()
    ):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _exit_with(owner: int, every: float = 0.5) -> None:
    """End this scene's process once the run's own process (pid `owner`, this host) is gone: a
    `kill -9` of the command must not leave scenes running that would install their caches
    later, during the rerun. What they were writing stays a temporary file that the rerun
    removes."""
    while True:
        time.sleep(every)
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            os._exit(70)
        except PermissionError:
            pass  # alive, another user's: not ours to judge


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name
        hint = " (out of memory?)" if name == "SIGKILL" else ""
        return f"WorkerDied: the scene's process was killed by {name}{hint}"
    return f"WorkerDied: the scene's process exited with code {exitcode} without a result"


def _run_here(
    task: Callable[[Path], tuple[str, Path, dict]], manifest: Path, threads: int
) -> SceneResult:
    import cv2

    cv2.setNumThreads(threads)  # N workers share the cores: no oversubscribed nested pools
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    else:  # torch is imported later, if the stage uses it: its pool is sized from this
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    return _capture(task, manifest)


def _capture(task: Callable[[Path], tuple[str, Path, dict]], manifest: Path) -> SceneResult:
    """The task's outcome as a SceneResult; an exception fails the scene, it does not propagate."""
    t0 = time.perf_counter()
    try:
        status, output, stats = task(manifest)
        stats = {**stats, "worker_peak_rss_mb": round(_peak_rss_mb(), 1)}
        return SceneResult(
            str(manifest), status, time.perf_counter() - t0, str(output), None, stats
        )
    except Exception as exc:  # a failing scene must not take the others down
        msg = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, (OSError, ValueError)) and os.environ.get("SFM_PSEUDO_DEBUG"):
            msg += "\n" + traceback.format_exc()
        return SceneResult(str(manifest), "failed", time.perf_counter() - t0, None, msg)


def _peak_rss_mb() -> float:
    """Peak resident memory of this worker process so far (Linux reports kB, macOS bytes)."""
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def default_jobs() -> int:
    return os.cpu_count() or 1


def check_backend(backend: str, scheduler: str | None, *, timeout: float = 10.0) -> None:
    """Fail fast, before the lock and any work, when the backend cannot be used: its package
    is missing, or (with `scheduler`) no dask scheduler answers within `timeout` seconds."""
    if backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError:
            raise InputError(
                "backend", "dask", "needs dask.distributed: pip install 'sfm-pseudo[dask]'"
            ) from None
        if scheduler:
            _refuses_connections(scheduler)
            _probe_scheduler(Client, scheduler, timeout)
    elif backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise InputError("backend", "ray", "needs ray: pip install 'sfm-pseudo[ray]'") from None
    elif backend != "loky":
        raise InputError("backend", backend, "unknown backend (loky, dask or ray)")
    elif scheduler:
        raise InputError(
            "scheduler",
            scheduler,
            "the loky backend runs on this machine: give --backend dask or ray with a scheduler",
        )


def _refuses_connections(scheduler: str) -> None:
    """InputError at once when nothing listens at a tcp:// scheduler address: dask's Client
    retries a refused connection until its timeout, a wait that tells the user nothing."""
    url = urllib.parse.urlsplit(scheduler)
    if url.scheme != "tcp" or not url.hostname or url.port is None:
        return  # another protocol (tls://, ucx://, inproc://): dask's own check below
    try:
        socket.create_connection((url.hostname, url.port), timeout=1.0).close()
    except ConnectionRefusedError:
        raise InputError(
            "scheduler", scheduler, "connection refused: no dask scheduler listens there"
        ) from None
    except OSError:
        pass  # unreachable or slow: dask's Client waits its timeout and says so


def _probe_scheduler(client_type, scheduler: str, timeout: float) -> None:
    """Connect and disconnect a dask Client, or InputError within about `timeout` seconds.
    In a daemon thread: a port that accepts and never speaks dask's protocol hangs the
    Client's handshake past its own timeout."""
    outcome: list[BaseException | None] = []

    def probe() -> None:
        try:
            client_type(scheduler, timeout=f"{timeout:g}s").close()
            outcome.append(None)
        except BaseException as exc:  # reported below, in the caller's thread
            outcome.append(exc)

    worker = threading.Thread(target=probe, name="dask-scheduler-probe", daemon=True)
    worker.start()
    worker.join(timeout + 2.0)
    if not outcome:
        raise InputError("scheduler", scheduler, f"no dask scheduler answers within {timeout:g} s")
    if isinstance(outcome[0], (OSError, TimeoutError, ValueError)):
        raise InputError("scheduler", scheduler, f"no dask scheduler answers ({outcome[0]})")
    if outcome[0] is not None:
        raise outcome[0]


@contextlib.contextmanager
def _backend(backend: str, scheduler: str | None, jobs: int) -> Iterator[None]:
    """joblib's parallel_config for loky (local processes), dask or ray."""
    # a missing package or an unknown name: InputError, not ImportError
    check_backend(backend, None)
    if backend == "loky":
        with joblib.parallel_config(backend="loky", n_jobs=jobs):
            yield
    elif backend == "dask":
        from dask.distributed import Client, LocalCluster

        if scheduler:
            client, cluster = Client(scheduler), None
        else:  # a private cluster on the loopback interface, with workers that may have children
            import dask

            with dask.config.set({"distributed.worker.daemon": False}):
                cluster = LocalCluster(
                    n_workers=jobs,
                    threads_per_worker=1,
                    host="127.0.0.1",
                    dashboard_address=None,
                    processes=True,
                )
            client = Client(cluster)
        try:
            with joblib.parallel_config(backend="dask", n_jobs=-1):
                yield
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    elif backend == "ray":
        import ray
        from ray.util.joblib import register_ray

        register_ray()
        ray.init(address=scheduler or None, ignore_reinit_error=True)
        with joblib.parallel_config(backend="ray", n_jobs=-1):
            yield


def run_scenes(
    task: Callable[[Path], tuple[str, Path, dict]], manifests: list[Path], **kw
) -> list[SceneResult]:
    """Run `task(manifest) -> (status, output path, stats)` over the manifests (see run_units)."""
    return run_units([Unit(Path(m), task) for m in manifests], **kw)


@dataclass(frozen=True)
class Unit:
    """One task: a scene, or one chunk of a scene's frames (then joined by join_chunks)."""

    manifest: Path
    task: Callable[[Path], tuple[str, Path, dict]]
    chunk: int | None = None


def run_units(
    units: list[Unit],
    *,
    jobs: int | None = None,
    desc: str = "scenes",
    backend: str = "loky",
    progress: bool | None = None,
    threads: int | None = None,
    scheduler: str | None = None,
    timeout: float | None = None,
    preload: tuple[str, ...] = (),
) -> list[SceneResult]:
    """Run every unit's `task(manifest)`, in parallel, results sorted by scene and chunk.

    threads: OpenCV and torch threads inside each job (default: the cores divided by the jobs,
    so -j 1 still uses every core). progress: None shows a bar only on a terminal.
    backend: loky (local processes), dask (scheduler = tcp://HOST:PORT of an existing cluster,
    else a LocalCluster of `jobs` workers on 127.0.0.1) or ray (scheduler = ray address).
    timeout: seconds a unit may take before its process is killed and the unit failed.
    preload: modules the scenes' processes need beyond PRELOAD (imported once, by the forkserver).
    """
    jobs = jobs or default_jobs()
    # Scenes on this machine watch this process and end with it; on a remote cluster they cannot.
    owner = os.getpid() if backend == "loky" or (backend == "dask" and scheduler is None) else None
    n = min(jobs, len(units)) or 1
    threads = threads or max(1, default_jobs() // n)
    results = []
    with _backend(backend, scheduler, n):
        gen = joblib.Parallel(return_as="generator_unordered")(
            joblib.delayed(_run_unit)(u, threads, timeout, owner, preload) for u in units
        )
        bar = tqdm(
            gen,
            total=len(units),
            desc=desc,
            unit="scene" if all(u.chunk is None for u in units) else "task",
            disable=None if progress is None else not progress,
        )
        results.extend(bar)
    return sorted(results, key=lambda r: (r.manifest, r.chunk if r.chunk is not None else -1))


def _run_unit(
    unit: Unit,
    threads: int,
    timeout: float | None,
    owner: int | None = None,
    preload: tuple[str, ...] = (),
) -> SceneResult:
    _leave_interrupts_to_the_run()
    result = _run_one(unit.task, unit.manifest, threads, timeout, owner, preload)
    result.chunk = unit.chunk
    return result


def join_chunks(
    results: list[SceneResult], merge: Callable[[Path], tuple[str, Path, dict]]
) -> list[SceneResult]:
    """One result per scene from its chunks' results: `merge(manifest)` (here, in this process)
    once every chunk is done (or skipped as already in its chunk file), skipped when every chunk
    named the scene's finished file, else failed with the chunks' errors.
    Results without a chunk pass through."""
    by_scene: dict[str, list[SceneResult]] = {}
    for r in results:
        by_scene.setdefault(r.manifest, []).append(r)
    out = []
    for manifest, parts in by_scene.items():
        if parts[0].chunk is None:
            out.extend(parts)
            continue
        seconds = sum(p.seconds for p in parts)
        failed = [p for p in parts if p.status == "failed"]
        if failed:
            errors = "; ".join(f"chunk {p.chunk}: {p.error.splitlines()[0]}" for p in failed)
            out.append(SceneResult(manifest, "failed", seconds, None, errors))
        elif all(p.status == "skipped" for p in parts) and len({p.output for p in parts}) == 1:
            # the scene's file
            out.append(SceneResult(manifest, "skipped", seconds, parts[0].output, None, {}))
        else:
            merged = _capture(merge, Path(manifest))
            merged.seconds += seconds
            merged.stats = {**merged.stats, "chunks": len(parts)}
            out.append(merged)
    return out


def write_report(
    path: Path,
    *,
    stage: str,
    config: dict,
    results: list[SceneResult],
    seconds: float,
    warnings: dict[str, list[str]] | None = None,
) -> Path:
    counts = {s: sum(r.status == s for r in results) for s in ("done", "skipped", "failed")}
    report = {
        "stage": stage,
        "seconds": round(seconds, 3),
        "counts": counts,
        "config": config,
        "warnings": warnings or {},
        "scenes": [asdict(r) for r in results],
    }
    return write_json(path, report)


def summary_line(stage: str, results: list[SceneResult], seconds: float, report: Path) -> str:
    done = sum(r.status == "done" for r in results)
    skipped = sum(r.status == "skipped" for r in results)
    failed = [Path(r.manifest).name for r in results if r.status == "failed"]
    line = (
        f"{stage}: {done} done, {skipped} skipped, {len(failed)} failed in {seconds:.1f}s; "
        f"report {report}"
    )
    if failed:
        line += f" (failed: {', '.join(failed[:5])}{' ...' if len(failed) > 5 else ''})"
    return line
