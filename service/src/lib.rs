//! # lsogp-service — the learner process
//!
//! Owns one [`lsogp::Lsogp`] model and serves it over iceoryx2 (protocol in
//! client/PROTOCOL.md): it subscribes to `N/samples` and learns every sample, and answers
//! `N/query` requests (predict, jacobian, stats, reset).
//!
//! Design (first increment): one thread polls both ports and learns inline. It takes at most
//! one sample between two looks at the request port, so a query never waits longer than one
//! local-model update (tens of µs at `r_max = 200`). A request naming `(stream_id,
//! min_learned_seq)` is held until that stream has been processed that far (learned,
//! rejected, or found missing all count), or answered with `Timeout` after its `wait_ns`.
//! Gaps in a stream's `seq` (iceoryx2's safe overflow drops the oldest samples silently) are
//! counted as `dropped` and logged. Bad input over IPC is answered with an error status and
//! counted; the model is untouched.
//!
//! Waiting: spin (busy poll with exponential backoff, then yielding), for a dedicated core.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lsogp::{Lsogp, PredictError, ValidParams, Workspace};
use lsogp_client::wire::{
    self, Kind, Request, Response, Sample, Status, WireStats, MAX_DX, MAX_DY, PROTOCOL_VERSION,
};

/// Service settings.
#[derive(Debug, Clone)]
pub struct Config {
    /// Model name `N`: services `N/samples` and `N/query`.
    pub name: String,
    /// Learner parameters.
    pub params: ValidParams,
}

/// Why the service could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The model does not fit the wire format.
    #[error("model dimensions ({dx}, {dy}) exceed the wire limits ({MAX_DX}, {MAX_DY})")]
    TooLarge {
        /// Input dimension.
        dx: usize,
        /// Output dimension.
        dy: usize,
    },
    /// An iceoryx2 operation failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

fn ipc<E: std::fmt::Debug>(e: E) -> ServiceError {
    ServiceError::Ipc(format!("{e:?}"))
}

/// Remove the iceoryx2 resources of nodes whose processes died (a `kill -9` leaves them).
pub fn cleanup_dead_nodes() -> usize {
    let mut removed = 0;
    let _ = Node::<ipc::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                removed += 1;
            }
        }
        CallbackProgression::Continue
    });
    removed
}

/// Counters of a running service.
#[derive(Debug, Clone, Copy, Default)]
struct Counters {
    received: u64,
    learned: u64,
    rejected: u64,
    dropped: u64,
    requests: u64,
    bad_requests: u64,
}

type ActiveReq = iceoryx2::active_request::ActiveRequest<ipc::Service, Request, (), Response, ()>;

/// The service state: model, workspace, stream progress, counters.
struct State {
    model: Lsogp,
    ws: Workspace,
    streams: HashMap<u64, u64>,
    counters: Counters,
    started: Instant,
    resp: Box<Response>,
}

impl State {
    fn stats(&self) -> WireStats {
        let st = self.model.stats();
        let c = self.counters;
        WireStats {
            received: c.received,
            learned: c.learned,
            rejected: c.rejected,
            dropped: c.dropped,
            requests: c.requests,
            bad_requests: c.bad_requests,
            leaves: st.leaves as u64,
            basis_points: st.basis_points as u64,
            depth: st.depth as u64,
            uptime_ns: self.started.elapsed().as_nanos() as u64,
            input_dim: self.model.input_dim() as u64,
            output_dim: self.model.output_dim() as u64,
        }
    }

    fn on_sample(&mut self, s: &Sample) {
        self.counters.received += 1;
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let ok_shape = s.version == PROTOCOL_VERSION && s.dx as usize == dx && s.dy as usize == dy;
        let learned = ok_shape && self.model.learn(&s.x[..dx], &s.y[..dy]).is_ok();
        if learned {
            self.counters.learned += 1;
        } else {
            self.counters.rejected += 1;
        }
        if s.stream_id != 0 {
            let prev = self.streams.entry(s.stream_id).or_insert(0);
            if s.seq > *prev + 1 {
                let gap = s.seq - *prev - 1;
                self.counters.dropped += gap;
                tracing::warn!(
                    stream = s.stream_id,
                    gap,
                    "samples missing from stream (overflow)"
                );
            }
            *prev = (*prev).max(s.seq);
        }
    }

