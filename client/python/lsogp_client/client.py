"""The Python client of the lsogp learner service (iceoryx2 shared memory)."""

from __future__ import annotations

import ctypes
import json
import math
import secrets
import signal
import threading
import time
from typing import Any, Dict, Optional, Tuple

import iceoryx2 as iox2
import numpy as np
from numpy.typing import ArrayLike

from . import wire

_IOX2_ERRORS = tuple(
    getattr(iox2, n) for n in dir(iox2) if n.endswith(("Error", "Failure")) and isinstance(getattr(iox2, n), type)
)


class LsogpError(Exception):
    """Base class of the client's errors."""


class LsogpTimeout(LsogpError):
    """No answer within the call's timeout: the service is gone, restarting or overloaded."""


class LsogpServiceNotFound(LsogpError):
    """No service of that name appeared within the timeout."""


class LsogpDimensionError(LsogpError):
    """An input or output has the wrong length for the running model."""


class LsogpIpcError(LsogpError):
    """An iceoryx2 operation failed (a port could not be created, a loan or send failed)."""


class LsogpIngestTimeout(LsogpTimeout):
    """:meth:`Client.learn_batch` got no answer to a request sent 3 times. ``report`` covers
    the rows acknowledged before it (``report["rows"]`` of them, from the first): call
    ``learn_batch`` again with the rows from there on; the unanswered request's rows keep their
    sequence numbers, so none is learned twice."""

    def __init__(self, message: str, report: Dict[str, int]):
        super().__init__(message)
        self.report = report


class LsogpCapacityError(LsogpError):
    """The service is at its client limit (``lsogp-service --max-clients``): close another
    client or start the service with a higher limit."""


def _port(create, what: str):
    """Create a port; a full service raises :class:`LsogpCapacityError`."""
    try:
        return create()
    except _IOX2_ERRORS as e:
        if "ExceedsMax" in f"{e!r} {e}":
            raise LsogpCapacityError(
                f"the service accepts no more {what}, all are taken (close a client, or start "
                "lsogp-service with a higher --max-clients)"
            ) from e
        raise LsogpIpcError(f"cannot create the client's {what} port: {e!r}") from e


class LsogpRejected(LsogpError):
    """The service answered with an error status (bad input, bad version, ...)."""

    def __init__(self, status: int):
        self.status = status
        super().__init__(f"the service refused the request: {wire.STATUS_NAMES.get(status, status)}")


def _service_name(name: str, part: str) -> "iox2.ServiceName":
    try:
        return iox2.ServiceName.new(f"{name}/{part}")
    except _IOX2_ERRORS as e:
        raise ValueError(f"{name!r} is not a valid service name") from e


class _KeepPythonSignals:
    """iceoryx2 installs its own SIGINT/SIGTERM handlers when it creates a node or shared
    memory, which only record the signal: Python would no longer see Ctrl-C. This restores
    Python's handlers afterwards (main thread only; elsewhere signals go to the main thread)."""

    def __enter__(self):
        self.main = threading.current_thread() is threading.main_thread()
        if self.main:
            self.saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        if self.main:
            for sig, h in self.saved.items():
                if h is not None:
                    signal.signal(sig, h)


