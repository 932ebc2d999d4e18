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
        let mut cmd = std::process::Command::new(cargo);
        // The variables cargo sets for this test process (CARGO_MANIFEST_DIR=…/tests,
        // CARGO_PKG_NAME=tpsp-tests, …) are not the outer build's: build scripts that declare
        // `rerun-if-env-changed` on them (ring's does) would run again, and ring, rustls, tonic
        // and every role be rebuilt, once here and once more by the next `cargo test`.
        for (k, _) in std::env::vars_os() {
            let k = k.to_string_lossy();
            let set_for_tests =
                ["CARGO_PKG_", "CARGO_MANIFEST_", "CARGO_CRATE_", "CARGO_BIN_EXE_"].iter().any(|p| k.starts_with(p))
                    || ["CARGO_PRIMARY_PACKAGE", "CARGO_TARGET_TMPDIR", "OUT_DIR"].contains(&k.as_ref());
            if set_for_tests {
                cmd.env_remove(k.as_ref());
            }
        }
        let status = cmd
            .current_dir(&root)
            // The workspace's binaries with its test targets, so that features resolve as under
            // the README's `cargo test --workspace` (dev-dependencies included) and what that
            // build made is reused (`cargo build --bins -p …`, what this was, resolved them
            // without the dev-dependencies).
            .args(["build", "--workspace", "--bins", "--tests"])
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

/// A Python venv under the target directory (`<target>/py-<name>`) with `packages` installed by
/// pip, made on first use and reused after (a `.ready` marker records the packages). `None`,
/// with the reason on stderr, where python3, venv or pip (PyPI) is not available: the tests
/// that need it then skip. Used only to check the project, never at run time.
pub fn python_venv(name: &str, packages: &[&str]) -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| root.join("target"));
    let dir = target.join(format!("py-{name}"));
    let marker = dir.join(".ready");
    let want = packages.join(" ");
    if std::fs::read_to_string(&marker).is_ok_and(|s| s == want) {
        return Some(dir);
    }
    let run = |cmd: &mut std::process::Command, what: &str| -> Option<()> {
        match cmd.output() {
            Ok(o) if o.status.success() => Some(()),
            Ok(o) => {
                eprintln!("SKIP: {what} failed: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""));
                None
            }
            Err(e) => {
                eprintln!("SKIP: {what}: {e}");
                None
            }
        }
    };
    let _ = std::fs::remove_dir_all(&dir);
    run(std::process::Command::new("python3").args(["-m", "venv"]).arg(&dir), "python3 -m venv")?;
    run(
        std::process::Command::new(dir.join("bin/pip"))
            .args(["install", "-q", "--disable-pip-version-check"])
            .args(packages),
        &format!("pip install {want}"),
    )?;
    std::fs::write(&marker, &want).ok()?;
    Some(dir)
}

/// A headless Chromium to check the status page with: `$TPSP_CHROMIUM`, else the first of
/// `chromium`, `chromium-browser`, `google-chrome` on `PATH` (Debian's package is `chromium`).
/// `None`, with the reason on stderr, where there is none: the check then skips.
pub fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("TPSP_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in ["chromium", "chromium-browser", "google-chrome"] {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    eprintln!("SKIP: no Chromium (install Debian's `chromium` package, or set TPSP_CHROMIUM)");
    None
}

/// Read `child`'s stderr (piped) on a thread: each line goes to the returned channel as it
/// comes, and the thread returns them all, joined, when the stream ends.
pub fn stderr_lines(
    child: &mut std::process::Child,
) -> (std::sync::mpsc::Receiver<String>, std::thread::JoinHandle<String>) {
    use std::io::BufRead;
    let stderr = child.stderr.take().expect("the child's stderr is piped");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line.clone());
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    (rx, reader)
}
