//! Machine resources of a computation: the memory guard (what a test needs against what the
//! process may use), the worker pool and the derivation of per-test seeds.
//!
//! Memory: an allocation that fails inside the core aborts the interpreter (Rust's allocation
//! error handler does not unwind), so every large allocation is counted before the work starts
//! and a computation that would not fit is refused with [`FocusError::TooLarge`]. The figure
//! it is checked against is the smallest of MemAvailable (/proc/meminfo), the address-space and
//! data-segment limits (RLIMIT_AS, RLIMIT_DATA: `ulimit -v`, `ulimit -d`) less what the process
//! already uses, and the cgroup's memory.max less memory.current; the environment variable
//! [`MEMORY_OVERRIDE_VAR`] replaces it (tests, or a user who knows better).
use crate::error::{FocusError, Result};

/// Bytes of `n_mats` n x n f64 matrices for each of `workers` workers.
pub fn bytes_for(n: usize, n_mats: usize, workers: usize) -> u64 {
    (n as u64)
        .saturating_mul(n as u64)
        .saturating_mul(8)
        .saturating_mul(n_mats as u64)
        .saturating_mul(workers as u64)
}

/// Used when no limit can be read at all (no /proc).
pub const FALLBACK_MEMORY_CAP: u64 = 8 << 30;

/// Environment variable that, when set to a number of bytes, is the memory figure the guard
/// uses instead of what the system reports.
pub const MEMORY_OVERRIDE_VAR: &str = "FOCUS_RS_MEMORY_BYTES";

/// Memory the process may still allocate, in bytes, and where the figure comes from.
pub fn available_memory() -> (u64, String) {
    if let Some(bytes) = std::env::var(MEMORY_OVERRIDE_VAR)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
    {
        return (bytes, MEMORY_OVERRIDE_VAR.to_string());
    }
    let mut best: Option<(u64, String)> = None;
    let mut consider = |bytes: Option<u64>, what: &str| {
        if let Some(b) = bytes {
            if best.as_ref().is_none_or(|(have, _)| b < *have) {
                best = Some((b, what.to_string()));
            }
        }
    };
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok();
    consider(
        meminfo
            .as_deref()
            .and_then(|s| kib_field(s, "MemAvailable:")),
        "MemAvailable",
    );
    let status = std::fs::read_to_string("/proc/self/status").ok();
    let used = |field: &str| {
        status
            .as_deref()
            .and_then(|s| kib_field(s, field))
            .unwrap_or(0)
    };
    consider(
        address_space_limit().map(|l| l.saturating_sub(used("VmSize:"))),
        "the address-space limit (ulimit -v) less the process's size",
    );
    consider(
        data_limit().map(|l| l.saturating_sub(used("VmData:"))),
        "the data-segment limit (ulimit -d) less the process's data",
    );
    consider(
        cgroup_headroom(),
        "the cgroup's memory.max less memory.current",
    );
    best.unwrap_or((
        FALLBACK_MEMORY_CAP,
        "a fixed fallback (no limit readable)".into(),
    ))
}

/// `field:   123 kB` of a /proc file, in bytes.
fn kib_field(text: &str, field: &str) -> Option<u64> {
    text.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<u64>().ok())
        .map(|kb| kb.saturating_mul(1024))
}

/// The soft limit that `get` reads (None when unlimited or unreadable).
#[cfg(unix)]
fn soft_limit(get: impl FnOnce(&mut libc::rlimit) -> libc::c_int) -> Option<u64> {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    let rc = get(&mut limit);
    (rc == 0 && limit.rlim_cur != libc::RLIM_INFINITY).then_some(limit.rlim_cur)
}

#[cfg(unix)]
fn address_space_limit() -> Option<u64> {
    // SAFETY: getrlimit writes one rlimit struct through a valid pointer and reads nothing else.
    soft_limit(|l| unsafe { libc::getrlimit(libc::RLIMIT_AS, l) })
}

#[cfg(unix)]
fn data_limit() -> Option<u64> {
    // SAFETY: as above.
    soft_limit(|l| unsafe { libc::getrlimit(libc::RLIMIT_DATA, l) })
}

#[cfg(not(unix))]
fn address_space_limit() -> Option<u64> {
    None
}

