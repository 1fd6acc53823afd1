//! The learner over the network (feature `zenoh`): the same wire structs as bytes on Zenoh key
//! expressions, and (with the feature) `ZenohClient`, which implements [`lsogp::Learner`] like
//! [`crate::Client`].
//!
//! Keys, for a service named `N`:
//! - `lsogp/N/samples`: [`crate::wire::Sample`]s, put reliably (Zenoh's default) with congestion control
//!   `Block`, so none is dropped (a subscriber in the service);
//! - `lsogp/N/query`: a queryable; the query's payload is a [`crate::wire::Request`], the
//!   reply a [`crate::wire::Response`] (or an error reply with a short text for bytes that are
//!   no request);
//! - `lsogp/N/batch`: a queryable for batch predictions; the query's payload is a
//!   [`crate::wire::BatchHeader`] followed by `n · dx` inputs (`f64`, row-major), the reply a
//!   header (its `status`) followed, when the status is `Ok`, by `n · 2·dy` values: each
//!   point's means, then its latent variances (`encode_batch`, `decode_batch`).
//!
//! Payloads are the `#[repr(C)]` structs of [`crate::wire`] as their bytes (little-endian: the
//! supported platforms are; checked at compile time), the protocol version in their first
//! field. Semantics are those of the iceoryx2 path: per-stream read-your-writes through
//! `(stream_id, min_learned_seq)`, the same statuses and counters, one model.
//!
//! Both sides are Zenoh peers with multicast and gossip scouting off; a client's session
//! listens on nothing unless told to (it only connects), so nothing is found or announced
//! beyond the endpoints given ([`Endpoints`]); or either is configured in full from a JSON5
//! file.
//!
//! Without the feature only the keys and [`Endpoints`] are here (so that configurations name
//! them alike); the Zenoh code is not compiled at all.

#[cfg(all(feature = "zenoh", target_endian = "big"))]
compile_error!("the Zenoh payloads are the wire structs' little-endian bytes");

#[cfg(feature = "zenoh")]
mod client;
#[cfg(feature = "zenoh")]
pub use client::ZenohClient;

#[cfg(feature = "zenoh")]
use zenoh::Wait;

#[cfg(feature = "zenoh")]
use crate::error::ClientError;
#[cfg(feature = "zenoh")]
use crate::wire::BatchHeader;

/// `lsogp/<name>/samples`.
pub fn samples_key(name: &str) -> String {
    format!("lsogp/{name}/samples")
}

/// `lsogp/<name>/query`.
pub fn query_key(name: &str) -> String {
    format!("lsogp/{name}/query")
}

/// `lsogp/<name>/batch`.
pub fn batch_key(name: &str) -> String {
    format!("lsogp/{name}/batch")
}

/// How a Zenoh session is set up: endpoints to listen on and to connect to (`tcp/HOST:PORT`),
/// or a full Zenoh configuration file (JSON5), which then decides everything, scouting
/// included; endpoints given as well replace the file's.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    /// `listen/endpoints`.
    pub listen: Vec<String>,
    /// `connect/endpoints`.
    pub connect: Vec<String>,
    /// A Zenoh configuration file; `listen` and `connect`, when given, replace its own.
    pub config: Option<std::path::PathBuf>,
}

impl Endpoints {
    /// Connect to one endpoint.
    pub fn connect(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_string()],
            ..Self::default()
        }
    }

    /// Whether nothing is set (no endpoint, no file).
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty() && self.config.is_none()
    }

    /// The Zenoh configuration of a peer, scouting (multicast and gossip) off unless the file
    /// turns it on; unless `listens` (the service), a session given no `listen` endpoint
    /// listens on nothing (Zenoh's default would be every interface).
    #[cfg(feature = "zenoh")]
    pub fn to_config(&self, listens: bool) -> Result<zenoh::Config, ClientError> {
        let mut c = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(ClientError::Zenoh)?,
            None => {
                let mut c = zenoh::Config::default();
                insert(&mut c, "mode", "\"peer\"")?;
                insert(&mut c, "scouting/multicast/enabled", "false")?;
                insert(&mut c, "scouting/gossip/enabled", "false")?;
                if !listens {
                    insert(&mut c, "listen/endpoints", "[]")?;
                }
                c
            }
        };
        let list = |v: &[String]| {
            let quoted: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
            format!("[{}]", quoted.join(","))
        };
        if !self.listen.is_empty() {
            insert(&mut c, "listen/endpoints", &list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            insert(&mut c, "connect/endpoints", &list(&self.connect))?;
        }
        Ok(c)
    }

    /// Open a session with [`Endpoints::to_config`].
    #[cfg(feature = "zenoh")]
    pub fn open(&self, listens: bool) -> Result<zenoh::Session, ClientError> {
        zenoh::open(self.to_config(listens)?)
            .wait()
            .map_err(ClientError::Zenoh)
    }
}

#[cfg(feature = "zenoh")]
fn insert(c: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), ClientError> {
    c.insert_json5(key, json5)
        .map_err(|e| ClientError::Zenoh(format!("zenoh config {key} = {json5}: {e}").into()))
}

/// The `zenoh` crate this module is built on (for callers that declare more on a session).
#[cfg(feature = "zenoh")]
pub use ::zenoh as lib;

/// A wire struct's bytes, as they go on a key.
#[cfg(feature = "zenoh")]
pub fn encode<T: bytemuck::Pod>(v: &T) -> Vec<u8> {
    bytemuck::bytes_of(v).to_vec()
}

/// A wire struct from exactly its bytes (`None` for any other length).
#[cfg(feature = "zenoh")]
pub fn decode<T: bytemuck::Pod>(bytes: &[u8]) -> Option<T> {
    (bytes.len() == std::mem::size_of::<T>()).then(|| bytemuck::pod_read_unaligned(bytes))
}

/// A batch payload on `lsogp/N/batch`: the header's bytes, then `values` as little-endian
/// `f64`s (a request's inputs, a reply's means and variances).
#[cfg(feature = "zenoh")]
pub fn encode_batch(header: &BatchHeader, values: &[f64]) -> Vec<u8> {
    let mut b = Vec::with_capacity(std::mem::size_of::<BatchHeader>() + 8 * values.len());
    b.extend_from_slice(bytemuck::bytes_of(header));
    b.extend_from_slice(bytemuck::cast_slice(values));
    b
}

/// A batch payload's header and values (`None` when the bytes are shorter than a header or
/// the rest is not whole `f64`s, and `values` is then left as it was); otherwise the values
/// replace `values`' contents.
#[cfg(feature = "zenoh")]
pub fn decode_batch(bytes: &[u8], values: &mut Vec<f64>) -> Option<BatchHeader> {
    let n = std::mem::size_of::<BatchHeader>();
    if bytes.len() < n || (bytes.len() - n) % 8 != 0 {
        return None;
    }
    values.clear();
    values.extend(
        bytes[n..]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])),
    );
    Some(bytemuck::pod_read_unaligned(&bytes[..n]))
}
