"""``rresm-infer ... --ray``: the batch path on Ray (``pip install 'rresm-infer[ray]'``), for recordings that outgrow
a serial run: a pool of Ray actors, each holding one DepthEstimator built once, turns pairs into their encoded
output files; the driver writes each pair all or nothing and records it in the folder's manifest (``manifest.py``).

Fault tolerance is Ray's: an actor whose process dies is restarted (``max_restarts=-1``) and the pairs it held are
run again on it (``max_task_retries``); a pair that still fails is named on its own line and the job goes on. A
re-run of the same job skips the pairs the manifest shows complete, so a job stopped at any point resumes without
losing or writing twice a pair. Ray is imported here only, and this module only when a run asks for Ray.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import RRESMError
from .formats import c_stderr_captured
from .manifest import Manifest
from .writers import encode_outputs, summary, write_files

EXTRA_MISSING = "--ray needs Ray, which is not installed: pip install 'rresm-infer[ray]'"
# A video's first frame runs alone (its row fit serves every later frame); past it, each actor holds this many pairs
# so that it never waits for the driver between two.
PAIRS_PER_ACTOR = 2
# Retries of a pair whose actor died while running it, before the pair is reported as failed.
MAX_TASK_RETRIES = 2
WAIT_S = 0.5  # the longest a stop signal waits for ray.wait to return
CONNECT_TIMEOUT_S = 10


class RayError(RRESMError):
    """Ray is missing, or the cluster cannot run the job (no address, too few CPUs or GPUs)."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayError(EXTRA_MISSING) from None
    return ray


class PairWorker:
    """The body of one Ray actor: one DepthEstimator, built once, then pairs in and encoded output files out.

    Errors of a pair (an unreadable image) come back as a message rather than an exception, so they are named and
    the job goes on; an actor whose estimator cannot be built says why from ``ready``.
    """

    def __init__(self, estimator: dict, threads: int, save_rectified: bool, ply: bool, depth_scale: float) -> None:
        import cv2

        from .cli import build_estimator, quiet_sdk_log

        cv2.setNumThreads(threads)  # OpenCV would otherwise start a thread per core in each actor
        quiet_sdk_log()
        self.save_rectified, self.ply, self.depth_scale = save_rectified, ply, depth_scale
        self.error: str | None = None
        try:
            self.estimator = build_estimator(**estimator, intra_op_threads=threads)
        except (RRESMError, ValueError, OSError) as e:
            self.error = str(e)

    def ready(self) -> str | None:
        return self.error

    def run(self, stem: str, left: Any, right: Any, rows: Any) -> dict:
        try:
            result = self.estimator.predict(left, right, rows=rows)
            files = encode_outputs(result, stem, save_rectified=self.save_rectified, ply=self.ply,
                                   depth_scale=self.depth_scale)
        except (RRESMError, ValueError, OSError) as e:
            return {"error": str(e)}
        return {"files": files, "summary": summary(result, self.depth_scale), "rows": result.rows}


