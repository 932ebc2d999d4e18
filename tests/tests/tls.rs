//! `coordinator up` under mutual TLS, on the real binaries: `coordinator certs` makes the
//! files, the environment carries them (never config.toml or a command line), and every role
//! (learner, actor, perturber) joins over TLS and the short run completes.

use std::process::Command;
use tpsp_tests::{bin_dir, temp_dir};

#[test]
fn up_runs_under_mutual_tls() {
    let bins = bin_dir();
    let dir = temp_dir("tls-up");
    let out = Command::new(bins.join("coordinator"))
        .args(["certs", "--out"])
        .arg(dir.join("certs"))
        .output()
        .expect("coordinator certs runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let exports = String::from_utf8_lossy(&out.stdout);
    assert!(exports.contains("TPSP_TLS_CA="), "{exports}");
    let run_dir = dir.join("run");
    let c = dir.join("certs");
    let out = Command::new(bins.join("coordinator"))
        .args(["up", "--addr", "127.0.0.1:0", "--env-steps", "20000", "--no-eval", "--run-dir"])
        .arg(&run_dir)
        .args(["--set", "run.scenes=gen:*@0..20", "--set", "actor.num_envs=16", "--set", "actor.chunk_steps=32"])
        .args(["--set", "actor.scene_prefetch=16", "--set", "learner.batch_size=1024"])
        .args(["--set", "learner.minibatch_size=512", "--set", "perturber.addr=127.0.0.1:0"])
        .args(["--set", "perturber.update_interval=1", "--set", "perturber.update_batch=16"])
        .args(["--set", "coordinator.http_addr="])
        .env(tpsp_proto_env::CA, c.join("ca.pem"))
        .env(tpsp_proto_env::CERT, c.join("cert.pem"))
        .env(tpsp_proto_env::KEY, c.join("key.pem"))
        .env(tpsp_proto_env::CLIENT_AUTH, "1")
        .output()
        .expect("coordinator up runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "coordinator up failed under TLS:\n{err}");
    assert!(err.contains("serving on https://127.0.0.1:"), "{err}");
    let rows = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap().lines().count() - 1;
    assert!(rows >= 1, "no version was published under TLS:\n{err}");
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(!config.contains("cert.pem") && !config.contains("key.pem"), "TLS files leaked into config.toml");
    // The perturber served TLS too, and the actors reached it.
    let perturber_log = std::fs::read_to_string(run_dir.join("logs/perturber-0.log")).unwrap_or_default();
    assert!(perturber_log.contains("serving on https://"), "the perturber did not serve TLS:\n{perturber_log}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The variable names of `tpsp_proto::tls` (this crate spawns binaries and does not link them).
mod tpsp_proto_env {
    pub const CA: &str = "TPSP_TLS_CA";
    pub const CERT: &str = "TPSP_TLS_CERT";
    pub const KEY: &str = "TPSP_TLS_KEY";
    pub const CLIENT_AUTH: &str = "TPSP_TLS_CLIENT_AUTH";
}
