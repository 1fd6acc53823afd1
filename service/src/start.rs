//! The state a service starts from: the snapshot restored (or a new model), its stream table
//! trimmed to this service's cap, the refits' reservoir, and the journal's records after the
//! snapshot learned again.

use std::collections::HashMap;
use std::time::Instant;

use lsogp::{Lsogp, Workspace};

use crate::state::{self, Counters, GapLog, State};
use crate::{journal, refit, restore, snapshot, writer, Config, ServiceError, DEFAULT_MAX_STREAMS};

/// The state `cfg` starts from (see the module docs), for a model of `dx` inputs and `dy`
/// outputs.
pub(crate) fn state(cfg: &Config, dx: usize, dy: usize) -> Result<State, ServiceError> {
    if let Some(path) = &cfg.snapshot {
        let stale = snapshot::remove_stale_temporaries(path);
        if stale > 0 {
            tracing::info!(
                stale,
                "removed temporary snapshot files of an interrupted write"
            );
        }
    }
    let mut evicted_at_restore = 0u64;
    let mut reservoir = refit::Reservoir::new(dx, dy, cfg.fit.reservoir);
    // The journal position the restored snapshot covers: 0 without a snapshot, `None` for a
    // snapshot that records none.
    let (mut journal_from, mut rebuilt) = (Some(0), false);
    let (model, mut streams, fitted) = match &cfg.snapshot {
        Some(path) if path.exists() => {
            let mut r = snapshot::read_with_streams(path, dx, dy)?;
            if let Some(saved) = &r.reservoir {
                reservoir.restore(saved);
            }
            rebuilt = restore::reconcile(&mut r, &cfg.params, cfg.on_mismatch, &reservoir)?;
            tracing::info!(path = %path.display(), learned = r.model.learned(), leaves = r.model.leaf_count(), fitted = r.fitted, reservoir = reservoir.len(), "restored snapshot");
            journal_from = r.journal_lsn;
            (r.model, r.streams, r.fitted)
        }
        _ => (Lsogp::new(cfg.params.clone()), HashMap::new(), false),
    };
    // A snapshot from a service with a larger table is trimmed to this one's cap.
    let cap = cfg.max_streams.max(1);
    if streams.len() > cap {
        let extra: Vec<u64> = streams.keys().copied().skip(cap).collect();
        for id in extra {
            streams.remove(&id);
            evicted_at_restore += 1;
        }
    }
    // The stream table's first 4096 entries allocated now, not on the learning path.
    streams.reserve(cap.min(DEFAULT_MAX_STREAMS).saturating_sub(streams.len()));
    let ws = Workspace::new(&model);
    let params_json = state::params_json(&model, fitted);
    let mut st = State {
        model,
        ws,
        streams,
        counters: Counters::default(),
        started: Instant::now(),
        snapshot: cfg.snapshot.clone(),
        writer: match &cfg.snapshot {
            Some(path) => Some(writer::Writer::start(path.clone()).map_err(|source| {
                ServiceError::Thread {
                    name: "snapshot writer",
                    source,
                }
            })?),
            None => None,
        },
        snapshot_stall_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        wait_mode: cfg.wait.to_wire(),
        gap_log: GapLog::default(),
        max_streams: cap,
        fit: cfg.fit.clone(),
        reservoir,
        refit: None,
        fitted,
        auto_fit_started: false,
        ended: None,
        params_json,
        journal: None,
        replaying: false,
        last_lsn: 0,
        snapshot_wanted: false,
        snapshot_due: false,
        exit_snapshot: None,
        limits: Default::default(),
    };
    st.counters.evicted_streams = evicted_at_restore;
    if let Some(jc) = &cfg.journal {
        let (journal, records) =
            journal::Journal::open(&jc.dir, dx, dy, journal_from, jc.fsync, jc.recover)?;
        st.replay_journal(records);
        tracing::info!(dir = %jc.dir.display(), fsync = %jc.fsync, next = journal.next_lsn(), "journal open");
        st.journal = Some(journal);
    }
    // A model rebuilt under --config becomes the journal's base at once.
    st.snapshot_due = rebuilt;
    Ok(st)
}
