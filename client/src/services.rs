//! Opening the protocol's iceoryx2 services (`N/samples`, `N/query`, `N/batch`, `N/ingest`,
//! `N/wake`) with the settings of [`crate::wire::settings`], and the node housekeeping every
//! participant shares.
//!
//! The service creates each service with the maxima of a [`Capacity`]; everyone else opens
//! with lower bounds (one client's needs), so a service started with `--max-clients 64`
//! and one started with `--max-clients 4` are both opened by the same clients.

use iceoryx2::prelude::*;
use iceoryx2::service::messaging_pattern::MessagingPattern;

use crate::error::{ipc, ClientError};
use crate::wire::{self, settings::*, BatchHeader, IngestHeader, Request, Response, Sample};

/// Whether a participant only opens a service (clients) or may create it (the learner).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Open an existing service, asking only for what one client needs; fail if there is
    /// none.
    Open,
    /// Open it, or create it with these maxima if it does not exist yet.
    OpenOrCreate(Capacity),
}

/// The port factory of `N/samples`.
pub type SamplesFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Sample, ()>;
/// The port factory of `N/query`.
pub type QueryFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    Request,
    (),
    Response,
    (),
>;
/// The port factory of `N/batch`.
pub type BatchFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [f64],
    BatchHeader,
    [f64],
    BatchHeader,
>;
/// The port factory of `N/ingest`.
pub type IngestFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [f64],
    IngestHeader,
    IngestHeader,
    (),
>;
/// The port factory of `N/wake`.
pub type WakeFactory = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

fn service_name(name: &str) -> Result<ServiceName, ClientError> {
    ServiceName::new(name).map_err(ipc)
}

/// The maximum number of nodes of an existing service, for the error that says it is full.
fn node_limit(name: &ServiceName, pattern: MessagingPattern) -> usize {
    let cfg = iceoryx2::config::Config::global_config();
    match ipc::Service::details(name, cfg, pattern) {
        Ok(Some(d)) => match pattern {
            MessagingPattern::PublishSubscribe => d.static_details.publish_subscribe().max_nodes(),
            MessagingPattern::RequestResponse => d.static_details.request_response().max_nodes(),
            MessagingPattern::Event => d.static_details.event().max_nodes(),
            _ => 0,
        },
        _ => 0,
    }
}

fn nodes_full(name: &ServiceName, pattern: MessagingPattern) -> ClientError {
    ClientError::CapacityExceeded {
        what: "processes (iceoryx2 nodes) on one service",
        max: node_limit(name, pattern),
    }
}

/// Open the sample service.
pub fn open_samples(
    node: &Node<ipc::Service>,
    name: &str,
    access: Access,
) -> Result<SamplesFactory, ClientError> {
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeOpenError as E, PublishSubscribeOpenOrCreateError as OE,
    };
    let sname = service_name(&wire::samples_service(name))?;
    let b = node
        .service_builder(&sname)
        .publish_subscribe::<Sample>()
        .enable_safe_overflow(true);
    let full = || nodes_full(&sname, MessagingPattern::PublishSubscribe);
    match access {
        Access::Open => b.open().map_err(|e| match e {
            E::ExceedsMaxNumberOfNodes => full(),
            e => ipc(e),
        }),
        Access::OpenOrCreate(cap) => b
            .max_publishers(cap.publishers())
            .max_subscribers(SAMPLES_MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(SAMPLES_BUFFER)
            .history_size(0)
            .max_nodes(cap.nodes())
            .open_or_create()
            .map_err(|e| match e {
                OE::PublishSubscribeOpenError(E::ExceedsMaxNumberOfNodes) => full(),
                e => ipc(e),
            }),
    }
}

/// The settings `N/query`, `N/batch` and `N/ingest` share, for `clients` clients.
macro_rules! request_response_settings {
    ($b:expr, $clients:expr, $cap:expr) => {
        $b.max_clients($clients)
            .max_servers(QUERY_MAX_SERVERS)
            .max_active_requests_per_client(QUERY_MAX_ACTIVE_REQUESTS)
            .max_response_buffer_size(QUERY_RESPONSE_BUFFER)
            .max_nodes($cap.nodes())
    };
}

