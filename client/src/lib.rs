//! # lsogp-client — talk to an `lsogp-service` over iceoryx2 shared memory
//!
//! The wire protocol ([`wire`], documented in client/PROTOCOL.md) and [`Client`], which
//! implements [`lsogp::Learner`] so a control loop written for the in-process model runs
//! unchanged against a learner service in another process (the conformance suite of
//! `lsogp-testkit` runs the same cases on both).
//!
//! | module | job |
//! | --- | --- |
//! | `client` | [`Client`]: connect, the request/response calls, batches |
//! | `learner` | `impl Learner for Client`: samples, queries, and the seam's optional parts (timing, model size, attachment and dead-node clean-up, resync, SIGINT/SIGTERM, the per-call timeout) |
//! | `ingest` | [`Client::learn_batch`], acknowledged and resumable |
//! | `error` | [`ClientError`] with iceoryx2's errors kept as sources, and its [`lsogp::ErrorKind`] |
//! | `services` | opening the service's ports, with the capacity limits of [`wire::settings`] |
//! | [`wire`] | the `#[repr(C)]` messages, statuses and settings |
//! | [`zenoh`] | the key expressions and session settings ([`Endpoints`]) of the service over Zenoh; with feature `zenoh`, `ZenohClient`: the same [`lsogp::Learner`] over the network |
//!
//! - `learn` publishes a [`wire::Sample`] on `N/samples` (loaned in shared memory, written in
//!   place) and returns its sequence number;
//! - `predict` / `jacobian` send a [`wire::Request`] on `N/query`, optionally naming the
//!   stream and a `min_learned_seq`, and poll for the [`wire::Response`] until the call's
//!   timeout. iceoryx2 does not tell a client that its server died, so the timeout is what
//!   turns a dead service into [`ClientError::Timeout`] instead of a hang.
//!
//! ```no_run
//! use lsogp::{Estimate, Learner};
//! use lsogp_client::Client;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut c = Client::connect("lsogp", std::time::Duration::from_secs(1))?;
//! let seq = c.learn(&[0.1, 0.2, 0.0, -0.1], &[0.05, 0.0, 0.01])?;
//! let mut est = Estimate::new(4, 3);
//! c.jacobian(&[0.1, 0.2, 0.0, -0.1], Some(seq), &mut est)?;
//! # Ok(()) }
//! ```

mod client;
mod error;
mod ingest;
mod learner;
mod services;
pub mod wire;
pub mod zenoh;

pub use client::Client;
pub use error::ClientError;
pub use ingest::{IngestReport, INGEST_ATTEMPTS};
pub use services::{
    cleanup_dead_nodes, open_batch, open_ingest, open_query, open_samples, open_wake,
    quiet_iceoryx2_logs, service_exists, Access, BatchFactory, IngestFactory, QueryFactory,
    SamplesFactory, WakeFactory,
};
pub use zenoh::Endpoints;
#[cfg(feature = "zenoh")]
pub use zenoh::ZenohClient;

/// The repository README's examples, compiled and run as doc tests here (they use this crate
/// and the core; the core itself has no IPC dependency, not even to test its README).
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
pub struct ReadmeDoctests;
