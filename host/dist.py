"""Frames over Dask (the optional extra: pip install 'patchcl[dist]'): a sequence's frames sent to
the workers of a dask.distributed cluster, each worker holding one Renderer for all its frames.

    patchcl render scenes/turntable.json --frames 1-24 -o out/t.%04d.png --workers 2
    patchcl render scenes/turntable.json --frames 1-24 -o out/t.%04d.png --scheduler tcp://HOST:8786

--workers N starts a LocalCluster on this machine (N processes of one thread, each declaring the
resource opencl=1 and given an equal share of PoCL's threads); --scheduler uses a running cluster.
Where every worker declares the resource "opencl" (dask worker ... --resources opencl=1, one
worker per device, its device chosen by PYOPENCL_CTX or --device), each runs one frame at a time.

The client builds each frame's scene (a few KB: the patches, with absolute paths to textures and
shadow maps, which the workers must see) and keeps 2 frames per worker in flight. --write-on
workers (the default): a worker writes its frame's files itself (atomically, as every write), so
the output folder must be the same path on every worker: this machine, or a shared filesystem;
--write-on client: the arrays come back and this process writes them on its writer thread.
A lost worker's frames are rendered again elsewhere (the scheduler reschedules them, up to
distributed.scheduler.allowed-failures times); frames are deterministic, so a frame is the same
whichever worker rendered it. The log is in the order frames finish.
"""
import logging
import os
import signal
import time
import uuid
import warnings

from .batch import BatchError, Report, Writer, _reason, to_render

RESOURCE = "opencl"
CONNECT_SECONDS = 30     # to reach a scheduler, and for its first worker to join
IN_FLIGHT = 2            # frames a worker, so that none waits between frames
WRITE_ON = ("workers", "client")


def _distributed():
    try:
        import distributed
    except ImportError:
        raise BatchError("--workers and --scheduler need Dask: pip install 'patchcl[dist]' (in a clone: "
                         "pip install '.[dist]'); without them the frames render here, one after another") from None
    return distributed


