//! Transparent huge pages for the heap.
//!
//! Stepping many envs touches a few cache lines in each of tens of thousands of 4 KiB pages
//! per step, so TLB misses cost as much as the cache misses (`sim bench`: 1.09–1.2× faster on
//! 2 MiB pages). Where the kernel grants huge pages only on request (`madvise` mode, the usual
//! default), glibc requests them for its heap when started with
//! `GLIBC_TUNABLES=glibc.malloc.hugetlb=1`. Tunables are read only at process start, so
//! [`reexec`] re-runs the process once with it set (same pid, arguments and descriptors).
//!
//! It does nothing when `TPSP_HUGEPAGES=0`, when `GLIBC_TUNABLES` is already set (the user's
//! choice stands; children of a re-run process inherit it), when the kernel's mode is `always`
//! or `never`, off Linux/glibc, under valgrind (which would not follow the re-run), and in the
//! re-run process itself.

/// The environment variable that turns the re-run off (`0`).
pub const OPT_OUT_VAR: &str = "TPSP_HUGEPAGES";
const TUNABLES_VAR: &str = "GLIBC_TUNABLES";
const TUNABLE: &str = "glibc.malloc.hugetlb=1";
const THP_MODE_PATH: &str = "/sys/kernel/mm/transparent_hugepage/enabled";
/// Set in the re-run process's environment.
const RERUN_MARKER: &str = "TPSP_HUGEPAGES_RERUN";

/// Re-run this process with glibc's heap on transparent huge pages, where that changes
/// anything (see the module docs). Call first thing in `main`, before any thread starts.
/// Returns only when it does not re-run (or the re-run failed, which is reported on stderr).
pub fn reexec() {
    if !cfg!(all(target_os = "linux", target_env = "gnu")) {
        return;
    }
    // The marker guards against a loop should the loader ever drop the tunable (as it does for
    // set-uid programs).
    let off = std::env::var_os(OPT_OUT_VAR).is_some_and(|v| v == "0");
    if off || std::env::var_os(TUNABLES_VAR).is_some() || std::env::var_os(RERUN_MARKER).is_some() {
        return;
    }
    if std::env::var_os("LD_PRELOAD").is_some_and(|v| v.to_string_lossy().contains("vgpreload")) {
        return;
    }
    if kernel_mode().as_deref() != Some("madvise") {
        return;
    }
    run_again();
}

#[cfg(unix)]
fn run_again() {
    use std::os::unix::process::CommandExt;
    let Ok(exe) = std::env::current_exe() else { return };
    let mut args = std::env::args_os();
    let arg0 = args.next().unwrap_or_else(|| exe.clone().into_os_string());
    // `exec` returns only if it failed; go on with ordinary pages then.
    let err =
        std::process::Command::new(&exe).arg0(arg0).args(args).env(TUNABLES_VAR, TUNABLE).env(RERUN_MARKER, "1").exec();
    eprintln!(
        "note: could not re-run {} with {TUNABLES_VAR}={TUNABLE} ({err}); going on with 4 KiB pages",
        exe.display()
    );
}

#[cfg(not(unix))]
fn run_again() {}

/// The kernel's transparent-huge-page mode (`always`, `madvise` or `never`), if readable.
pub fn kernel_mode() -> Option<String> {
    let s = std::fs::read_to_string(THP_MODE_PATH).ok()?;
    parse_mode(&s).map(str::to_owned)
}

/// The bracketed choice of a sysfs mode line such as `always [madvise] never`.
fn parse_mode(s: &str) -> Option<&str> {
    let (_, rest) = s.split_once('[')?;
    rest.split_once(']').map(|(m, _)| m)
}

/// One line on this process's heap pages, for benchmark reports: the kernel mode, whether the
/// glibc tunable is on, and the anonymous memory on huge pages now.
pub fn status() -> String {
    let mode = kernel_mode().unwrap_or_else(|| "unknown".into());
    let tunable = std::env::var(TUNABLES_VAR).is_ok_and(|v| v.contains(TUNABLE));
    let huge_kib = std::fs::read_to_string("/proc/self/smaps_rollup").ok().and_then(|s| {
        s.lines()
            .find_map(|l| l.strip_prefix("AnonHugePages:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
    });
    let huge = huge_kib.map_or_else(|| "unknown".into(), |k| format!("{:.0} MiB", k as f64 / 1024.0));
    let on = if tunable { "on" } else { "off" };
    format!("kernel THP mode {mode}; {TUNABLE} {on}; {huge} of anonymous memory on huge pages")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sysfs_mode_lines_parse() {
        assert_eq!(parse_mode("always [madvise] never\n"), Some("madvise"));
        assert_eq!(parse_mode("[always] madvise never"), Some("always"));
        assert_eq!(parse_mode("always madvise never"), None);
    }
}