/// Open `b` (a request-response builder) as `access` says, with `clients(cap)` clients when
/// creating.
macro_rules! open_request_response {
    ($b:expr, $sname:expr, $access:expr, $clients:expr) => {{
        use iceoryx2::service::builder::request_response::{
            RequestResponseOpenError as E, RequestResponseOpenOrCreateError as OE,
        };
        let full = || nodes_full(&$sname, MessagingPattern::RequestResponse);
        match $access {
            Access::Open => $b.open().map_err(|e| match e {
                E::ExceedsMaxNumberOfNodes => full(),
                e => ipc(e),
            }),
            Access::OpenOrCreate(cap) => request_response_settings!($b, $clients(cap), cap)
                .open_or_create()
                .map_err(|e| match e {
                    OE::RequestResponseOpenError(E::ExceedsMaxNumberOfNodes) => full(),
                    e => ipc(e),
                }),
        }
    }};
}

/// Open the query service.
pub fn open_query(
    node: &Node<ipc::Service>,
    name: &str,
    access: Access,
) -> Result<QueryFactory, ClientError> {
    let sname = service_name(&wire::query_service(name))?;
    let b = node
        .service_builder(&sname)
        .request_response::<Request, Response>();
    open_request_response!(b, sname, access, Capacity::query_clients)
}

/// Open the batch prediction service.
pub fn open_batch(
    node: &Node<ipc::Service>,
    name: &str,
    access: Access,
) -> Result<BatchFactory, ClientError> {
    let sname = service_name(&wire::batch_service(name))?;
    let b = node
        .service_builder(&sname)
        .request_response::<[f64], [f64]>()
        .request_user_header::<BatchHeader>()
        .response_user_header::<BatchHeader>();
    open_request_response!(b, sname, access, Capacity::batch_clients)
}

/// Open the acknowledged ingest service.
pub fn open_ingest(
    node: &Node<ipc::Service>,
    name: &str,
    access: Access,
) -> Result<IngestFactory, ClientError> {
    let sname = service_name(&wire::ingest_service(name))?;
    let b = node
        .service_builder(&sname)
        .request_response::<[f64], IngestHeader>()
        .request_user_header::<IngestHeader>();
    open_request_response!(b, sname, access, Capacity::query_clients)
}

/// Open the wake-up event service (event mode).
pub fn open_wake(
    node: &Node<ipc::Service>,
    name: &str,
    access: Access,
) -> Result<WakeFactory, ClientError> {
    use iceoryx2::service::builder::event::{EventOpenError as E, EventOpenOrCreateError as OE};
    let sname = service_name(&wire::wake_service(name))?;
    let b = node.service_builder(&sname).event();
    let full = || nodes_full(&sname, MessagingPattern::Event);
    match access {
        Access::Open => b.open().map_err(|e| match e {
            E::ExceedsMaxNumberOfNodes => full(),
            e => ipc(e),
        }),
        Access::OpenOrCreate(cap) => b
            .max_notifiers(cap.notifiers())
            .max_listeners(WAKE_MAX_LISTENERS)
            .max_nodes(cap.nodes())
            .open_or_create()
            .map_err(|e| match e {
                OE::EventOpenError(E::ExceedsMaxNumberOfNodes) => full(),
                e => ipc(e),
            }),
    }
}

/// Remove the iceoryx2 resources of nodes whose processes died (a `kill -9` leaves them
/// behind, and with them a dead service's ports). Returns how many nodes were removed.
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

/// Let iceoryx2 log only errors unless the environment variable `IOX2_LOG_LEVEL` says
/// otherwise (its default level warns on every start that no config file was found, which
/// is the normal case: the protocol sets every service setting itself).
pub fn quiet_iceoryx2_logs() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Whether any of the five services of model `name` (`N/samples`, `N/query`, `N/batch`,
/// `N/ingest`, `N/wake`) exists: a running service, or a client still holding them open.
/// After every participant has exited (or its dead node was cleaned up) this is `false`.
pub fn service_exists(name: &str) -> bool {
    use MessagingPattern as P;
    let cfg = iceoryx2::config::Config::global_config();
    [
        (wire::samples_service(name), P::PublishSubscribe),
        (wire::query_service(name), P::RequestResponse),
        (wire::batch_service(name), P::RequestResponse),
        (wire::ingest_service(name), P::RequestResponse),
        (wire::wake_service(name), P::Event),
    ]
    .iter()
    .any(|(n, p)| {
        ServiceName::new(n)
            .ok()
            .and_then(|sn| ipc::Service::does_exist(&sn, cfg, *p).ok())
            .unwrap_or(false)
    })
}
