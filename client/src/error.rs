//! [`ClientError`], the one error of every client call, and how a control loop reads it
//! ([`lsogp::LearnerError`]).

use std::time::Duration;

use lsogp::{ErrorKind, InputError, LearnerError};

use crate::wire::Status;
use crate::IngestReport;

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// No service of that name appeared within the timeout.
    #[error("no lsogp service named {name:?} (is lsogp-service running with --name {name}?)")]
    ServiceNotFound {
        /// The model name.
        name: String,
    },
    /// No answer within the call's timeout (the service is gone, restarting or overloaded).
    #[error("no answer from the service within {0:?}")]
    Timeout(Duration),
    /// `x` or `y` fails the model's input check ([`lsogp::check_sample`],
    /// [`lsogp::check_input`]): checked before anything is sent, against the running model's
    /// dimensions, so the client refuses what the in-process model refuses, with the same
    /// error. One part of the model's check needs its kernel, which the client does not
    /// have: an input whose metric coordinates `(W x)_d` would exceed 1e150 (possible only
    /// with a large precision `P`). The service refuses such a query with
    /// [`ClientError::Rejected`]` { reason: Status::BadInput }` (also of kind
    /// [`ErrorKind::Input`]), and such a sample, once published, is counted as `rejected`.
    #[error(transparent)]
    Input(#[from] InputError),
    /// A query named a `min_learned_seq` this client never issued (its samples are numbered
    /// from 1): no sample will ever reach it, so it is refused at once, as in process.
    #[error("sequence number {requested} was never issued by this client (issued up to {issued})")]
    SequenceAhead {
        /// The requested `min_learned_seq`.
        requested: u64,
        /// The last sequence number this client issued.
        issued: u64,
    },
    /// A batch (`predict_batch`, `learn_batch`) or its answer buffers have the wrong shape for
    /// the running model, or the service answered a batch for a model of other dimensions.
    #[error("{what} has {got} values, the running model expects {expected}")]
    DimensionMismatch {
        /// `xs`, `ys`, `means/vars`, ….
        what: &'static str,
        /// The model's dimension.
        expected: usize,
        /// The given length.
        got: usize,
    },
    /// The service refused the request.
    #[error("the service refused the request: {reason:?}")]
    Rejected {
        /// The status it answered with.
        reason: Status,
    },
    /// An iceoryx2 operation failed; the source is iceoryx2's own error.
    #[error("iceoryx2: {0}")]
    Ipc(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// The service's answer breaks the protocol (a batch of the wrong length, dimensions
    /// beyond the wire's limits), or the client is in a state it should never be in: a bug
    /// on one side, not an outage.
    #[error("protocol: {0}")]
    Protocol(String),
    /// SIGINT or SIGTERM arrived while [`crate::Client::connect`] was waiting for the service.
    #[error("interrupted while waiting for the service")]
    Interrupted,
    /// The service is at one of its capacity limits (`lsogp-service --max-clients`): close
    /// another client or start the service with a higher limit. A control connection
    /// ([`crate::Client::connect_control`], used by `lsogp-service ctl`) has slots of its own.
    #[error(
        "the service accepts at most {max} {what}, and all are taken (close a client, or \
         start lsogp-service with a higher --max-clients)"
    )]
    CapacityExceeded {
        /// Which limit: `publishers on N/samples`, `clients on N/query`, ….
        what: &'static str,
        /// The limit (0 when the service could not be asked).
        max: usize,
    },
    /// [`crate::Client::learn_batch`] stopped before every request was acknowledged: `report`
    /// covers the requests acknowledged before (`report.rows` rows, from the first), `cause`
    /// is why the next one failed ([`ClientError::Timeout`] after [`crate::INGEST_ATTEMPTS`]
    /// attempts, an IPC error, a refusal). The failed request's seqs are not spent: call
    /// `learn_batch` again on the same client with the rows from `report.rows` on, and
    /// whatever of them the service did learn is not learned twice. (The next call reuses
    /// those seqs whatever rows it carries: rows other than the failed ones may then be
    /// taken for duplicates of rows the service learned unacknowledged.)
    #[error("learn_batch: {cause}; the first {} rows were acknowledged", report.rows)]
    IngestIncomplete {
        /// What the acknowledged requests did.
        report: IngestReport,
        /// Why the next request failed.
        cause: Box<ClientError>,
    },
    /// A Zenoh operation failed (feature `zenoh`); the source is Zenoh's own error.
    #[cfg(feature = "zenoh")]
    #[error("zenoh: {0}")]
    Zenoh(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// A control connection ([`crate::Client::connect_control`]) publishes no samples and makes no
    /// batch predictions; it learns through [`crate::Client::learn_batch`] only.
    #[error("{0} is not available on a control connection (use Client::connect)")]
    ControlConnection(&'static str),
}

impl LearnerError for ClientError {
    fn kind(&self) -> ErrorKind {
        match self {
            ClientError::Input(_)
            | ClientError::Rejected {
                reason: Status::BadInput | Status::DimensionMismatch,
            } => ErrorKind::Input,
            ClientError::SequenceAhead { .. } => ErrorKind::SequenceAhead,
            ClientError::ServiceNotFound { .. } | ClientError::Timeout(_) | ClientError::Ipc(_) => {
                ErrorKind::Unavailable
            }
            #[cfg(feature = "zenoh")]
            ClientError::Zenoh(_) => ErrorKind::Unavailable,
            ClientError::IngestIncomplete { cause, .. } => cause.kind(),
            _ => ErrorKind::Other,
        }
    }

    fn input(&self) -> Option<&InputError> {
        match self {
            ClientError::Input(e) => Some(e),
            ClientError::IngestIncomplete { cause, .. } => cause.input(),
            _ => None,
        }
    }
}

/// An iceoryx2 error, kept as the source.
pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(e: E) -> ClientError {
    ClientError::Ipc(Box::new(e))
}

/// The error of creating a port: a full service is [`ClientError::CapacityExceeded`].
pub(crate) fn port_error<E: std::error::Error + Send + Sync + 'static>(
    e: E,
    full: bool,
    what: &'static str,
    max: usize,
) -> ClientError {
    if full {
        ClientError::CapacityExceeded { what, max }
    } else {
        ipc(e)
    }
}