class Client:
    """A connection to one learner service, model name ``name`` (the service's ``--name``).

    ``timeout`` (seconds) bounds the wait for the service at connection and every call after.
    Each client is one sample stream with its own sequence numbers, so ``jacobian(x,
    min_learned_seq=seq)`` is answered once the sample ``seq`` returned by :meth:`learn` has
    been learned.
    """

    def __init__(self, name: str, timeout: float = 1.0, connect_timeout: Optional[float] = None):
        """Connect, waiting up to ``connect_timeout`` (default: ``timeout``) seconds for the
        service; ``timeout`` is then the limit of every call."""
        self.name = name
        self.timeout = _check_timeout(timeout)
        wait = self.timeout if connect_timeout is None else _check_timeout(connect_timeout)
        self._closed = False
        self._wake = None
        self._publisher = self._client = self._batch_client = None
        self._ingest = self._ingest_client = None
        try:
            with _KeepPythonSignals():
                self._connect(name, wait)
        except BaseException:
            self.close()
            raise

    def _connect(self, name: str, wait: float) -> None:
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        try:
            self._node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        except _IOX2_ERRORS as e:
            raise LsogpIpcError(f"cannot create an iceoryx2 node: {e!r}") from e
        # iceoryx2 installs its signal handlers once, lazily, at the first call that asks for
        # them (a node's wait, the zeroing of a new shared-memory segment): make that happen
        # now, inside _KeepPythonSignals, so Python's handlers put back after it stay. Were it
        # to happen at a later loan, Ctrl-C would be recorded by iceoryx2 and never raise.
        try:
            self._node.wait(iox2.Duration.from_millis(0))
        except Exception:
            pass  # a termination request recorded already: Python's handler is back after
        samples_name = _service_name(name, "samples")
        deadline = time.monotonic() + wait
        while True:
            try:
                self._samples = (
                    self._node.service_builder(samples_name)
                    .publish_subscribe(wire.Sample)
                    .enable_safe_overflow(True)
                    .open()
                )
                self._query = self._rr(name, "query", wire.Request, wire.Response).open()
                self._batch = (
                    self._rr(
                        name,
                        "batch",
                        iox2.Slice[ctypes.c_double],
                        iox2.Slice[ctypes.c_double],
                    )
                    .request_header(wire.BatchHeader)
                    .response_header(wire.BatchHeader)
                    .open()
                )
                break
            except _IOX2_ERRORS as e:  # iceoryx2 raises one exception type per open failure
                if "ExceedsMaxNumberOfNodes" in f"{e!r} {e}":
                    raise LsogpCapacityError(
                        f"the service {name!r} accepts no more processes (iceoryx2 nodes), all are taken"
                    ) from e
                if time.monotonic() >= deadline:
                    raise LsogpServiceNotFound(
                        f"no lsogp service named {name!r} (is lsogp-service running with --name {name}?)"
                    ) from e
                time.sleep(0.005)
        # The publisher first: it is what --max-clients counts.
        self._publisher = _port(lambda: self._samples.publisher_builder().create(), "publishers on N/samples")
        self._batch_client = _port(
            lambda: self._batch.client_builder().initial_max_slice_len(wire.MAX_BATCH * wire.MAX_DX).create(),
            "clients on N/batch",
        )
        self._client = _port(lambda: self._query.client_builder().create(), "clients on N/query")
        # A request sent before the server port exists reaches no one: wait for the service.
        while (
            self._query.dynamic_config.number_of_servers == 0
            or self._samples.dynamic_config.number_of_subscribers == 0
        ):
            if time.monotonic() >= deadline:
                raise LsogpServiceNotFound(f"the service {name!r} has no learner attached")
            time.sleep(0.001)
        # Unique per client (not from the `random` module, which user code may seed).
        self.stream_id = secrets.randbits(64) | 1
        self._seq = 0
        # learn_batch's rows are a stream of their own (see Client::learn_batch in Rust).
        self._ingest_stream_id = secrets.randbits(64) | 1
        self._ingest_seq = 0
        self._wake_service = None
        self.input_dim = 0
        self.output_dim = 0
        # An event-mode service wakes every 10 ms anyway, so this first call is answered.
        s = self.stats()
        self.input_dim, self.output_dim = int(s["input_dim"]), int(s["output_dim"])
        self._sync_wake(int(s["wait_mode"]))

    def _sync_wake(self, wait_mode: int) -> None:
        """Notify N/wake after every sample and request exactly when the service waits on
        events (wait_mode 1), as the Rust client does."""
        if wait_mode == 1 and self._wake is None:
            with _KeepPythonSignals():
                try:
                    wake = self._node.service_builder(_service_name(self.name, "wake")).event().open()
                except _IOX2_ERRORS as e:
                    raise LsogpIpcError(f"cannot open the wake-up service: {e!r}") from e
                self._wake_service = wake
                self._wake = _port(lambda: wake.notifier_builder().create(), "notifiers on N/wake")
        elif wait_mode != 1 and self._wake is not None:
            self._wake.delete()
            self._wake = None

    def service_available(self) -> bool:
        """Whether a learner is attached (a subscriber on N/samples and a server on N/query).
        A service killed with -9 stays attached until its dead node's resources are removed;
        a restarted service attaches to this client's ports without reconnecting."""
        self._open()
        return (
            self._query.dynamic_config.number_of_servers > 0
            and self._samples.dynamic_config.number_of_subscribers > 0
        )

    def resync(self) -> None:
        """Re-read the service's dimensions and wait mode, after a restart (which may wait
        differently): creates or drops the N/wake notifier to match."""
        s = self.stats()
        self.input_dim, self.output_dim = int(s["input_dim"]), int(s["output_dim"])
        self._sync_wake(int(s["wait_mode"]))

    def _rr(self, name, part, req, resp):
        return self._node.service_builder(_service_name(name, part)).request_response(req, resp)

    def _notify(self, event: int) -> None:
        if self._wake is not None:
            try:
                self._wake.notify_with_custom_event_id(iox2.EventId.new(event))
            except Exception:
                pass  # a missed wake-up only delays the answer to the service's 10 ms tick

    def _await(self, pending):
        deadline = time.monotonic() + self.timeout
        spins = 0
        while True:
            try:
                resp = pending.receive()
            except _IOX2_ERRORS as e:
                raise LsogpIpcError(f"receiving the response failed: {e!r}") from e
            if resp is not None:
                return resp
            if time.monotonic() >= deadline:
                raise LsogpTimeout(f"no answer from the service within {self.timeout} s")
            spins += 1
            if spins > 200:
                time.sleep(0)

    def _open(self) -> None:
        if self._closed:
            raise LsogpError("the client is closed")

    def _check_seq(self, after: Optional[int]) -> Optional[int]:
        if after is None:
            return None
        after = int(after)
        if not 0 <= after <= self._seq:
            raise ValueError(f"min_learned_seq must be in 0..={self._seq} (this client's samples), got {after}")
        return after

    def _call(self, kind: int, x: Optional[np.ndarray] = None, after: Optional[int] = None) -> wire.Response:
        self._open()
        r = wire.Request()
        r.version = wire.PROTOCOL_VERSION
        r.kind = kind
        r.wait_ns = min(int(self.timeout * 1e9), 2**64 - 1)
        if x is not None:
            r.dx = len(x)
            for i, v in enumerate(x):
                r.x[i] = float(v)
        if after is not None:
            r.stream_id = self.stream_id
            r.min_learned_seq = int(after)
        try:
            pending = self._client.loan_uninit().write_payload(r).send()
        except _IOX2_ERRORS as e:
            raise LsogpIpcError(f"sending the request failed: {e!r}") from e
        self._notify(wire.EVENT_REQUEST)
        resp = self._await(pending)
        out = wire.Response.from_buffer_copy(resp.payload().contents)
        if out.status == 0:
            return out
        if out.status == 3:
            raise LsogpDimensionError(f"x has {len(x) if x is not None else 0} components, the running model expects {out.dx}")
        if out.status == 5:
            raise LsogpTimeout(f"sample {after} was not learned within {self.timeout} s")
        raise LsogpRejected(out.status)

    def _check_x(self, x: ArrayLike) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.shape[0] != self.input_dim:
            raise LsogpDimensionError(f"x has {x.shape[0]} components, the running model expects {self.input_dim}")
        return x

    def learn(self, x: ArrayLike, y: ArrayLike) -> int:
        """Publish the sample ``(x, y)``; returns its sequence number (1, 2, ...)."""
        self._open()
        x = self._check_x(x)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        if y.shape[0] != self.output_dim:
            raise LsogpDimensionError(f"y has {y.shape[0]} components, the running model expects {self.output_dim}")
        s = wire.Sample()
        s.version = wire.PROTOCOL_VERSION
        s.dx, s.dy = self.input_dim, self.output_dim
        s.stream_id = self.stream_id
        s.seq = self._seq + 1
        s.timestamp_ns = time.monotonic_ns()
        for i, v in enumerate(x):
            s.x[i] = v
        for i, v in enumerate(y):
            s.y[i] = v
        try:
            self._publisher.loan_uninit().write_payload(s).send()
        except _IOX2_ERRORS as e:
            raise LsogpIpcError(f"publishing the sample failed: {e!r}") from e
        self._notify(wire.EVENT_SAMPLE)
        self._seq += 1
        return self._seq

    def predict(self, x: ArrayLike, min_learned_seq: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
        """Posterior mean and latent variance at ``x``, each of shape ``(d_y,)``, answered once
        sample ``min_learned_seq`` (if given) has been learned."""
        x = self._check_x(x)
        r = self._call(wire.KIND_PREDICT, x, self._check_seq(min_learned_seq))
        dy = r.dy
        return np.array(r.mean[:dy]), np.array(r.var[:dy])

    def jacobian(self, x: ArrayLike, min_learned_seq: Optional[int] = None) -> np.ndarray:
        """The Jacobian of the mean at ``x``, shape ``(d_y, d_x)``, answered once sample
        ``min_learned_seq`` (if given) has been learned."""
        x = self._check_x(x)
        r = self._call(wire.KIND_JACOBIAN, x, self._check_seq(min_learned_seq))
        dx, dy = r.dx, r.dy
        return np.array(r.jacobian[: dx * dy]).reshape(dy, dx)

    def predict_batch(self, xs: ArrayLike) -> Tuple[np.ndarray, np.ndarray]:
        """Predict up to 1024 points in one request: ``xs`` of shape ``(n, d_x)``; returns
        ``(means, vars)`` of shape ``(n, d_y)``."""
        xs = np.ascontiguousarray(xs, dtype=np.float64)
        if xs.ndim != 2 or xs.shape[1] != self.input_dim or xs.shape[0] > wire.MAX_BATCH:
            raise LsogpDimensionError(
                f"xs has shape {xs.shape}, expected (n <= {wire.MAX_BATCH}, {self.input_dim})"
            )
        self._open()
        n, dx, dy = xs.shape[0], self.input_dim, self.output_dim
        try:
            # A larger slice may map new shared memory, which reinstalls iceoryx2's handlers.
            with _KeepPythonSignals():
                req = self._batch_client.loan_slice_uninit(n * dx)
            h = req.user_header().contents
            h.version, h.n, h.dx = wire.PROTOCOL_VERSION, n, dx
            ctypes.memmove(req.payload_ptr, xs.ctypes.data, n * dx * 8)
            pending = req.assume_init().send()
        except _IOX2_ERRORS as e:
            raise LsogpIpcError(f"sending the batch failed: {e!r}") from e
        self._notify(wire.EVENT_REQUEST)
        resp = self._await(pending)
        rh = resp.user_header().contents
        if rh.status != 0:
            raise LsogpRejected(rh.status)
        # The Python binding's slice length is in bytes.
        size = resp.payload().len()
        if rh.n != n or rh.dy != dy or size != n * 2 * dy * 8:
            raise LsogpIpcError(
                f"batch response for {rh.n} points of {rh.dy} outputs with {size} bytes, expected {n} x {dy}"
            )
        buf = (ctypes.c_double * (n * 2 * dy)).from_address(resp.payload_ptr)
        out = np.ctypeslib.as_array(buf).copy().reshape(n, 2, dy)
        return out[:, 0, :].copy(), out[:, 1, :].copy()

    def learn_batch(self, xs: ArrayLike, ys: ArrayLike) -> Dict[str, int]:
        """Learn ``n`` samples acknowledged (``xs`` of shape ``(n, d_x)``, ``ys`` of shape
        ``(n, d_y)``): returns once the service has processed every row, so nothing is dropped
        and later queries see them all. Sends up to 1024 rows per request on ``N/ingest``;
        a request whose answer does not come within the timeout is sent again (the same rows
        and seqs, never learned twice) up to 3 times, then :class:`LsogpIngestTimeout` (whose
        ``report`` says how far it got: resume from ``report["rows"]``, on this client; any other
        error carries the same ``.report``). Set the timeout above
        the time the service takes to learn 1024 rows. Returns
        ``{"rows", "learned", "rejected", "duplicates", "resent", "learned_total"}``."""
        self._open()
        dx, dy = self.input_dim, self.output_dim
        xs = np.ascontiguousarray(xs, dtype=np.float64)
        ys = np.ascontiguousarray(ys, dtype=np.float64)
        if xs.ndim != 2 or xs.shape[1] != dx or ys.shape != (xs.shape[0], dy):
            raise LsogpDimensionError(f"xs {xs.shape} and ys {ys.shape} must be (n, {dx}) and (n, {dy})")
        if self._ingest_client is None:
            with _KeepPythonSignals():
                try:
                    self._ingest = (
                        self._rr(self.name, "ingest", iox2.Slice[ctypes.c_double], wire.IngestHeader)
                        .request_header(wire.IngestHeader)
                        .open()
                    )
                except _IOX2_ERRORS as e:
                    raise LsogpIpcError(f"cannot open N/ingest: {e!r}") from e
                self._ingest_client = _port(
                    lambda: self._ingest.client_builder().initial_max_slice_len(wire.MAX_BATCH * (dx + dy)).create(),
                    "clients on N/ingest",
                )
        rows = np.hstack([xs, ys]) if xs.shape[0] else np.zeros((0, dx + dy))
        report = {"rows": 0, "learned": 0, "rejected": 0, "duplicates": 0, "resent": 0, "learned_total": 0}
        for start in range(0, rows.shape[0], wire.MAX_BATCH):
            block = np.ascontiguousarray(rows[start : start + wire.MAX_BATCH])
            m = block.shape[0]
            first = self._ingest_seq + 1
            # Spent once acknowledged; without an answer the next call resends these rows
            # (the caller resumes from report["rows"]) with the same seqs.
            self._ingest_seq += m
            try:
                answer = None
                for attempt in range(3):
                    if attempt:
                        report["resent"] += 1
                    answer = self._ingest_once(block, first)
                    if answer is not None:
                        break
                if answer is None:
                    raise LsogpIngestTimeout(
                        f"no answer to a learn_batch request within {self.timeout} s, 3 times; "
                        f"the first {report['rows']} rows were acknowledged",
                        report,
                    )
                if answer.status == 3:
                    raise LsogpDimensionError(f"the running model takes {answer.dx} inputs and {answer.dy} outputs")
                if answer.status != 0:
                    raise LsogpRejected(answer.status)
            except BaseException as e:
                # Not acknowledged: the next call sends these rows with the same seqs. Every
                # error says how far the call got.
                self._ingest_seq = first - 1
                if not hasattr(e, "report"):
                    try:
                        e.report = report
                    except AttributeError:
                        pass
                raise
            report["rows"] += m
            for k in ("learned", "rejected", "duplicates"):
                report[k] += int(getattr(answer, k))
            report["learned_total"] = int(answer.learned_total)
        return report

    def _ingest_once(self, block: np.ndarray, first: int) -> Optional[wire.IngestHeader]:
        """Send one ingest request; the answer, or None if none came within the timeout."""
        m, row = block.shape
        try:
            with _KeepPythonSignals():
                req = self._ingest_client.loan_slice_uninit(m * row)
            h = req.user_header().contents
            h.version, h.n, h.dx, h.dy = wire.PROTOCOL_VERSION, m, self.input_dim, self.output_dim
            h.stream_id, h.first_seq = self._ingest_stream_id, first
            if m:
                ctypes.memmove(req.payload_ptr, block.ctypes.data, m * row * 8)
            pending = req.assume_init().send()
        except _IOX2_ERRORS as e:
            raise LsogpIpcError(f"sending the ingest request failed: {e!r}") from e
        self._notify(wire.EVENT_REQUEST)
        try:
            resp = self._await(pending)
        except LsogpTimeout:
            return None
        return wire.IngestHeader.from_buffer_copy(resp.payload().contents)

    def fit(self) -> None:
        """Ask the service to refit its hyperparameters on its reservoir of samples, once every
        sample this client sent has been processed. Returns when the fit has started on the
        service's helper thread; :meth:`params` says when the fitted parameters are in force
        (``"fitted": True``). Raises :class:`LsogpRejected` (status ``Failed``) if a refit is
        running or the reservoir holds fewer than 2 samples."""
        self._call(wire.KIND_FIT, after=self._seq if self._seq > 0 else None)

    def params(self) -> Dict[str, Any]:
        """The parameters in force, as the service's TOML names them (``"input-dim"``,
        ``"precision"``, ``"signal-var"``, ``"noise-std"``, ...), plus ``"fitted"``: whether
        they came from a fit. Read page by page (``wire.PARAMS_PAGE`` bytes each)."""
        text = b""
        seen, restarts = None, 0  # a swap between two pages changes the text: read it again
        while True:
            r = self._call(wire.KIND_PARAMS, np.array([float(len(text))]))
            total = int(r.text_len)
            if seen is not None and seen != total:
                if restarts == 3:
                    raise LsogpError("the parameters changed while they were read, three times")
                text, seen, restarts = b"", None, restarts + 1
                continue
            seen = total
            page = min(max(total - len(text), 0), wire.PARAMS_PAGE)
            text += (bytes(r.jacobian) + bytes(r.var_grad))[:page]
            if len(text) >= total or page == 0:
                break
        return json.loads(text.decode("utf-8"))

    def stats(self) -> Dict[str, float]:
        """The service's counters (``received``, ``learned``, ``dropped``, ``leaves``, ...; ints)
        and the model's surprise gauge (``surprise_recent``, ``surprise_long``,
        ``surprise_last``, ``surprise_worst_leaf``: floats, the mean squared standardised
        residual of the samples learned, about 1 for a calibrated model and high while it is
        wrong; ``surprised_leaves``, ``forgetting_steps``, ``model_forgets``: ints), the memory
        budget (``max_basis_points``, 0 unbounded; ``reclaimed``: times the model made room at
        it; ``reclaimed_points``) and the snapshots (``snapshots`` written;
        ``snapshot_stall_p50_ns``, ``snapshot_stall_p99_ns``, ``snapshot_stall_max_ns``: the
        learning thread's work per snapshot) and the sample journal (``journal_bytes``,
        ``journal_records`` since the last durable snapshot, ``journal_fsyncs``,
        ``journal_fsync_p99_ns``, ``journal_since_fsync_ns``; all 0 without a journal)."""
        r = self._call(wire.KIND_STATS)
        return {
            name: (float if kind is ctypes.c_double else int)(getattr(r.stats, name))
            for name, kind in wire.WireStats._fields_
        }

    def close(self) -> None:
        """Release the ports, the services and the node (also done when the client is
        garbage collected); later calls raise :class:`LsogpError`."""
        self._closed = True
        for attr in ("_wake", "_ingest_client", "_batch_client", "_client", "_publisher"):
            port = getattr(self, attr, None)
            if port is not None and hasattr(port, "delete"):
                port.delete()
            setattr(self, attr, None)
        for attr in ("_wake_service", "_ingest", "_batch", "_query", "_samples", "_node"):
            setattr(self, attr, None)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_timeout(t: float) -> float:
    t = float(t)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"a timeout must be a positive number of seconds, got {t}")
    return t
