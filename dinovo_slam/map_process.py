"""The map service (backend + loop module, dinovo_slam/mapping.py) in a worker process.

Why a process: the gtsam wrapper holds the GIL during `ISAM2.update`, so a worker thread would stop the
frontend for every update and for the full re-seed after a loop closure (seconds on a long map).

Protocol (two multiprocessing queues, messages handled strictly in order by the worker):
- to the worker: ("frame", index, grey image) for the loop module; ("batch", seq, batch, frame, applied);
  ("call", request id, method name, args) for a synchronous query of the service; ("stop", request id).
- from the worker: ("ready", None) or ("fatal", exception) once at start; ("ack", seq, correction, error)
  per batch; ("reply", request id, value, error) per call.

Determinism: the correction computed after the batch submitted at frame t is applied to the frontend at
frame t + `backend.process_lag_frames` (`due`), never earlier or later, so a run's result does not depend on
how fast the worker was. The frontend waits only if the worker has not acknowledged that batch by then; the
waits are measured (`stats()["wait_s_total"]`). With `process_lag_frames=0` the frontend never waits (for a
live camera, where waiting means dropped frames): a correction is applied when it arrives, so the result
depends on timing, and a worker slower than the frames falls further and further behind.
"""
from __future__ import annotations

import collections
import logging
import logging.handlers
import multiprocessing as mp
import os
import pickle
import queue
import signal
import time
from typing import Any

import numpy as np

from .config import Config
from .errors import DinovoError
from .mapping import Correction, MapService
from .threads import limit_threads
from .types import Estimate, FactorBatch, FlowEstimator, Intrinsics

log = logging.getLogger("dinovo_slam.map_process")

WORKER_THREADS = 1
POLL_S = 0.5  # how often a waiting side checks that the other one is still alive
STOP_TIMEOUT_S = 120.0  # for the worker to finish queued work and exit before it is killed
# imported once by the fork server, so that each run's worker starts in milliseconds
PRELOAD = ["dinovo_slam.mapping", "dinovo_slam.backend", "dinovo_slam.backend.pose_graph", "dinovo_slam.loop.closer",
           "dinovo_slam.loop.proximity"]


class MapWorkerError(DinovoError):
    """The map worker process failed to start or died."""


