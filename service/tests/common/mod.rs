//! Helpers of the service's integration tests: a service child process under a unique
//! name, reaped on drop; sample streams; `ctl`. The watchdog and the reaping helpers are
//! lsogp-testkit's, shared with the other crates' tests.
#![allow(
    dead_code,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    missing_docs
)]

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use iceoryx2::prelude::*;
use lsogp_client::wire::{Request, Response, Sample};
use lsogp_client::{Access, Client};
#[allow(unused_imports)]
pub use lsogp_testkit::process::{self, watchdog};
use rand::{Rng, SeedableRng};

/// A loopback port free a moment ago (the OS picks it).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running service, killed and reaped on drop.
pub struct Service {
    pub child: Child,
    pub name: String,
    pub reaped: bool,
}

impl Service {
    pub fn start(test: &str) -> Self {
        Self::start_with(&format!("lsogp-test-{}-{test}", std::process::id()), &[])
    }

    pub fn start_with(name: &str, extra: &[&str]) -> Self {
        let name = name.to_string();
        // The arm preset unless a --config is given.
        let preset: &[&str] = if extra.contains(&"--config") {
            &[]
        } else {
            &["--preset", "arm"]
        };
        let child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
            .args(["--name", &name])
            .args(preset)
            .args(extra)
            .stdout(Stdio::null())
            .stderr(
                std::fs::File::create(std::env::temp_dir().join(format!("{name}.log"))).unwrap(),
            )
            .spawn()
            .unwrap();
        Self {
            child,
            name,
            reaped: false,
        }
    }

    pub fn client(&self) -> Client {
        match Client::connect(&self.name, Duration::from_secs(5)) {
            Ok(c) => c,
            Err(e) => {
                let log = std::fs::read_to_string(
                    std::env::temp_dir().join(format!("{}.log", self.name)),
                );
                panic!("connect to {}: {e}; service log: {log:?}", self.name)
            }
        }
    }

    /// SIGTERM and wait for the process to exit; returns its exit status.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let status = process::terminate(&mut self.child);
        self.reaped = true;
        status
    }

    pub fn kill9(&mut self) {
        let _ = self.child.kill(); // SIGKILL
        let _ = self.child.wait();
        self.reaped = true;
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if !self.reaped {
            // SIGTERM first (clean shutdown), then SIGKILL; always reaped.
            process::stop(&mut self.child, Duration::from_secs(3));
        }
    }
}

pub fn arm_like(q: &[f64]) -> [f64; 3] {
    let s: f64 = q.iter().sum();
    [
        q[0].cos() + 0.3 * s.sin(),
        q[1].sin() * q[2].cos(),
        0.2 * (q[3] - q[4] + q[5] * q[6]).sin(),
    ]
}

pub fn samples(n: usize, seed: u64) -> Vec<([f64; 7], [f64; 3])> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let q: [f64; 7] = std::array::from_fn(|_| r.random_range(-1.5..1.5));
            (q, arm_like(&q))
        })
        .collect()
}

/// Wait for `child` to exit; SIGKILL, reap and fail after `limit`.
pub fn wait_with_deadline(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    process::wait_with_deadline(child, limit, "the process")
}

pub type ReqPort = iceoryx2::port::client::Client<ipc::Service, Request, (), Response, ()>;
pub type SamplePort = iceoryx2::port::publisher::Publisher<ipc::Service, Sample, ()>;

/// Raw ports on a running service (no client-side checks), for what the service must do
/// with requests and samples the Rust client would refuse to send. A spin-mode service is
/// needed (nothing notifies `N/wake`).
pub struct Raw {
    pub publisher: SamplePort,
    pub query: ReqPort,
    _node: Node<ipc::Service>,
}

impl Raw {
    pub fn open(name: &str) -> Self {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let publisher = lsogp_client::open_samples(&node, name, Access::Open)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        let query = lsogp_client::open_query(&node, name, Access::Open)
            .unwrap()
            .client_builder()
            .create()
            .unwrap();
        Self {
            publisher,
            query,
            _node: node,
        }
    }

    /// Send a request as it is and wait (up to 30 s) for its answer.
    pub fn request(&self, r: &Request) -> Response {
        let mut req = self.query.loan().unwrap();
        *req.payload_mut() = *r;
        let pending = req.send().unwrap();
        let end = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(a) = pending.receive().unwrap() {
                return *a.payload();
            }
            assert!(std::time::Instant::now() < end, "no answer to {r:?}");
            std::hint::spin_loop();
        }
    }

    /// Publish a sample as it is.
    pub fn sample(&self, s: &Sample) {
        let mut loan = self.publisher.loan().unwrap();
        *loan.payload_mut() = *s;
        loan.send().unwrap();
    }
}

/// Run `lsogp-service ctl --name NAME ARGS…` and return its JSON output; fails the test with
/// its stderr if it fails.
pub fn ctl_json(name: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["ctl", "--name", name, "--timeout-ms", "10000"])
        .args(args)
        .output()
        .unwrap();
    let out = process::succeeded(out, &format!("ctl {args:?}"));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A fresh snapshot path in the temporary folder for `test` (any file there is removed).
pub fn snapshot_path(test: &str) -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!("lsogp-test-{}-{test}.snap", std::process::id()));
    let _ = std::fs::remove_file(&p);
    p
}

/// A snapshot path, a unique service name and the arguments of a service that writes its
/// snapshot only on request and at exit.
pub fn with_snapshot(test: &str) -> (std::path::PathBuf, String, Vec<String>) {
    let snap = snapshot_path(test);
    let name = format!("lsogp-test-{}-{test}", std::process::id());
    let args = [
        "--snapshot",
        snap.to_str().unwrap(),
        "--snapshot-every",
        "0",
    ]
    .map(String::from)
    .to_vec();
    (snap, name, args)
}
