//! # lsogp-testkit — test support shared by the workspace's tests (dev-only)
//!
//! - [`conformance`]: the transport conformance suite, written once and generic over
//!   [`lsogp::Learner`]. A transport instantiates it with [`conformance_suite!`] and gets
//!   the tests `conformance::<transport>::<case>` (the way iceoryx2 instantiates its suites
//!   per service type): answers equal the in-process model's bit for bit, read-your-writes,
//!   sequence numbers, the same typed errors for bad input and dimensions, the model size,
//!   and (for transports whose model can go away) the same behaviour while the model is
//!   unavailable and after it is back. The core runs it for `LocalLearner`
//!   (tests/conformance.rs), the service crate for the iceoryx2 `Client`.
//! - [`alloc`]: a global allocator counting each thread's allocations, for the
//!   no-allocation tests of the core and the service.
//! - `process` (feature `process`): the integration tests' helpers for real processes — a
//!   watchdog that also serialises the tests (each may start a busy-polling service on a
//!   two-core machine), unique names, fresh temporary folders, waiting for a child with a
//!   deadline and stopping it (SIGTERM, then SIGKILL, always reaped).
//!
//! The suite needs only the core, so the core can run it without any I/O or IPC dependency;
//! the process helpers are behind their feature.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

pub mod alloc;
pub mod conformance;
#[cfg(feature = "process")]
pub mod process;
