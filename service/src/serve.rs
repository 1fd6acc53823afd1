//! The main loop around [`Pump::pass`]: the signals that stop it, the periodic snapshot, and
//! the two ways of waiting for work.
//!
//! `Spin` busy-polls with exponential backoff, then yields, for a dedicated core. `Event`
//! sleeps on an iceoryx2 WaitSet attached to the `N/wake` event service (which clients
//! notify), to the journal's socket pair (its flushing thread wakes the loop when
//! acknowledgements can go out) and, with Zenoh, to the socket pair Zenoh's threads write to;
//! it works until idle in bursts of at most 10 ms, so signals and snapshots are looked at
//! however busy a client keeps it, and sleeps at most 10 ms (held requests' timeouts).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2_bb_posix::socket_pair::StreamingSocket;
use lsogp_client::Access;

use crate::pump::Pump;
use crate::state::State;
use crate::wake::Waker;
use crate::{ipc, opening, Config, ServiceError, Wait};

/// The longest an event-mode service sleeps, and the longest burst of work between two looks
/// at signals and snapshots.
const TICK: Duration = Duration::from_millis(10);

/// SIGINT and SIGTERM set a flag of the service's own, which no later signal clears:
/// iceoryx2 keeps only the last signal it caught, so SIGTERM followed at once by SIGCONT
/// (systemd, `timeout`) would otherwise be forgotten. SIGHUP (a closed terminal, a daemon
/// manager's reload) would end the process with no snapshot; the service has no log file to
/// re-open and reads its configuration only at start, so it logs the signal and goes on.
/// Unregistered on drop.
pub(crate) struct Signals {
    term: Arc<AtomicBool>,
    hup: Arc<AtomicBool>,
    ids: Vec<signal_hook::SigId>,
}

impl Signals {
    /// Register the handlers, after iceoryx2's own (which `node`'s first wait installs
    /// now, so they stay chained behind ours instead of replacing them later).
    pub(crate) fn register(node: &Node<ipc::Service>) -> Self {
        let _ = node.wait(Duration::ZERO);
        let (term, hup) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let mut ids: Vec<signal_hook::SigId> =
            [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM]
                .into_iter()
                .filter_map(|sig| signal_hook::flag::register(sig, Arc::clone(&term)).ok())
                .collect();
        ids.extend(signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&hup)).ok());
        Self { term, hup, ids }
    }

    /// Whether SIGINT or SIGTERM arrived.
    pub(crate) fn terminated(&self) -> bool {
        self.term.load(Ordering::Relaxed)
    }
}

impl Drop for Signals {
    fn drop(&mut self) {
        for id in self.ids.drain(..) {
            signal_hook::low_level::unregister(id);
        }
    }
}

/// What the loop does between bursts of work: log a SIGHUP, take the periodic snapshot.
struct Housekeeping<'a> {
    hup: &'a AtomicBool,
    every: Option<Duration>,
    next_snapshot: Option<Instant>,
}

impl Housekeeping<'_> {
    fn run(&mut self, st: &mut State) {
        if self.hup.swap(false, Ordering::Relaxed) {
            tracing::info!("SIGHUP received: ignored (no log file to re-open; the configuration is read only at start)");
        }
        if let (Some(t), Some(every)) = (self.next_snapshot, self.every) {
            if Instant::now() >= t {
                st.snapshot(false);
                self.next_snapshot = Some(Instant::now() + every);
            }
        }
    }
}