def _context():
    ctx = mp.get_context("forkserver")  # a clean process: no fork of torch's thread pools
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _sendable(exc: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - an exception type that does not pickle: keep its text
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class _OutboxHandler(logging.handlers.QueueHandler):
    """Sends the worker's log records to the pipeline (formatted here: arguments may not pickle)."""

    def enqueue(self, record: logging.LogRecord) -> None:
        self.queue.put(("log", record))


def _serve(inbox, outbox, cfg: Config, intrinsics: Intrinsics, flow: FlowEstimator | None,
           parent: int, log_level: int) -> None:
    """The worker's main loop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the pipeline decides
    root = logging.getLogger()
    root.handlers[:] = [_OutboxHandler(outbox)]
    root.setLevel(log_level)
    logging.getLogger("dinovo_slam").setLevel(log_level)
    try:
        service = MapService(cfg, intrinsics, flow)
    except BaseException as exc:  # noqa: BLE001 - reported to the pipeline, which raises it
        outbox.put(("fatal", _sendable(exc)))
        return
    # one core is the worker's (the frontend has the others: pipeline.frontend_threads); numpy's and scipy's
    # BLAS would otherwise start a thread per core (on the tour, half a core of sgemm beside the frontend).
    # After the service is built: its imports loaded scipy's
    limit_threads(WORKER_THREADS)
    outbox.put(("ready", service.loop_enabled))
    failed: BaseException | None = None
    while True:
        try:
            msg = inbox.get(timeout=POLL_S)
        except queue.Empty:
            if not _alive(parent):  # the pipeline is gone (its parent is the fork server, not the pipeline)
                return
            continue
        kind = msg[0]
        if kind == "frame":
            try:
                service.observe_frame(msg[1], msg[2])
            except Exception as exc:  # noqa: BLE001 - reported with the next batch
                failed = failed or exc
        elif kind == "batch":
            _, seq, batch, frame, applied = msg
            if failed is not None:
                outbox.put(("ack", seq, None, _sendable(failed)))
                continue
            try:
                outbox.put(("ack", seq, service.add_batch(batch, frame, applied), None))
            except Exception as exc:  # noqa: BLE001
                log.exception("map worker: batch %d failed", seq)
                failed = exc
                outbox.put(("ack", seq, None, _sendable(exc)))
        elif kind == "call":
            _, rid, name, args = msg
            try:
                outbox.put(("reply", rid, getattr(service, name)(*args), None))
            except Exception as exc:  # noqa: BLE001
                outbox.put(("reply", rid, None, _sendable(exc)))
        elif kind == "stop":
            error = None
            try:
                service.close()
            except Exception as exc:  # noqa: BLE001 - reported; the worker exits either way
                log.exception("map worker: closing the map failed")
                error = _sendable(exc)
            outbox.put(("reply", msg[1], None, error))
            return


class MapProcess:
    """The pipeline's handle on a map service in a worker process (`MapHandle`, as `InlineMap`)."""

    mode = "process"

    def __init__(self, cfg: Config, intrinsics: Intrinsics, flow: FlowEstimator | None = None) -> None:
        self.lag = int(cfg.backend.process_lag_frames)
        ctx = _context()
        self._inbox, self._outbox = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_serve, name="dinovo-map", daemon=True,
                                 args=(self._inbox, self._outbox, cfg, intrinsics, flow, os.getpid(),
                                       logging.getLogger("dinovo_slam").getEffectiveLevel()))
        t0 = time.perf_counter()
        self._proc.start()
        self._closed = False
        self._acks: dict[int, tuple[Correction | None, BaseException | None]] = {}
        self._replies: dict[int, tuple[Any, BaseException | None]] = {}
        self._queued: collections.deque[tuple[int, int, int | None]] = collections.deque()  # seq, count, frame
        self._seq = 0
        self._rid = 0
        self.applied = 0
        self.applied_log: list[dict[str, Any]] = []
        self.waits: list[tuple[int, float]] = []  # (frame count, seconds) the frontend waited
        self.final_wait_s = 0.0
        self._blocked_s = 0.0  # since the last take_blocked_s: the waits of `due`, not its message pumping
        kind, value = self._get_start()
        if kind == "fatal":
            self._proc.join(timeout=10)
            raise value
        self.loop_enabled = bool(value)
        self.start_s = time.perf_counter() - t0

    # --- messages -------------------------------------------------------------------------------------
    def _get(self) -> tuple:
        while True:
            try:
                return self._outbox.get(timeout=POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise MapWorkerError(f"the map worker process died (exit code {self._proc.exitcode}); "
                                         "the backend's estimate is lost") from None

    def _get_start(self) -> tuple:
        while True:
            msg = self._get()
            if msg[0] in ("ready", "fatal"):
                return msg[0], msg[1]
            self._handle(msg)

    def _handle(self, msg: tuple) -> None:
        if msg[0] == "ack":
            self._acks[msg[1]] = (msg[2], msg[3])
        elif msg[0] == "reply":
            self._replies[msg[1]] = (msg[2], msg[3])
        elif msg[0] == "log":  # the worker's log records go where the pipeline's go (console, log.txt)
            record = msg[1]
            logging.getLogger(record.name).handle(record)

    def _pump_until(self, done) -> None:
        while not done():
            self._handle(self._get())

    def _pump_available(self) -> None:
        while True:
            try:
                msg = self._outbox.get_nowait()
            except queue.Empty:
                return
            self._handle(msg)

    # --- the handle's interface -----------------------------------------------------------------------
    def observe_frame(self, index: int, gray: np.ndarray) -> None:
        """A grey frame for the loop module (the pipeline sends them only when it is on)."""
        self._inbox.put(("frame", int(index), gray))

    def submit(self, batch: FactorBatch, frame: int | None, count: int) -> None:
        """Queue a batch; `count` is the number of frames tracked so far (the clock of the lag)."""
        self._inbox.put(("batch", self._seq, batch, frame, self.applied))
        self._queued.append((self._seq, count, frame))
        self._seq += 1

    def due(self, count: int) -> list[Correction]:
        """Corrections the frontend must apply at frame count `count`: those of the batches submitted
        `lag` frames ago or earlier (waiting for the worker if it has not got that far)."""
        out: list[Correction] = []
        self._pump_available()
        if self.lag == 0:  # never wait: whatever the worker has finished, in order
            while self._queued and self._queued[0][0] in self._acks:
                out += self._take(count)
            return out
        while self._queued and self._queued[0][1] <= count - self.lag:
            seq = self._queued[0][0]
            if seq not in self._acks:
                t0 = time.perf_counter()
                self._pump_until(lambda: seq in self._acks)
                self.waits.append((count, time.perf_counter() - t0))
                self._blocked_s += self.waits[-1][1]
            out += self._take(count)
        return out

    def take_blocked_s(self) -> float:
        """Seconds the frontend waited for the worker since the last call (the timeline's map_wait_s)."""
        out, self._blocked_s = self._blocked_s, 0.0
        return out

    def drain(self) -> list[Correction]:
        """Every outstanding correction (the end of the run: nothing is left to track)."""
        t0 = time.perf_counter()
        out: list[Correction] = []
        while self._queued:
            seq = self._queued[0][0]
            self._pump_until(lambda: seq in self._acks)
            out += self._take(None)
        self.final_wait_s += time.perf_counter() - t0
        return out

    def _take(self, count: int | None) -> list[Correction]:
        seq, submitted, frame = self._queued.popleft()
        correction, error = self._acks.pop(seq)
        if error is not None:
            raise error
        if correction is None:
            return []
        self.applied += 1
        self.applied_log.append(dict(batch_frame=frame, submitted_at=submitted, applied_at=count,
                                     loops=correction.loops))
        return [correction]

    def _call(self, name: str, *args: Any) -> Any:
        """Run a service method in the worker, after everything queued before it; wait for its result
        (the message protocol's name for it: the typed methods below are the interface)."""
        if self._closed:
            raise MapWorkerError("the map worker is closed")
        rid = self._rid
        self._rid += 1
        self._inbox.put(("call", rid, name, args))
        t0 = time.perf_counter()
        self._pump_until(lambda: rid in self._replies)
        self.final_wait_s += time.perf_counter() - t0
        value, error = self._replies.pop(rid)
        if error is not None:
            raise error
        return value

    def finish(self) -> float:
        return self._call("finish")

    def new_segment(self) -> None:
        self._call("new_segment")

    def estimate(self) -> Estimate | None:
        return self._call("estimate")

    def full_estimate(self) -> Estimate | None:
        return self._call("full_estimate")

    def keyframe_poses(self) -> dict[int, np.ndarray] | None:
        return self._call("keyframe_poses")

    def backend_stats(self) -> dict[str, Any] | None:
        return self._call("backend_stats")

    def loop_summary(self, metres_per_unit: float | None) -> list[dict[str, Any]]:
        return self._call("loop_summary", metres_per_unit)

    def loop_stats(self) -> dict[str, Any]:
        return self._call("loop_stats")

    def observation_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._call("observation_arrays")

    def timeline_rows(self) -> list[dict[str, Any]]:
        return self._call("timeline_rows")

    def worker_peak_rss_mb(self) -> float | None:
        return self._call("peak_rss_mb")

    def stats(self) -> dict[str, Any]:
        w = np.array([s for _, s in self.waits])
        return {"mode": self.mode, "lag_frames": self.lag, "start_s": round(self.start_s, 3),
                "corrections_applied": self.applied, "corrections": self.applied_log,
                "waits": int((w > 1e-3).sum()), "wait_s_total": float(w.sum()) if w.size else 0.0,
                "wait_s_max": float(w.max()) if w.size else 0.0, "final_wait_s": round(self.final_wait_s, 3),
                "longest_waits": [dict(frame=c, s=round(t, 3)) for c, t in sorted(self.waits, key=lambda x: -x[1])[:5]]}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc.is_alive():
                rid = self._rid
                self._rid += 1
                self._inbox.put(("stop", rid))
                deadline = time.monotonic() + STOP_TIMEOUT_S
                while rid not in self._replies and time.monotonic() < deadline and self._proc.is_alive():
                    try:
                        msg = self._outbox.get(timeout=POLL_S)
                    except queue.Empty:
                        continue
                    if msg[0] == "reply":
                        self._replies[msg[1]] = (msg[2], msg[3])
            self._proc.join(timeout=10)
        finally:
            if self._proc.is_alive():
                log.warning("the map worker did not stop; killing it")
                self._proc.kill()
                self._proc.join(timeout=10)
            for q in (self._inbox, self._outbox):
                q.cancel_join_thread()  # what the stopped worker did not read must not block our exit
                q.close()
