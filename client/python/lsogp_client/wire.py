"""The wire types of client/PROTOCOL.md (protocol version 5) as ctypes structures.

Layouts equal the Rust ``#[repr(C)]`` types in client/src/wire.rs (checked by the tests), and
``type_name()`` returns the same names, which iceoryx2 matches when a service is opened.
"""

import ctypes

PROTOCOL_VERSION = 5
MAX_DX = 32
MAX_DY = 8
MAX_BATCH = 1024
EVENT_SAMPLE = 1
EVENT_REQUEST = 2

KIND_PREDICT = 1
KIND_JACOBIAN = 2
KIND_STATS = 3
KIND_SNAPSHOT = 4
KIND_RESET = 5
KIND_FIT = 6
KIND_PARAMS = 7
# Bytes of JSON text one KIND_PARAMS answer carries (the bytes of jacobian, then var_grad).
PARAMS_PAGE = 2 * MAX_DX * MAX_DY * 8

STATUS_NAMES = {
    0: "Ok",
    1: "BadVersion",
    2: "UnknownKind",
    3: "DimensionMismatch",
    4: "BadInput",
    5: "Timeout",
    6: "Failed",
}

# iceoryx2 service settings. The service creates the services with maxima from its
# --max-clients (default DEFAULT_MAX_CLIENTS, plus CONTROL_CONNECTIONS query slots for ctl);
# an opener's maxima are lower bounds, so this client asks for none and only the safe
# overflow flag must match.
DEFAULT_MAX_CLIENTS = 16
CONTROL_CONNECTIONS = 2
SAMPLES_BUFFER = 4096


class _Wire(ctypes.Structure):
    """A wire struct: ``#[repr(C)]`` on the Rust side, with the iceoryx2 type name of the Rust
    type (``type_name()``, which iceoryx2 compares when a port opens)."""

    _type_name_ = ""

    @classmethod
    def type_name(cls) -> str:
        """The iceoryx2 type name (the Rust type's)."""
        return cls._type_name_


class Sample(_Wire):
    """One training sample, published on ``N/samples`` (360 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("dx", ctypes.c_uint32),
        ("dy", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("stream_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("x", ctypes.c_double * MAX_DX),
        ("y", ctypes.c_double * MAX_DY),
    ]

    _type_name_ = "lsogp::Sample"


class Request(_Wire):
    """A query on ``N/query`` (296 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("dx", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("stream_id", ctypes.c_uint64),
        ("min_learned_seq", ctypes.c_uint64),
        ("wait_ns", ctypes.c_uint64),
        ("x", ctypes.c_double * MAX_DX),
    ]

    _type_name_ = "lsogp::Request"


class WireStats(_Wire):
    """Service counters and the surprise gauge, the memory budget, the snapshots and the journal (296 bytes)."""

    _fields_ = [
        (name, ctypes.c_uint64)
        for name in (
            "received",
            "learned",
            "rejected",
            "dropped",
            "requests",
            "bad_requests",
            "leaves",
            "basis_points",
            "depth",
            "uptime_ns",
            "input_dim",
            "output_dim",
            "request_p50_ns",
            "request_p99_ns",
            "request_max_ns",
            "wait_mode",
            "duplicates",
            "evicted_streams",
        )
    ] + [
        ("surprise_recent", ctypes.c_double),
        ("surprise_long", ctypes.c_double),
        ("surprise_last", ctypes.c_double),
        ("surprise_worst_leaf", ctypes.c_double),
        ("surprised_leaves", ctypes.c_uint64),
        ("forgetting_steps", ctypes.c_uint64),
        ("model_forgets", ctypes.c_uint64),
    ] + [
        (name, ctypes.c_uint64)
        for name in (
            "max_basis_points",
            "reclaimed",
            "reclaimed_points",
            "snapshots",
            "snapshot_stall_p50_ns",
            "snapshot_stall_p99_ns",
            "snapshot_stall_max_ns",
            "journal_bytes",
            "journal_records",
            "journal_fsyncs",
            "journal_fsync_p99_ns",
            "journal_since_fsync_ns",
        )
    ]

    _type_name_ = "lsogp::WireStats"


class Response(_Wire):
    """The answer to a :class:`Request` (4584 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("dx", ctypes.c_uint32),
        ("dy", ctypes.c_uint32),
        ("text_len", ctypes.c_uint32),
        ("learned_total", ctypes.c_uint64),
        ("stream_seq", ctypes.c_uint64),
        ("server_ns", ctypes.c_uint64),
        ("mean", ctypes.c_double * MAX_DY),
        ("var", ctypes.c_double * MAX_DY),
        ("jacobian", ctypes.c_double * (MAX_DY * MAX_DX)),
        ("var_grad", ctypes.c_double * (MAX_DY * MAX_DX)),
        ("stats", WireStats),
        ("held_ns", ctypes.c_uint64),
        ("learn_ns", ctypes.c_uint64),
    ]

    _type_name_ = "lsogp::Response"


# The first 24 bytes of both row headers (``N/batch`` and ``N/ingest``).
_ROWS_HEADER = [
        ("version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("n", ctypes.c_uint32),
        ("dx", ctypes.c_uint32),
        ("dy", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
]


class BatchHeader(_Wire):
    """User header of ``N/batch`` requests and responses (40 bytes)."""

    _fields_ = _ROWS_HEADER + [
        ("learned_total", ctypes.c_uint64),
        ("server_ns", ctypes.c_uint64),
    ]

    _type_name_ = "lsogp::BatchHeader"


class IngestHeader(_Wire):
    """User header of ``N/ingest`` requests, and the whole response (80 bytes)."""

    _fields_ = _ROWS_HEADER + [
        ("stream_id", ctypes.c_uint64),
        ("first_seq", ctypes.c_uint64),
        ("learned", ctypes.c_uint64),
        ("rejected", ctypes.c_uint64),
        ("duplicates", ctypes.c_uint64),
        ("learned_total", ctypes.c_uint64),
        ("server_ns", ctypes.c_uint64),
    ]

    _type_name_ = "lsogp::IngestHeader"
