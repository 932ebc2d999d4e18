//! Helpers for the cross-process tests in `tests/`: build the role binaries once (cargo only
//! sets `CARGO_BIN_EXE_*` for a package's own binaries) and find them.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::sync::OnceLock;

/// The directory holding `coordinator`, `learner`, `actor` and `perturber`, built (debug profile) on first
/// use with the same cargo that runs the tests.
pub fn bin_dir() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = std::process::Command::new(cargo)
            .current_dir(&root)
            .args([
                "build",
                "--bins",
                "-p",
                "tpsp-coordinator",
                "-p",
                "tpsp-learner",
                "-p",
                "tpsp-actor",
                "-p",
                "tpsp-perturber",
            ])
            .status();
        match status {
            Ok(s) if s.success() => {}
            other => panic!("building the role binaries failed: {other:?}"),
        }
        let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| root.join("target"));
        target.join("debug")
    })
    .clone()
}

/// A fresh temporary directory for one test.
pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "tpsp-{tag}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("creating {}: {e}", d.display()));
    d
}