/// Serve until `stop` is set, SIGINT or SIGTERM arrives, or iceoryx2 reports a termination
/// request, waiting as `cfg.wait` says.
pub(crate) fn serve(
    cfg: &Config,
    node: &Node<ipc::Service>,
    access: Access,
    (pump, st): (&mut Pump, &mut State),
    signals: &Signals,
    stop: &AtomicBool,
) -> Result<(), ServiceError> {
    let running = || !stop.load(Ordering::Relaxed) && !signals.terminated();
    let mut hk = Housekeeping {
        hup: &signals.hup,
        every: cfg.snapshot_every,
        next_snapshot: cfg.snapshot_every.map(|d| Instant::now() + d),
    };
    match cfg.wait {
        Wait::Spin => {
            spin(node, pump, st, running, &mut hk);
            Ok(())
        }
        Wait::Event => {
            let wake = lsogp_client::open_wake(node, &cfg.name, access)
                .map_err(opening(&cfg.name, "wake"))?;
            let listener = wake.listener_builder().create().map_err(ipc)?;
            event(&listener, pump, st, running, &mut hk)
        }
    }
}

fn spin(
    node: &Node<ipc::Service>,
    pump: &mut Pump,
    st: &mut State,
    running: impl Fn() -> bool,
    hk: &mut Housekeeping<'_>,
) {
    let backoff = crossbeam_utils::Backoff::new();
    let mut tick = 0u32;
    while running() {
        tick = tick.wrapping_add(1);
        if tick % 4096 == 0 {
            // Only SIGINT or SIGTERM stop the service; a wait cut short by any other signal
            // (stop and continue, a debugger attaching, SIGURG, SIGWINCH, …) resumes the loop.
            if matches!(
                node.wait(Duration::ZERO),
                Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
            ) {
                tracing::info!("termination requested");
                return;
            }
            hk.run(st);
        }
        if pump.pass(st) {
            backoff.reset();
        } else if backoff.is_completed() {
            std::thread::yield_now();
        } else {
            backoff.snooze();
        }
    }
}

fn event(
    listener: &iceoryx2::port::listener::Listener<ipc::Service>,
    pump: &mut Pump,
    st: &mut State,
    running: impl Fn() -> bool,
    hk: &mut Housekeeping<'_>,
) -> Result<(), ServiceError> {
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ipc)?;
    let _guard = waitset.attach_notification(listener).map_err(ipc)?;
    // The journal's flushing thread wakes the loop when acknowledgements can go out.
    let journal_wake: Option<(Arc<Waker>, StreamingSocket)> = match st.journal.as_mut() {
        Some(j) => {
            let (w, rx) = Waker::pair()?;
            j.set_waker(Arc::clone(&w));
            Some((w, rx))
        }
        None => None,
    };
    let _journal_guard = match &journal_wake {
        Some((_, rx)) => Some(waitset.attach_notification(rx).map_err(ipc)?),
        None => None,
    };
    // Zenoh's threads hold the waker; the loop keeps the socket it watches.
    #[cfg(feature = "zenoh")]
    let zenoh_wake = pump.zenoh_wake.take();
    #[cfg(feature = "zenoh")]
    let _zenoh_guard = match &zenoh_wake {
        Some((_, rx)) => Some(waitset.attach_notification(rx).map_err(ipc)?),
        None => None,
    };
    // Whether the last burst stopped with work left (then the next wait does not sleep).
    let mut more = false;
    while running() {
        let r = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                if more { Duration::ZERO } else { TICK },
            )
            .map_err(ipc)?;
        // `Interrupt` is a wait cut short by a signal: SIGINT and SIGTERM also set iceoryx2's
        // termination flag, which the next wait reports as `TerminationRequest`; any other
        // signal resumes the loop.
        if r == iceoryx2::waitset::WaitSetRunResult::TerminationRequest {
            tracing::info!("termination requested");
            break;
        }
        let _ = listener.try_wait(|_| {});
        if let Some((w, rx)) = &journal_wake {
            w.drain(rx);
        }
        #[cfg(feature = "zenoh")]
        if let Some((w, rx)) = &zenoh_wake {
            w.drain(rx);
        }
        // Work until idle, but look at signals and snapshots at least every 10 ms (a client
        // ingesting a log keeps the service busy for minutes).
        let burst_end = Instant::now() + TICK;
        more = false;
        while pump.pass(st) {
            if Instant::now() >= burst_end {
                more = true;
                break;
            }
        }
        hk.run(st);
    }
    Ok(())
}
