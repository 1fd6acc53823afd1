//! The learner service as the streams' learner, over either transport: [`Remote`] is what the
//! stream, open-loop and fleet loops need beyond [`lsogp::Learner`] (the service's counters and
//! a reset), implemented by the iceoryx2 [`Client`] and, with the feature `zenoh`, by
//! `lsogp_client::ZenohClient`; [`Transport`] names the two on the command line.
//!
//! Everything else (samples, queries with read-your-writes, timeouts, a dead or restarted
//! service) goes through the [`lsogp::Learner`] seam, so the loops are the same code over
//! both transports.

use std::str::FromStr;

use lsogp::Learner;
use lsogp_client::wire::WireStats;
use lsogp_client::{Client, ClientError};

/// A learner service reached over a transport.
pub trait Remote: Learner<LearnError = ClientError, QueryError = ClientError> {
    /// The service's statistics (one round trip).
    fn stats(&mut self) -> Result<WireStats, ClientError>;
    /// Ask the service to forget everything, once this client's samples are learned.
    fn reset(&mut self) -> Result<(), ClientError>;
    /// `ipc` or `zenoh`.
    fn transport(&self) -> Transport;
}

impl Remote for Client {
    fn stats(&mut self) -> Result<WireStats, ClientError> {
        Client::stats(self)
    }

    fn reset(&mut self) -> Result<(), ClientError> {
        Client::reset(self)
    }

    fn transport(&self) -> Transport {
        Transport::Ipc
    }
}

#[cfg(feature = "zenoh")]
impl Remote for lsogp_client::ZenohClient {
    fn stats(&mut self) -> Result<WireStats, ClientError> {
        lsogp_client::ZenohClient::stats(self)
    }

    fn reset(&mut self) -> Result<(), ClientError> {
        lsogp_client::ZenohClient::reset(self)
    }

    fn transport(&self) -> Transport {
        Transport::Zenoh
    }
}

/// How a simulator reaches the learner service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory (the same host).
    #[default]
    Ipc,
    /// Zenoh over TCP (feature `zenoh`).
    Zenoh,
}

impl Transport {
    /// `ipc` or `zenoh`.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Ipc => "ipc",
            Transport::Zenoh => "zenoh",
        }
    }
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A transport name that is neither `ipc` nor `zenoh`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown transport {0:?} (ipc or zenoh)")]
#[non_exhaustive]
pub struct TransportError(pub String);

impl FromStr for Transport {
    type Err = TransportError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ipc" => Ok(Transport::Ipc),
            "zenoh" => Ok(Transport::Zenoh),
            _ => Err(TransportError(s.to_string())),
        }
    }
}

/// Connect to the service `name` over Zenoh with `endpoints` (timeout as
/// [`lsogp_client::ZenohClient::connect`]), with SIGINT and SIGTERM reported by
/// [`Learner::stop_requested`] from then on (a Zenoh session installs no signal handlers, so
/// without this Ctrl-C would end the process before its outputs are written).
#[cfg(feature = "zenoh")]
pub fn connect_zenoh(
    name: &str,
    endpoints: &lsogp_client::Endpoints,
    timeout: std::time::Duration,
) -> anyhow::Result<lsogp_client::ZenohClient> {
    use anyhow::Context;
    let client = lsogp_client::ZenohClient::connect(name, endpoints, timeout)
        .with_context(|| format!("connecting to the learner service {name:?} over Zenoh"))?;
    Ok(client.stop_on(stop_flag()?))
}

/// The process's one SIGINT/SIGTERM flag, registered on first use (under a lock, so robots
/// connecting at once register it once).
#[cfg(feature = "zenoh")]
fn stop_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    use std::sync::atomic::AtomicBool;
    use std::sync::{Arc, Mutex, PoisonError};
    static FLAG: Mutex<Option<Arc<AtomicBool>>> = Mutex::new(None);
    let mut slot = FLAG.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(f) = slot.as_ref() {
        return Ok(Arc::clone(f));
    }
    let f = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&f))?;
    }
    *slot = Some(Arc::clone(&f));
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transports_parse_and_print() {
        for t in [Transport::Ipc, Transport::Zenoh] {
            assert_eq!(t.name().parse::<Transport>(), Ok(t));
            assert_eq!(t.to_string(), t.name());
        }
        assert_eq!(
            "tcp".parse::<Transport>(),
            Err(TransportError("tcp".into()))
        );
    }
}