def check_reachable(address: str) -> None:
    """A ``host:port`` address nothing listens on is refused at once: Ray itself retries it for minutes."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # "auto", a ray:// client address: left to Ray
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise RayError(f"cannot reach Ray at {address} ({e.strerror or e}); is the cluster's head running there?") \
            from None


class StopRequest:
    """SIGINT and SIGTERM noted while Ray runs, and raised as the command's Stopped between two Ray calls.

    A handler that raises inside Ray's Cython calls (ray.wait) turns into a SystemError there, so the handler only
    notes the signal; the driver's loop, which returns from Ray at least every WAIT_S, raises it.
    """

    def __init__(self) -> None:
        self.signum: int | None = None

    def note(self, signum: int, frame: object) -> None:
        self.signum = signum

    def check(self) -> None:
        from .cli import Stopped

        if self.signum is not None:
            raise Stopped(self.signum)


@contextmanager
def ray_started(ray: Any, address: str | None, cpus: int, gpus: int | None, stop: StopRequest) -> Iterator[None]:
    """Ray started locally (``address`` None, ``cpus`` CPUs) or joined at ``address``, shut down afterwards; stop
    signals meanwhile go to ``stop``.

    Ray's start-up and shutdown print to file descriptor 2 from C++ (INFO lines, a new authentication token): that
    goes to a capture. Ray's own SIGTERM handler (``sys.exit``) is replaced by ``stop``'s, so a stop still leaves
    whole pairs and the command's one line.
    """
    import logging

    from .cli import Stopped

    signals = (signal.SIGINT, signal.SIGTERM)
    handlers = {s: signal.signal(s, stop.note) for s in signals}
    options: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
                                   configure_logging=True)
    if address is None:
        options.update(num_cpus=cpus, num_gpus=gpus)
    try:
        if address is not None:
            check_reachable(address)
        try:
            with c_stderr_captured():
                ray.init(address=address, **options)
        except SystemExit:  # Ray's SIGTERM handler during its start-up
            quiet_shutdown(ray)
            raise Stopped(signal.SIGTERM) from None
        except Exception as e:  # ConnectionError, RuntimeError, ValueError ... for a cluster Ray cannot reach
            quiet_shutdown(ray)  # whatever of a local Ray had started
            where = f"Ray at {address}" if address else "a local Ray"
            detail = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise RayError(f"cannot start {where}: {detail}") from None
        for s in signals:
            signal.signal(s, stop.note)
        try:
            stop.check()
            yield
        finally:
            quiet_shutdown(ray)
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)


def quiet_shutdown(ray: Any) -> None:
    with c_stderr_captured():
        ray.shutdown()


def start_actors(ray: Any, workers: int, threads: int, gpus_each: int, estimator: dict, save_rectified: bool,
                 ply: bool, depth_scale: float, stop: StopRequest) -> list:
    """``workers`` actors, each ready (its estimator built), or a RayError saying why the first could not be."""
    actor = ray.remote(max_restarts=-1, max_task_retries=MAX_TASK_RETRIES, num_cpus=threads,
                       num_gpus=gpus_each)(PairWorker)
    actors = [actor.remote(estimator, threads, save_rectified, ply, depth_scale) for _ in range(workers)]
    refs = [a.ready.remote() for a in actors]
    while refs:
        done, refs = ray.wait(refs, num_returns=len(refs), timeout=WAIT_S)
        stop.check()
        for error in ray.get(done):
            if error is not None:
                raise RayError(error)
    return actors


def check_resources(ray: Any, workers: int, threads: int, gpus_each: int, address: str) -> None:
    """An actor the cluster has no room for would wait forever: refused up front instead."""
    total = ray.cluster_resources()
    for name, need in (("CPU", workers * threads), ("GPU", workers * gpus_each)):
        have = int(total.get(name, 0))
        if need > have:
            raise RayError(f"Ray at {address} has {have} {name}s, {workers} workers need {need}; give fewer "
                           f"--workers or --threads-per-worker")


class Dispatcher:
    """Keeps every actor fed with up to PAIRS_PER_ACTOR pairs and hands back finished pairs as they come."""

    def __init__(self, ray: Any, actors: list, stop: StopRequest) -> None:
        self.ray, self.actors, self.stop = ray, actors, stop
        self.held: dict[Any, tuple[int, tuple]] = {}  # ref -> (actor index, pair)

    def submit(self, pair: tuple, rows: Any) -> None:
        busy = [0] * len(self.actors)
        for index, _ in self.held.values():
            busy[index] += 1
        index = busy.index(min(busy))
        # Actors may not share the driver's working folder: paths go as absolute ones, video frames as arrays.
        stem, left, right = (str(v.resolve()) if isinstance(v, Path) else v for v in pair[:3])
        self.held[self.actors[index].run.remote(stem, left, right, rows)] = (index, pair)

    def full(self) -> bool:
        return len(self.held) >= PAIRS_PER_ACTOR * len(self.actors)

    def finished(self) -> Iterator[tuple[tuple, dict]]:
        """(pair, what the actor returned) for each pair that ends within WAIT_S; a pair Ray gave up on (its actor
        died MAX_TASK_RETRIES + 1 times on it) comes back as an error."""
        done, _ = self.ray.wait(list(self.held), num_returns=1, timeout=WAIT_S)
        self.stop.check()
        for ref in done:
            _, pair = self.held.pop(ref)
            try:
                yield pair, self.ray.get(ref)
            except self.ray.exceptions.RayError as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                yield pair, {"error": f"Ray gave up on the pair ({type(e).__name__}: {first})"}


def run_batch(pairs: Iterable[tuple], *, output: Path, manifest: Manifest, address: str | None, workers: int | None,
              threads: int, gpus_each: int, estimator: dict, save_rectified: bool, ply: bool, depth_scale: float,
              from_video: bool, on_started, on_written, on_failed, on_skipped) -> dict:
    """Run ``pairs`` (stem, left, right, left name, right name) on Ray; returns the counts for the summary.

    The driver calls ``on_started()`` once the actors are ready, ``on_written(pair, written paths, summary)`` or
    ``on_failed(pair, message)`` as each pair ends, and ``on_skipped(pair)`` for a pair the manifest shows complete
    (a video's first frame still runs then, for its row fit, but is not written again).
    """
    ray = import_ray()
    if workers is None:
        workers = max(1, (os.cpu_count() or 1) // threads) if address is None else None
    cpus = max(os.cpu_count() or 1, (workers or 1) * threads)
    gpus = (workers or 0) * gpus_each if address is None else None
    counts = {"complete_before": [], "written": 0, "workers": workers, "start_s": None}
    started = time.perf_counter()
    stop = StopRequest()
    with ray_started(ray, address, cpus, gpus, stop):
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)) // threads)
            counts["workers"] = workers
        if address is not None:
            check_resources(ray, workers, threads, gpus_each, address)
        actors = start_actors(ray, workers, threads, gpus_each, estimator, save_rectified, ply, depth_scale, stop)
        dispatcher = Dispatcher(ray, actors, stop)
        counts["start_s"] = round(time.perf_counter() - started, 3)
        on_started()

        def finish(pair: tuple, answer: dict, write: bool = True) -> None:
            if "error" in answer:
                on_failed(pair, answer["error"])
                return
            if write:
                stem, _, _, l_name, r_name = pair
                # A stop is raised only between Ray calls (StopRequest), never between a pair's files and its line.
                written = write_files(answer["files"], output)
                manifest.record(stem, l_name, r_name, answer["files"])
                counts["written"] += 1
                on_written(pair, written, answer["summary"])

        rows = None
        for i, pair in enumerate(pairs):
            stop.check()  # also while a long run of complete pairs is skipped
            stem, _, _, l_name, r_name = pair
            complete = manifest.is_complete(stem, l_name, r_name)
            if complete:
                counts["complete_before"].append(stem)
                on_skipped(pair)
            if from_video and i == 0:
                dispatcher.submit(pair, None)
                while dispatcher.held:
                    for done, answer in dispatcher.finished():
                        rows = answer.get("rows")
                        finish(done, answer, write=not complete)
                continue
            if complete:
                continue
            while dispatcher.full():
                for done, answer in dispatcher.finished():
                    finish(done, answer)
            dispatcher.submit(pair, rows)
        while dispatcher.held:
            for done, answer in dispatcher.finished():
                finish(done, answer)
        counts["elapsed_s"] = round(time.perf_counter() - started, 3)
    return counts


def job_settings(options: dict, save_rectified: bool, ply: bool, depth_scale: float, stacked: str | None) -> dict:
    """What the manifest keeps of the options: those that change an output file, paths made absolute."""
    from .cli import absolute
    from .session import default_model_path

    kept = {k: v for k, v in options.items() if k not in ("alignment_check", "max_pixels")}
    kept["model"] = kept.get("model") or default_model_path()
    for key in ("model", "calib"):
        if kept.get(key) is not None:
            kept[key] = absolute(kept[key])
    return {**kept, "save_rectified": save_rectified, "ply": ply, "depth_scale": depth_scale, "stacked": stacked}


def run_on_ray(pairs: Iterable[tuple], total: int | None, options: dict, *, output: Path, address: str | None,
               workers: int | None, threads: int, save_rectified: bool, ply: bool, depth_scale: float,
               stacked: str | None, from_video: bool, skipped: list[tuple[Path, str]], as_json: bool) -> None:
    """The command's Ray run: progress (pairs done / total, rate, ETA), failures one line each, the --json summary;
    a RayError at the end when pairs failed, so the exit status says so."""
    import json

    import click
    from tqdm import tqdm

    from .cli import PROG, absolute, job_summary, report_pair

    import_ray()  # before anything is read or written: without Ray there is nothing to resume
    settings = job_settings(options, save_rectified, ply, depth_scale, stacked)
    manifest = Manifest(output, settings)
    estimator = {k: (absolute(v) if isinstance(v, Path) else v) for k, v in options.items()}
    gpus_each = 1 if options["provider"] in ("cuda", "tensorrt") else 0
    report: list[dict] = []
    failed: list[dict] = []
    providers: list[str] = []
    bars: list = []  # the progress bar, from the moment the workers are ready

    def started() -> None:
        bars.append(tqdm(total=total, unit="pair", file=sys.stderr, disable=as_json or total == 1))

    def written(pair: tuple, paths: list[Path], stats: dict) -> None:
        providers[:] = stats["providers"]
        report.append(report_pair(bars[0], pair[0], pair[3], pair[4], paths, stats, output, as_json))
        bars[0].update(1)

    def failure(pair: tuple, message: str) -> None:
        failed.append({"left": pair[3], "right": pair[4], "error": message})
        bars[0].write(f"{PROG}: error: {pair[0]}: {message}", file=sys.stderr)
        bars[0].update(1)

    def already_complete(pair: tuple) -> None:
        if bars[0].total is not None:
            bars[0].total -= 1  # a pair complete before is not part of this run's work
            bars[0].refresh()

    try:
        counts = run_batch(pairs, output=output, manifest=manifest, address=address, workers=workers,
                           threads=threads, gpus_each=gpus_each, estimator=estimator, save_rectified=save_rectified,
                           ply=ply, depth_scale=depth_scale, from_video=from_video, on_started=started, on_written=written,
                           on_failed=failure, on_skipped=already_complete)
    finally:
        for bar in bars:
            bar.close()
    run_s = counts["elapsed_s"] - counts["start_s"]
    rate = round(counts["written"] / run_s, 3) if run_s > 0 else None
    ray_doc = {"address": address or "local", "workers": counts["workers"], "threads_per_worker": threads,
               "start_s": counts["start_s"], "elapsed_s": counts["elapsed_s"], "pairs_per_s": rate}
    if as_json:
        doc = {**job_summary(output, settings["model"], providers, report, skipped), "ray": ray_doc,
               "complete_before": counts["complete_before"], "failed": failed}
        click.echo(json.dumps(doc, indent=2, allow_nan=False))
    else:
        click.echo(f"{counts['written']} written, {len(counts['complete_before'])} complete before, {len(failed)} "
                   f"failed; {rate or 0:.2f} pairs/s after a {counts['start_s']:.1f} s start ({counts['workers']} "
                   f"workers x {threads} threads)")
    if failed:
        raise RayError(f"{len(failed)} of {len(failed) + counts['written']} pairs failed (named above); a re-run with "
                       "the same options does only the missing ones", output)
