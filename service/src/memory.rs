//! How much more memory this process may allocate, read from Linux's `/proc` and cgroup
//! files, so that a large allocation a request asks for (a fit's matrices) is refused with a
//! clear status instead of aborting the service when the allocator fails. Three limits, the
//! smallest wins: the machine's `MemAvailable`, the cgroup v2 `memory.max` less
//! the unreclaimable part of `memory.current`, for this process's group and those above it (a
//! container's or a systemd unit's cap), and `RLIMIT_AS` (`ulimit -v`)
//! less the address space in use. A limit that cannot be read (not Linux, no cgroup v2) is
//! left out; with none readable, nothing is known and the caller goes ahead.

use std::path::Path;

/// The smallest of the limits that can be read, in bytes, or `None` if none can.
pub(crate) fn available_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok();
    let status = std::fs::read_to_string("/proc/self/status").ok();
    let limits = std::fs::read_to_string("/proc/self/limits").ok();
    let cgroup = std::fs::read_to_string("/proc/self/cgroup")
        .ok()
        .and_then(|c| cgroup_headroom(&c, Path::new("/sys/fs/cgroup")));
    [
        meminfo.as_deref().and_then(mem_available),
        cgroup,
        match (limits.as_deref(), status.as_deref()) {
            (Some(l), Some(s)) => address_space_headroom(l, s),
            _ => None,
        },
    ]
    .into_iter()
    .flatten()
    .min()
}

/// `MemAvailable` of `/proc/meminfo`, in bytes.
fn mem_available(meminfo: &str) -> Option<u64> {
    kib_field(meminfo, "MemAvailable:")
}

/// The value of a `Name:   1234 kB` line, in bytes.
fn kib_field(text: &str, name: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(name))?;
    let kib: u64 = line[name.len()..].split_whitespace().next()?.parse().ok()?;
    Some(kib.saturating_mul(1024))
}

/// `RLIMIT_AS` (the soft "Max address space" of `/proc/self/limits`) less `VmSize` of
/// `/proc/self/status`; `None` when unlimited.
fn address_space_headroom(limits: &str, status: &str) -> Option<u64> {
    let line = limits
        .lines()
        .find(|l| l.starts_with("Max address space"))?;
    let soft = line["Max address space".len()..]
        .split_whitespace()
        .next()?;
    let limit: u64 = soft.parse().ok()?; // "unlimited" does not parse
    let used = kib_field(status, "VmSize:")?;
    Some(limit.saturating_sub(used))
}

/// The cgroup v2 headroom of this process's group (`0::/path` in `/proc/self/cgroup`) and of
/// every group above it, the smallest: `memory.max` less the memory charged to the group that
/// cannot be reclaimed (`memory.current` less the inactive page cache, `inactive_file` of
/// `memory.stat`: the journal's and the snapshots' writes fill the cache, which the kernel
/// drops before it refuses an allocation). `None` when no group sets a limit (`max`).
fn cgroup_headroom(cgroup: &str, root: &Path) -> Option<u64> {
    let rel = cgroup.lines().find_map(|l| l.strip_prefix("0::"))?;
    let mut dir = root.join(rel.trim_start_matches('/'));
    let mut least: Option<u64> = None;
    loop {
        if let Some(h) = group_headroom(&dir) {
            least = Some(least.map_or(h, |l| l.min(h)));
        }
        if dir == root || !dir.pop() || !dir.starts_with(root) {
            return least;
        }
    }
}

/// One group's `memory.max` less its unreclaimable charge; `None` without a limit.
fn group_headroom(dir: &Path) -> Option<u64> {
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
    let max: u64 = read("memory.max")?.trim().parse().ok()?;
    let current: u64 = read("memory.current")?.trim().parse().ok()?;
    let inactive: u64 = read("memory.stat")
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("inactive_file "))
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0);
    Some(max.saturating_sub(current.saturating_sub(inactive)))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn meminfo_and_limits_are_read() {
        let meminfo = "MemTotal:       24000000 kB\nMemFree:  100 kB\nMemAvailable:   2000 kB\n";
        assert_eq!(mem_available(meminfo), Some(2000 * 1024));
        assert_eq!(mem_available("MemTotal: 5 kB\n"), None);
        let limits = "Limit                     Soft Limit           Hard Limit           Units     \n\
                      Max address space         3221225472           unlimited            bytes     \n";
        let status = "Name:\tlsogp-service\nVmPeak:\t  999 kB\nVmSize:\t  1048576 kB\n";
        assert_eq!(
            address_space_headroom(limits, status),
            Some(3_221_225_472 - 1_073_741_824)
        );
        let unlimited =
            "Max address space         unlimited            unlimited            bytes\n";
        assert_eq!(address_space_headroom(unlimited, status), None);
    }

    #[test]
    fn a_cgroup_cap_is_read_and_max_means_none() {
        let root = std::env::temp_dir().join(format!("lsogp-memory-test-{}", std::process::id()));
        let dir = root.join("a/b");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("memory.max"), "3000000000\n").unwrap();
        std::fs::write(dir.join("memory.current"), "1000000000\n").unwrap();
        assert_eq!(cgroup_headroom("0::/a/b\n", &root), Some(2_000_000_000));
        // Inactive page cache can be reclaimed: it does not count against the headroom.
        std::fs::write(dir.join("memory.stat"), "anon 1\ninactive_file 400000000\n").unwrap();
        assert_eq!(cgroup_headroom("0::/a/b\n", &root), Some(2_400_000_000));
        // A tighter limit on a group above wins.
        let parent = root.join("a");
        std::fs::write(parent.join("memory.max"), "1500000000\n").unwrap();
        std::fs::write(parent.join("memory.current"), "1000000000\n").unwrap();
        assert_eq!(cgroup_headroom("0::/a/b\n", &root), Some(500_000_000));
        std::fs::remove_file(parent.join("memory.max")).unwrap();
        std::fs::write(dir.join("memory.max"), "max\n").unwrap();
        assert_eq!(cgroup_headroom("0::/a/b\n", &root), None);
        assert_eq!(cgroup_headroom("1:memory:/a/b\n", &root), None);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn this_machine_reports_some_headroom() {
        let a = available_bytes().expect("Linux has /proc/meminfo");
        assert!(a > 0);
    }
}
