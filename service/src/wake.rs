//! Waking an event-mode service from another thread (Zenoh's callbacks, the journal's
//! flushing thread): one byte on a socket pair whose other end the service's iceoryx2
//! WaitSet watches, so the service looks at its work as soon as there is some, without
//! polling.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use iceoryx2_bb_posix::socket_pair::StreamingSocket;

use crate::ServiceError;

/// Wakes an event-mode service from another thread: one byte on a socket pair whose other
/// end ([`Waker::pair`]) the service's iceoryx2 WaitSet watches.
/// Only the first wake-up after the service last looked writes a byte (`pending`).
pub(crate) struct Waker {
    socket: Mutex<StreamingSocket>,
    pending: AtomicBool,
}

impl Waker {
    /// A waker and the socket to attach to the WaitSet (empty it with [`Waker::drain`]).
    pub(crate) fn pair() -> Result<(Arc<Self>, StreamingSocket), ServiceError> {
        let (tx, rx) = StreamingSocket::create_pair()
            .map_err(|e| ServiceError::Ipc(format!("the waker's socket pair: {e:?}").into()))?;
        let w = Self {
            socket: Mutex::new(tx),
            pending: AtomicBool::new(false),
        };
        Ok((Arc::new(w), rx))
    }

    /// Wake the service (nothing to do if a wake-up is pending; a full socket buffer means
    /// one is).
    pub(crate) fn wake(&self) {
        if !self.pending.swap(true, Ordering::AcqRel) {
            let _ = self
                .socket
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .try_send(&[1]);
        }
    }

    /// Before the service looks at its work: read every wake-up byte, then clear the pending
    /// flag. A wake-up before the clear writes no byte, but its work is seen by the pass that
    /// follows; one after it writes a new byte. (Clearing first would let a wake-up between
    /// the two have its byte read here and leave the flag set with no byte to come.)
    pub(crate) fn drain(&self, rx: &StreamingSocket) {
        let mut buf = [0u8; 256];
        while matches!(rx.try_receive(&mut buf), Ok(n) if n > 0) {}
        self.pending.store(false, Ordering::Release);
    }
}