    /// Fill `self.resp` for a request; `None` if it must wait for its stream.
    fn answer(&mut self, r: &Request) -> Option<()> {
        let (dx, dy) = (self.model.input_dim(), self.model.output_dim());
        let stream_seq = if r.stream_id == 0 {
            0
        } else {
            self.streams.get(&r.stream_id).copied().unwrap_or(0)
        };
        let kind = Kind::from_u32(r.kind);
        let waits = matches!(kind, Some(Kind::Predict | Kind::Jacobian))
            && r.stream_id != 0
            && stream_seq < r.min_learned_seq;
        if waits {
            return None;
        }
        let resp = &mut *self.resp;
        resp.version = PROTOCOL_VERSION;
        resp.kind = r.kind;
        resp.dx = dx as u32;
        resp.dy = dy as u32;
        resp.stream_seq = stream_seq;
        let status = if r.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else {
            match kind {
                None => Status::UnknownKind,
                Some(Kind::Predict | Kind::Jacobian) if r.dx as usize != dx => {
                    Status::DimensionMismatch
                }
                Some(Kind::Predict) => {
                    match self.model.predict(
                        &r.x[..dx],
                        &mut self.ws,
                        &mut resp.mean[..dy],
                        &mut resp.var[..dy],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => predict_status(&e),
                    }
                }
                Some(Kind::Jacobian) => {
                    match self.model.jacobian(
                        &r.x[..dx],
                        &mut self.ws,
                        &mut resp.mean[..dy],
                        &mut resp.var[..dy],
                        &mut resp.jacobian[..dx * dy],
                        &mut resp.var_grad[..dx * dy],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => predict_status(&e),
                    }
                }
                Some(Kind::Stats) => Status::Ok,
                Some(Kind::Reset) => {
                    self.model.reset();
                    Status::Ok
                }
                Some(Kind::Snapshot) => Status::Failed,
            }
        };
        resp.status = status as u32;
        self.counters.requests += 1;
        if status != Status::Ok {
            self.counters.bad_requests += 1;
        }
        resp.learned_total = self.model.learned();
        let stats = self.stats();
        self.resp.stats = stats;
        Some(())
    }
}

fn predict_status(e: &PredictError) -> Status {
    match e {
        PredictError::InputDimension { .. } => Status::DimensionMismatch,
        PredictError::InputNotFinite { .. } | PredictError::InputTooLarge { .. } => {
            Status::BadInput
        }
        _ => Status::Failed,
    }
}

fn send(active: ActiveReq, resp: &Response, received: Instant) -> Result<(), ServiceError> {
    let mut out = *resp;
    out.server_ns = received.elapsed().as_nanos() as u64;
    // A client that died mid-request leaves a broken connection: ignore that send error.
    if let Ok(slot) = active.loan_uninit() {
        let _ = slot.write_payload(out).send();
    }
    Ok(())
}

fn timeout_response(resp: &mut Response, r: &Request, dx: usize, dy: usize) {
    resp.version = PROTOCOL_VERSION;
    resp.kind = r.kind;
    resp.status = Status::Timeout as u32;
    resp.dx = dx as u32;
    resp.dy = dy as u32;
}