#[cfg(not(unix))]
fn data_limit() -> Option<u64> {
    None
}

/// memory.max - memory.current of the process's cgroup (v2), when it has a limit.
fn cgroup_headroom() -> Option<u64> {
    let cgroups = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let path = cgroups.lines().find_map(|l| l.strip_prefix("0::"))?;
    let dir = std::path::Path::new("/sys/fs/cgroup").join(path.trim_start_matches('/'));
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
    let max = read("memory.max")?.trim().parse::<u64>().ok()?; // "max" = no limit
    let current = read("memory.current")
        .and_then(|s| s.trim().parse::<u64>().ok())
        .unwrap_or(0);
    Some(max.saturating_sub(current))
}

/// Errors with TooLarge when `matrices` n x n f64 matrices would not fit in the available
/// memory; the message says how much and suggests a `max_samples` that fits.
pub fn check_memory(n: usize, matrices: usize) -> Result<()> {
    check_memory_bytes(
        n,
        bytes_for(n, matrices, 1),
        &format!("{matrices} matrices of {n} x {n} float64"),
    )
}

/// Errors with TooLarge when `need` bytes (growing like n^2, for the suggested size) would not
/// fit in the available memory. `what` says what the bytes are.
pub fn check_memory_bytes(n: usize, need: u64, what: &str) -> Result<()> {
    let (available, source) = available_memory();
    check_memory_with(n, need, what, available, &source)
}

pub(crate) fn check_memory_with(
    n: usize,
    need: u64,
    what: &str,
    available: u64,
    source: &str,
) -> Result<()> {
    // Keep a margin for everything else in the process.
    let budget = available / 10 * 8;
    if need <= budget {
        return Ok(());
    }
    let fit = ((n as f64) * (budget as f64 / need as f64).sqrt()).floor() as usize;
    const GIB: f64 = (1u64 << 30) as f64;
    Err(FocusError::TooLarge(format!(
        "the test on {n} rows needs about {:.2} GiB ({what}) but only {:.2} GiB of memory is \
         available (from {source}); use max_samples={fit} or fewer (with repeats for more data), \
         fewer conditioning columns or fewer n_jobs",
        need as f64 / GIB,
        available as f64 / GIB
    )))
}

/// SplitMix64 mixing: independent-looking seeds from (seed, a, b, c).
pub(crate) fn derive_seed(seed: u64, a: u64, b: u64, c: u64) -> u64 {
    let mut x = seed;
    for v in [a, b, c] {
        x = x
            .wrapping_add(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(v.wrapping_mul(0xD1B5_4A32_D192_ED03));
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
    }
    x
}

/// Worker threads for `n_jobs`: None = all available cores.
pub fn resolve_workers(n_jobs: Option<usize>) -> usize {
    n_jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|v| v.get())
            .unwrap_or(1)
    })
}

/// A local rayon pool of `workers` threads (results never depend on the count).
pub fn worker_pool(workers: usize) -> Result<rayon::ThreadPool> {
    if workers == 0 {
        return Err(FocusError::InvalidOption(
            "n_jobs must be >= 1 (or None for all cores)".into(),
        ));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(workers)
        .build()
        .map_err(|e| {
            FocusError::Numerical(format!("could not start {workers} worker threads: {e}"))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_guard_refuses_what_does_not_fit_and_suggests_a_size() {
        let need = bytes_for(10_000, 6, 1);
        assert!(check_memory_with(10_000, need, "m", need * 2, "test").is_ok());
        match check_memory_with(10_000, need, "six matrices", need / 4, "a test figure") {
            Err(FocusError::TooLarge(m)) => {
                assert!(
                    m.contains("six matrices") && m.contains("a test figure"),
                    "{m}"
                );
                // A quarter of the memory (80% of it usable): sqrt(0.2) * 10000 rows.
                assert!(m.contains("max_samples=4472"), "{m}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn proc_fields_parse_as_bytes() {
        let text = "MemTotal:  100 kB\nMemAvailable:   2048 kB\n";
        assert_eq!(kib_field(text, "MemAvailable:"), Some(2048 * 1024));
        assert_eq!(kib_field(text, "VmSize:"), None);
    }
}
