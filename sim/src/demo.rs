//! The learner service as a child process of the simulator binary.
//!
//! `lsogp-sim serve` runs [`lsogp_service::run`] in the `lsogp-sim` binary itself, so
//! `cargo run -p lsogp-sim -- demo` works on a fresh clone without building or locating the
//! `lsogp-service` binary. [`ServiceChild`] starts it with a pipe on its stdin and the child
//! stops when that pipe closes ([`serve`] with `stop_on_eof`): when the parent stops it, and
//! also when the parent dies in any way, `kill -9` included, so no orphan is left. Ctrl-C in
//! a terminal reaches both processes; each stops cleanly on its own, and the parent then reaps
//! the child. Service names carry the parent's process id, and every service start removes
//! the resources of dead iceoryx2 nodes, so an interrupted run does not break the next one.

use std::io::Read;
use std::path::Path;
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::Plant;

/// How the service waits for work (its `--wait`): the wire's type.
pub use lsogp_client::wire::WaitMode;

/// Run the learner service for `plant` (Table I parameters) in this process until SIGINT or
/// SIGTERM, or, with `stop_on_eof`, until stdin closes; with `zenoh`, over Zenoh too (a build
/// without the feature `zenoh` refuses it at start).
pub fn serve(
    name: &str,
    plant: Plant,
    wait: WaitMode,
    stop_on_eof: bool,
    zenoh: Option<lsogp_client::Endpoints>,
) -> Result<()> {
    let params = plant
        .learner_params()
        .check()
        .context("learner parameters")?;
    let stop = Arc::new(AtomicBool::new(false));
    if stop_on_eof {
        let flag = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            let mut stdin = std::io::stdin();
            // Anything written is ignored; end of file or an error means the parent is gone.
            while matches!(stdin.read(&mut buf), Ok(n) if n > 0) {}
            flag.store(true, Ordering::Relaxed);
        });
    }
    let cfg = lsogp_service::Config {
        name: name.to_string(),
        params,
        snapshot: None,
        snapshot_every: None,
        max_streams: lsogp_service::DEFAULT_MAX_STREAMS,
        capacity: lsogp_client::wire::settings::Capacity::default(),
        fit: lsogp_service::FitConfig::default(),
        zenoh,
        wait,
        journal: None,
        on_mismatch: None,
    };
    lsogp_service::run(&cfg, &stop).context("learner service")?;
    Ok(())
}

/// A learner service running as a child process (`<exe> serve … --stop-on-eof`).
#[derive(Debug)]
pub struct ServiceChild {
    child: Option<Child>,
    stdin: Option<ChildStdin>,
    name: String,
}

impl ServiceChild {
    /// Start `exe serve --name NAME --plant PLANT --wait WAIT --stop-on-eof`, its log
    /// (stderr) going to `log`.
    pub fn spawn(exe: &Path, name: &str, plant: Plant, wait: WaitMode, log: &Path) -> Result<Self> {
        Self::spawn_with(exe, name, plant, wait, log, &[])
    }

    /// [`ServiceChild::spawn`] with more arguments for `serve` (`--zenoh-listen ENDPOINT`).
    pub fn spawn_with(
        exe: &Path,
        name: &str,
        plant: Plant,
        wait: WaitMode,
        log: &Path,
        extra: &[String],
    ) -> Result<Self> {
        let log_file = std::fs::File::create(log)
            .with_context(|| format!("cannot create {}", log.display()))?;
        let mut child = Command::new(exe)
            .args([
                "serve",
                "--name",
                name,
                "--plant",
                plant.name(),
                "--wait",
                wait.name(),
                "--stop-on-eof",
            ])
            .args(extra)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(log_file)
            .spawn()
            .with_context(|| format!("cannot start {} serve", exe.display()))?;
        let stdin = child.stdin.take();
        Ok(Self {
            child: Some(child),
            stdin,
            name: name.to_string(),
        })
    }

    /// The service's model name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The child's process id.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Whether the child has exited (reaping it if so).
    pub fn exited(&mut self) -> bool {
        match self.child.as_mut().map(Child::try_wait) {
            Some(Ok(Some(_))) | None => true,
            Some(Ok(None)) => false,
            Some(Err(_)) => true,
        }
    }

    /// Kill the child (`SIGKILL`, as a crash would) and reap it.
    pub fn kill(&mut self) -> Result<ExitStatus> {
        drop(self.stdin.take());
        let Some(mut child) = self.child.take() else {
            anyhow::bail!("the service child was already stopped");
        };
        let _ = child.kill();
        child.wait().context("reaping the killed service")
    }

    /// Stop the child: close its stdin, wait up to `timeout` for it to exit cleanly, else
    /// kill it. The child is always reaped. Returns its exit status.
    pub fn stop(&mut self, timeout: Duration) -> Result<ExitStatus> {
        drop(self.stdin.take());
        let Some(mut child) = self.child.take() else {
            anyhow::bail!("the service child was already stopped");
        };
        let deadline = Instant::now() + timeout;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => return Ok(status),
                Ok(None) => {}
                Err(e) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(e).context("waiting for the service");
                }
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                return child.wait().context("reaping the killed service");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for ServiceChild {
    fn drop(&mut self) {
        if self.child.is_some() {
            let _ = self.stop(Duration::from_secs(5));
        }
    }
}