/// Run the service until `stop` is set or the process receives SIGINT/SIGTERM.
pub fn run(cfg: &Config, stop: &AtomicBool) -> Result<(), ServiceError> {
    use wire::settings::*;
    let (dx, dy) = (cfg.params.input_dim(), cfg.params.output_dim());
    if dx > MAX_DX || dy > MAX_DY {
        return Err(ServiceError::TooLarge { dx, dy });
    }
    let removed = cleanup_dead_nodes();
    if removed > 0 {
        tracing::info!(removed, "removed resources of dead iceoryx2 nodes");
    }
    // iceoryx2's default signal handling records SIGINT/SIGTERM; the loop polls it.
    let node = NodeBuilder::new().create::<ipc::Service>().map_err(ipc)?;
    let sname: ServiceName = wire::samples_service(&cfg.name)
        .as_str()
        .try_into()
        .map_err(ipc)?;
    let qname: ServiceName = wire::query_service(&cfg.name)
        .as_str()
        .try_into()
        .map_err(ipc)?;
    let samples = node
        .service_builder(&sname)
        .publish_subscribe::<Sample>()
        .max_publishers(SAMPLES_MAX_PUBLISHERS)
        .max_subscribers(SAMPLES_MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(SAMPLES_BUFFER)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ipc)?;
    let query = node
        .service_builder(&qname)
        .request_response::<Request, Response>()
        .max_clients(QUERY_MAX_CLIENTS)
        .max_servers(QUERY_MAX_SERVERS)
        .max_active_requests_per_client(QUERY_MAX_ACTIVE_REQUESTS)
        .max_response_buffer_size(QUERY_RESPONSE_BUFFER)
        .open_or_create()
        .map_err(ipc)?;
    let subscriber = samples
        .subscriber_builder()
        .buffer_size(SAMPLES_BUFFER)
        .create()
        .map_err(ipc)?;
    let server = query.server_builder().create().map_err(ipc)?;
    let model = Lsogp::new(cfg.params.clone());
    let ws = Workspace::new(&model);
    let mut st = State {
        model,
        ws,
        streams: HashMap::new(),
        counters: Counters::default(),
        started: Instant::now(),
        resp: Box::default(),
    };
    tracing::info!(name = %cfg.name, dx, dy, "lsogp-service ready");
    let mut deferred: Vec<(ActiveReq, Instant, Instant)> = Vec::with_capacity(64);
    let backoff = crossbeam_utils::Backoff::new();
    let mut tick = 0u32;
    while !stop.load(Ordering::Relaxed) {
        tick = tick.wrapping_add(1);
        if tick % 4096 == 0 && node.wait(Duration::ZERO).is_err() {
            tracing::info!("termination requested");
            break;
        }
        let mut busy = false;
        // At most one sample between two looks at the requests.
        if let Some(sample) = subscriber.receive().map_err(ipc)? {
            st.on_sample(sample.payload());
            busy = true;
        }
        // Held requests whose stream has caught up, or whose wait ran out.
        let mut i = 0;
        while i < deferred.len() {
            let now = Instant::now();
            let req = *deferred[i].0.payload();
            if st.answer(&req).is_some() {
                let (a, t0, _) = deferred.swap_remove(i);
                send(a, &st.resp, t0)?;
                busy = true;
            } else if now >= deferred[i].2 {
                let (a, t0, _) = deferred.swap_remove(i);
                timeout_response(&mut st.resp, &req, dx, dy);
                st.counters.requests += 1;
                st.counters.bad_requests += 1;
                send(a, &st.resp, t0)?;
            } else {
                i += 1;
            }
        }
        while let Some(active) = server.receive().map_err(ipc)? {
            busy = true;
            let t0 = Instant::now();
            let req = *active.payload();
            if st.answer(&req).is_some() {
                send(active, &st.resp, t0)?;
            } else {
                let wait = Duration::from_nanos(req.wait_ns.min(60_000_000_000));
                deferred.push((active, t0, t0 + wait));
            }
        }
        if busy {
            backoff.reset();
        } else if backoff.is_completed() {
            std::thread::yield_now();
        } else {
            backoff.snooze();
        }
    }
    let c = st.counters;
    tracing::info!(
        received = c.received,
        learned = c.learned,
        rejected = c.rejected,
        dropped = c.dropped,
        requests = c.requests,
        "lsogp-service stopped"
    );
    Ok(())
}
