//! The trajectory relay on the real binaries: `coordinator up` with one actor on shared memory
//! and the learner serving `tpsp.v1.TrajectoryRelay`, and a second actor started by hand with
//! `--transport grpc`, as a remote one would be. The learner takes chunks from both sources at
//! once, and the run completes with both actors stopping by themselves.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tpsp_tests::{bin_dir, stderr_lines, temp_dir};

/// The value of `key=N` in the learner's last `stopping` line.
fn field(log: &str, key: &str) -> Option<u64> {
    let line = log.lines().rev().find(|l| l.contains("stopping"))?;
    let rest = &line[line.find(&format!("{key}="))? + key.len() + 1..];
    rest.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
}

#[test]
fn the_learner_takes_chunks_from_shared_memory_and_the_relay_at_once() {
    let bins = bin_dir();
    let dir = temp_dir("relay-up");
    let run_dir = dir.join("run");
    let mut up = Command::new(bins.join("coordinator"))
        .args(["up", "--addr", "127.0.0.1:0", "--env-steps", "40000", "--no-eval", "--run-dir"])
        .arg(&run_dir)
        .args(["--config", "configs/vanilla_ppo.toml"])
        .args(["--set", "run.scenes=gen:*@0..20", "--set", "actor.num_actors=1", "--set", "actor.num_envs=16"])
        .args(["--set", "actor.chunk_steps=32", "--set", "actor.scene_prefetch=16"])
        .args(["--set", "learner.batch_size=1024", "--set", "learner.minibatch_size=512"])
        .args(["--set", "learner.relay_addr=127.0.0.1:0", "--set", "coordinator.http_addr="])
        // Heartbeats every second: the remote actor learns the relay's address from one.
        .args(["--set", "coordinator.lease_ms=3000"])
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .stderr(Stdio::piped())
        .spawn()
        .expect("coordinator up starts");
    // The coordinator's address, from its first line; the rest of stderr is kept.
    let (rx, reader) = stderr_lines(&mut up);
    let deadline = Instant::now() + Duration::from_secs(60);
    let url = loop {
        let line = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())).expect("up names its address");
        if let Some(i) = line.find("serving on ") {
            break line[i + "serving on ".len()..].split(';').next().unwrap().trim().to_string();
        }
    };
    let remote = Command::new(bins.join("actor"))
        .args(["run", "--coordinator", &url, "--name", "actor-remote", "--id", "7", "--transport", "grpc"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the remote actor starts");
    let status = up.wait().unwrap();
    let err = reader.join().unwrap();
    let remote = remote.wait_with_output().unwrap();
    let remote_log = String::from_utf8_lossy(&remote.stdout).to_string() + &String::from_utf8_lossy(&remote.stderr);
    assert!(status.success(), "coordinator up failed:\n{err}");
    assert!(remote.status.success(), "the remote actor did not stop by itself:\n{remote_log}");
    assert!(remote_log.contains("trajectory relay"), "the remote actor did not take the relay:\n{remote_log}");
    let learner = std::fs::read_to_string(run_dir.join("logs/learner-0.log")).unwrap();
    let (shm, relay) = (field(&learner, "chunks_shm"), field(&learner, "chunks_relay"));
    assert!(shm.is_some_and(|n| n > 0), "no chunk over shared memory ({shm:?}):\n{learner}");
    assert!(relay.is_some_and(|n| n > 0), "no chunk over the relay ({relay:?}):\n{learner}\n{remote_log}");
    assert_eq!(field(&learner, "dropped_bad"), Some(0), "{learner}");
    let _ = std::fs::remove_dir_all(&dir);
}
