//! Children that do not outlive the `coordinator up` that started them.
//!
//! `coordinator up` sets [`PARENT_PID_ENV`] to its own pid for every child it spawns. A child
//! that calls [`exit_with_parent`] watches its parent: once the parent is gone (the child is
//! re-parented, its parent pid changes), it asks itself to stop with SIGTERM, so each role's
//! ordinary graceful stop runs (the learner's final checkpoint, the perturber's G_φ checkpoint,
//! its port released), and exits after [`ORPHAN_GRACE`] if that stop hangs. A worker started
//! elsewhere (compose, Kubernetes, by hand) has no such variable and is not watched: there the
//! orchestrator owns its lifetime. Without this a `kill -9` of the coordinator left its actors
//! and perturber running, the perturber holding its port, so `--resume` failed with "Address
//! already in use" (issue #13).

use std::time::Duration;

/// The variable that names the pid a child must not outlive.
pub const PARENT_PID_ENV: &str = "TPSP_PARENT_PID";

/// How often the parent is checked.
pub const POLL: Duration = Duration::from_millis(250);

/// How long a graceful stop may take before the orphan exits anyway.
pub const ORPHAN_GRACE: Duration = Duration::from_secs(20);

/// The exit status of an orphan whose graceful stop did not finish in time.
pub const ORPHAN_EXIT_CODE: i32 = 3;

/// The pid in [`PARENT_PID_ENV`], when set to a number.
pub fn expected_parent() -> Option<u32> {
    std::env::var(PARENT_PID_ENV).ok()?.trim().parse().ok()
}

/// Has the process lost the parent it was started under?
pub fn orphaned(expected: u32) -> bool {
    std::os::unix::process::parent_id() != expected
}

/// Watch the parent named by [`PARENT_PID_ENV`] on a thread of its own (see the module docs).
/// Returns whether a watch was started. A variable that does not name our actual parent is
/// reported and ignored (an inherited variable, e.g. a worker started by hand from a shell
/// under a coordinator).
pub fn exit_with_parent(role: &'static str) -> bool {
    let Some(expected) = expected_parent() else { return false };
    if orphaned(expected) {
        tracing::warn!(
            "{PARENT_PID_ENV}={expected} is not this {role}'s parent ({}): not watching it",
            std::os::unix::process::parent_id()
        );
        return false;
    }
    let spawned = std::thread::Builder::new().name("parent-watch".into()).spawn(move || {
        while !orphaned(expected) {
            std::thread::sleep(POLL);
        }
        tracing::warn!("the coordinator (pid {expected}) is gone: this {role} stops");
        eprintln!("{role}: the coordinator (pid {expected}) is gone; stopping");
        // No libc dependency: `kill -TERM` runs the role's own graceful stop.
        let me = std::process::id().to_string();
        let _ = std::process::Command::new("kill").arg("-TERM").arg(&me).status();
        std::thread::sleep(ORPHAN_GRACE);
        tracing::error!("graceful stop did not finish within {ORPHAN_GRACE:?}: exiting");
        std::process::exit(ORPHAN_EXIT_CODE);
    });
    spawned.is_ok()
}

/// Cut a line-oriented log (`metrics.csv`, `perturber.csv`) back to its last complete line: a
/// process killed in the middle of an append can leave a torn last line, which the next append
/// would glue onto. Returns the bytes dropped (0 when the file ends in a newline or is empty).
pub fn drop_torn_tail(path: &std::path::Path) -> std::io::Result<u64> {
    let bytes = std::fs::read(path)?;
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(0);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    std::fs::OpenOptions::new().write(true).open(path)?.set_len(keep as u64)?;
    Ok((bytes.len() - keep) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_torn_last_line_is_cut_and_a_whole_file_is_kept() {
        let p = std::env::temp_dir().join(format!("tpsp-torn-{}.csv", std::process::id()));
        std::fs::write(&p, "a,b\n1,2\n3,").unwrap();
        assert_eq!(drop_torn_tail(&p).unwrap(), 2);
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a,b\n1,2\n");
        assert_eq!(drop_torn_tail(&p).unwrap(), 0);
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a,b\n1,2\n");
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn our_own_parent_is_not_an_orphan_and_another_pid_is() {
        let parent = std::os::unix::process::parent_id();
        assert!(!orphaned(parent));
        assert!(orphaned(parent.wrapping_add(1)));
    }
}
