//! Helpers of the service's integration tests: a service child process under a unique
//! name, reaped on drop; a watchdog that also serialises the tests; sample streams.
#![allow(
    dead_code,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    missing_docs
)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use lsogp_client::Client;
use rand::{Rng, SeedableRng};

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
        let child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
            .args(["--name", &name, "--preset", "arm"])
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
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let status = self.child.wait().unwrap();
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
        if self.reaped {
            return;
        }
        // SIGTERM first (clean shutdown), then SIGKILL; always reap.
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.kill9();
    }
}

/// One spinning service at a time: the machine has two cores, and each service busy-polls.
pub static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Fail the test instead of hanging forever; also serialises the tests (see above).
pub fn watchdog(secs: u64) -> impl Drop {
    let lock = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    struct Guard(
        std::sync::Arc<std::sync::atomic::AtomicBool>,
        #[allow(dead_code)] std::sync::MutexGuard<'static, ()>,
    );
    impl Drop for Guard {
        fn drop(&mut self) {
            self.0.store(true, std::sync::atomic::Ordering::SeqCst);
        }
    }
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let d = done.clone();
    std::thread::spawn(move || {
        let end = Instant::now() + Duration::from_secs(secs);
        while Instant::now() < end {
            if d.load(std::sync::atomic::Ordering::SeqCst) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!("watchdog: test exceeded {secs} s");
        std::process::exit(101);
    });
    Guard(done, lock)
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

/// Wait for `child` to exit; SIGKILL, reap and fail after `limit` (so a regression cannot
/// leave a process behind or hang until the watchdog).
pub fn wait_with_deadline(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("process {} did not exit within {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(10));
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
    assert!(
        out.status.success(),
        "ctl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}