class Cluster:
    """A dask.distributed Client: to a LocalCluster of `workers` processes, or to `scheduler`."""

    def __init__(self, workers=None, scheduler=None):
        distributed = _distributed()
        self.cluster, self._environ = None, None
        if scheduler:
            try:
                self.client = distributed.Client(scheduler, timeout=CONNECT_SECONDS, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as e:
                raise BatchError(f"--scheduler {scheduler}: cannot connect ({' '.join(str(e).split())}); start "
                                 f"one with 'dask scheduler'") from None
            try:
                self.client.wait_for_workers(1, timeout=CONNECT_SECONDS)
            except TimeoutError:
                self.client.close()
                raise BatchError(f"--scheduler {scheduler}: no worker joined in {CONNECT_SECONDS} s; start one "
                                 f"with 'dask worker {scheduler} --nthreads 1 --resources {RESOURCE}=1'") from None
        else:
            if not workers >= 1:
                raise BatchError(f"--workers {workers}: expected a number of worker processes >= 1")
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
            threads = max(1, cores // workers)   # PoCL's threads shared out, not oversubscribed
            self._environ = dict(os.environ)   # Dask's nannies set OMP_NUM_THREADS and more here for their workers
            try:
                self.cluster = distributed.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, resources={RESOURCE: 1},
                    dashboard_address=None, env={"POCL_MAX_PTHREAD_COUNT": str(threads)}, preload=[__name__])
            except (RuntimeError, OSError) as e:   # a worker process that cannot start (e.g. no __main__ file)
                raise BatchError(f"--workers {workers}: the local Dask cluster did not start ({e}; a script must "
                                 f"call it under if __name__ == '__main__')") from None
            finally:
                self._restore_environ()
            try:
                self.client = distributed.Client(self.cluster, set_as_default=False)
            except BaseException:
                self.cluster.close()
                raise
        try:
            self.info = self.client.run(worker_info)
        except Exception as e:  # noqa: BLE001 - a worker without patchcl, reported as such
            self.close()
            raise BatchError(f"a worker cannot run patchcl ({type(e).__name__}: {e}): install patchcl on every "
                             f"worker's Python") from None
        from . import __version__
        other = sorted({f"{v} on {w}" for w, v in self.info.items() if v != __version__})
        if other:
            warnings.warn(f"workers run another patchcl than this {__version__} ({', '.join(other[:3])}): their "
                          f"frames may differ from this machine's")
        infos = self.client.scheduler_info()["workers"].values()
        self.resources = {RESOURCE: 1} if all(RESOURCE in w.get("resources", {}) for w in infos) else None

    def close(self):
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                try:
                    self.cluster.close()
                finally:
                    self._restore_environ()

    def _restore_environ(self):
        """Undo what Dask's nannies set in this process's environment (they set it again at a restart)."""
        for key in set(os.environ) - set(self._environ):
            del os.environ[key]
        os.environ.update({k: v for k, v in self._environ.items() if os.environ.get(k) != v})

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def dask_setup(worker):
    """Dask's preload hook, in each LocalCluster worker as it starts: a terminal's Ctrl-C reaches the
    workers too, and is the client's to act on (it closes the cluster), not a traceback in each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.getLogger("distributed.worker.state_machine").setLevel(logging.ERROR)   # "cancelled" after it


def worker_info():
    from . import __version__
    return __version__


def render_task(frame, scene, options, outputs, write_on):
    """On a worker: render the frame on this process's Renderer; write its outputs
    [(path, channels, ours_from_rib)] (write_on "workers") or return the result. A dict: frame,
    worker, ms, stats, result (or None), reason (a failure's, else None)."""
    import distributed

    from . import render
    from .output import write_output
    worker = distributed.get_worker().address
    out = {"frame": frame, "worker": worker, "ms": None, "stats": None, "result": None, "reason": None}
    try:
        t0 = time.perf_counter()
        result = render(scene, options)
        out["ms"], out["stats"] = 1e3 * (time.perf_counter() - t0), result.stats
        if write_on == "workers":
            for path, channels, ours_from_rib in outputs:
                write_output(path, result, channels, ours_from_rib, aovs=options.aovs)
        else:
            out["result"] = result
    except (ValueError, RuntimeError, OSError) as e:   # the device's, the scene's or the disk's: the frame's
        out["reason"] = _reason(e) + (f" (on {worker})" if isinstance(e, OSError) else "")
    return out


def render_frames_dask(jobs, options, cluster, *, write_on="workers", overwrite=False, quiet=False,
                       json_log=None, write=None, say=None, done=None):
    """render_frames (host/batch.py) on the cluster's workers: the same jobs [(frame, scene getter,
    [(path, (channels, ours_from_rib))])], skipping and reporting, the same summary. write(path,
    result, how) writes on the client (default: output.write_output); done(paths), if given, is
    called for each frame whose files are written."""
    if write_on not in WRITE_ON:
        raise BatchError(f"--write-on {write_on!r}: expected workers or client")
    if write is None:
        from .output import write_output
        write = lambda path, result, how: write_output(path, result, *how, aovs=options.aovs)   # noqa: E731
    distributed = _distributed()
    client = cluster.client
    report = Report(len(jobs), quiet, json_log, say)
    writer = Writer() if write_on == "client" else None
    run = uuid.uuid4().hex[:8]
    flying = {}      # future key -> (job index, frame, paths, outputs, future)
    written = {}     # job index -> (frame, paths, ms, stats, worker) of frames on the client's writer
    todo = iter(enumerate(jobs))
    finished = distributed.as_completed(loop=client.loop)
    width = IN_FLIGHT * max(1, len(client.scheduler_info()["workers"]))

    def submit_next():
        for k, (frame, get_scene, outputs) in todo:
            paths = to_render(frame, outputs, overwrite, report)
            if paths is None:
                continue
            try:
                scene = get_scene()
            except (ValueError, RuntimeError, OSError) as e:
                report.failed(frame, paths, e)
                continue
            far = [(os.path.abspath(p), channels, m) for p, (channels, m) in outputs]
            future = client.submit(render_task, frame, scene, options, far, write_on, key=f"patchcl-{run}-{k}",
                                   pure=False, resources=cluster.resources)
            flying[future.key] = (k, frame, paths, outputs, future)
            finished.add(future)
            return True
        return False

    def rendered(frame, paths, ms, stats, worker):
        report.rendered(frame, paths, ms, stats, worker)
        if done is not None:
            done(paths)

    def collect():
        for k, error, _ in writer.results() if writer else ():
            frame, paths, ms, stats, worker = written.pop(k)
            if error is None:
                rendered(frame, paths, ms, stats, worker)
            else:
                report.failed(frame, paths, error, worker)

    try:
        for _ in range(width):
            if not submit_next():
                break
        for future in finished:
            k, frame, paths, outputs, _ = flying.pop(future.key)
            try:
                out = future.result()
            except Exception as e:  # noqa: BLE001 - KilledWorker and the like: the frame's failure
                out = {"reason": f"{type(e).__name__}: {' '.join(str(e).split())}", "worker": None}
            if out["reason"] is not None:
                report.failed(frame, paths, out["reason"], out["worker"])
            elif writer is None:
                rendered(frame, paths, out["ms"], out["stats"], out["worker"])
            else:
                written[k] = (frame, paths, out["ms"], out["stats"], out["worker"])
                writer.submit(k, lambda r=out["result"], outputs=outputs: [write(p, r, how) for p, how in outputs])
            collect()
            submit_next()
    finally:
        if flying:   # an interrupt: the frames not yet back are dropped
            client.cancel([f for *_, f in flying.values()])
        if writer is not None:
            writer.close()   # the frames that came back are written whole, also on an interrupt
            collect()
        summary = report.close()
    return summary
