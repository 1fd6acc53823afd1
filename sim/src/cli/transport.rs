//! How `stream` and `fleet` reach the learner service: [`TransportArgs`] (`--transport ipc|zenoh`,
//! `--connect ENDPOINT`, `--zenoh-config FILE`) and `with_remote!`, which connects the client
//! of the transport and runs one generic body with it.

use std::path::PathBuf;

use anyhow::Result;
use lsogp_sim::remote::Transport;

/// How to reach the learner service: `--transport`, and for Zenoh its endpoints.
#[derive(clap::Args, Debug, Clone)]
pub struct TransportArgs {
    /// `ipc` (iceoryx2, this host) or `zenoh` (TCP; needs the feature `zenoh`).
    #[arg(long, default_value = "ipc", value_parser = str::parse::<Transport>)]
    pub transport: Transport,
    /// Zenoh: an endpoint of the service to connect to, `tcp/HOST:PORT` (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh: a full Zenoh configuration (JSON5; TLS, access control, a router);
    /// `--connect` endpoints replace its own.
    #[arg(long, value_name = "FILE.json5")]
    pub zenoh_config: Option<PathBuf>,
}

impl TransportArgs {
    /// The Zenoh session settings (an error unless `--transport zenoh` has somewhere to go,
    /// and for Zenoh settings without `--transport zenoh`).
    pub fn endpoints(&self) -> Result<lsogp_client::Endpoints> {
        let e = lsogp_client::Endpoints {
            listen: Vec::new(),
            connect: self.connect.clone(),
            config: self.zenoh_config.clone(),
        };
        match self.transport {
            Transport::Zenoh if e.is_empty() => {
                anyhow::bail!("--transport zenoh needs --connect ENDPOINT or --zenoh-config FILE")
            }
            Transport::Ipc if !e.is_empty() => {
                anyhow::bail!("--connect and --zenoh-config are for --transport zenoh")
            }
            _ => Ok(e),
        }
    }
}

/// Connect to `service` over `to` and call `then` with the client (one generic body for
/// both transports).
macro_rules! with_remote {
    ($to:expr, $service:expr, $timeout:expr, |$c:ident| $then:expr) => {{
        let endpoints = $to.endpoints()?;
        match $to.transport {
            lsogp_sim::remote::Transport::Ipc => {
                let $c = anyhow::Context::with_context(
                    lsogp_client::Client::connect($service, $timeout),
                    || format!("connecting to the learner service {:?}", $service),
                )?;
                $then
            }
            #[cfg(feature = "zenoh")]
            lsogp_sim::remote::Transport::Zenoh => {
                let $c = lsogp_sim::remote::connect_zenoh($service, &endpoints, $timeout)?;
                $then
            }
            #[cfg(not(feature = "zenoh"))]
            lsogp_sim::remote::Transport::Zenoh => {
                let _ = endpoints;
                anyhow::bail!("this lsogp-sim was built without the feature zenoh (cargo build -p lsogp-sim --features zenoh)")
            }
        }
    }};
}
pub(crate) use with_remote;
