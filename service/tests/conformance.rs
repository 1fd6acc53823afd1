//! The transport conformance suite (lsogp-testkit) over iceoryx2: the real `lsogp-service`
//! binary (`--preset arm`, each case its own unique name) and the `Client`, against the
//! in-process reference with the same parameters. Test names: `conformance::ipc::<case>`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;

mod conformance {
    use std::time::Duration;

    use lsogp::{Params, ValidParams};
    use lsogp_client::Client;
    use lsogp_testkit::conformance::{Fixture, Outage};
    use lsogp_testkit::process::{unique, watchdog, Watchdog};

    use crate::common::Service;

    pub struct Ipc {
        // Dropped in this order: the client, then the service (stopped and reaped), then the
        // watchdog, which lets the next case run.
        client: Client,
        service: Service,
        _watchdog: Watchdog,
    }

    /// Per-call timeout: long enough for a loaded machine, short enough for the outage case.
    const TIMEOUT: Duration = Duration::from_millis(1500);

    impl Fixture for Ipc {
        type L = Client;

        fn params(&self) -> ValidParams {
            Params::arm().check().unwrap()
        }

        fn learner(&mut self) -> &mut Client {
            &mut self.client
        }
    }

    impl Outage for Ipc {
        fn take_down(&mut self) {
            self.service.kill9();
        }

        fn bring_back(&mut self) {
            self.service = Service::start_with(&self.service.name, &[]);
        }
    }

    pub fn ipc(_case: &str) -> Ipc {
        let watchdog = watchdog(180);
        let service = Service::start_with(&unique("conf"), &[]);
        let mut client = service.client();
        client.set_timeout(TIMEOUT);
        Ipc {
            client,
            service,
            _watchdog: watchdog,
        }
    }

    lsogp_testkit::conformance_suite!(ipc, super::ipc, outage);
}
