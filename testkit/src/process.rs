//! Helpers for integration tests that run real processes: a [`watchdog`] that fails a hung
//! test (and serialises the tests, since each may start a busy-polling service on a machine
//! of two cores), [`unique`] names, fresh [`temp_dir`]s, and children that are always reaped
//! ([`wait_with_deadline`], [`stop`], [`terminate`]). A zombie is not seen as dead, so every
//! helper that ends a child also waits for it.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// One test at a time in a test binary (see the module docs).
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// Held for the length of a test: while it lives, the test is the only one of its binary
/// running; if the test outlives the limit, the whole test process exits with status 101
/// (a child that watches its stdin, or that the test's `Drop`s would stop, goes with it).
#[must_use = "the watchdog stops watching when dropped"]
pub struct Watchdog {
    done: Arc<AtomicBool>,
    _turn: MutexGuard<'static, ()>,
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.store(true, Ordering::SeqCst);
    }
}

/// Take this binary's turn and start a watchdog of `secs` seconds.
pub fn watchdog(secs: u64) -> Watchdog {
    let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    std::thread::spawn(move || {
        let end = Instant::now() + Duration::from_secs(secs);
        while Instant::now() < end {
            if d.load(Ordering::SeqCst) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!("watchdog: test exceeded {secs} s");
        std::process::exit(101);
    });
    Watchdog { done, _turn: turn }
}

/// A name no other test, test run or concurrent test binary uses:
/// `lsogp-<tag>-<pid>-<nanoseconds>-<counter>`.
pub fn unique(tag: &str) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("lsogp-{tag}-{}-{nanos}-{n}", std::process::id())
}

/// A fresh, empty folder under the system's temporary folder, named after `tag` and this
/// process (removed first if a previous run left it).
pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lsogp-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// Wait for `child` to exit; SIGKILL, reap and fail the test after `limit`, so that a
/// regression can neither leave a process behind nor hang until the watchdog.
pub fn wait_with_deadline(child: &mut Child, limit: Duration, what: &str) -> ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} (pid {}) did not exit within {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Send SIGTERM to `child` (through `kill(1)`: the tests have no libc binding).
pub fn sigterm(child: &Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
}

/// SIGTERM, then wait for the exit; returns its status.
pub fn terminate(child: &mut Child) -> ExitStatus {
    sigterm(child);
    child.wait().unwrap()
}

/// Stop a child politely, then firmly: SIGTERM, up to `grace` for it to exit, then SIGKILL.
/// Always reaped; returns the exit status if it exited by itself within `grace`.
pub fn stop(child: &mut Child, grace: Duration) -> Option<ExitStatus> {
    if let Ok(Some(status)) = child.try_wait() {
        return Some(status);
    }
    sigterm(child);
    let deadline = Instant::now() + grace;
    while Instant::now() < deadline {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// The output of a finished command, failing the test with its stderr if it failed.
pub fn succeeded(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A JSON file, parsed (fails the test naming the file).
pub fn json_file(path: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Fail the test unless the JSON object `v` has every key of `keys`.
pub fn assert_keys(v: &serde_json::Value, keys: &[&str]) {
    for k in keys {
        assert!(v.get(k).is_some(), "{v} lacks {k:?}");
    }
}
