//! `coordinator up --serve-only --topology FILE` on the real binaries: the coordinator spawns
//! nothing, holds the run until the topology's quorum has joined (the learner and both actors
//! here; workers started by hand, as an orchestrator would), or starts short after the quorum
//! timeout naming who is missing; `coordinator stats` shows each worker's host and transport.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};
use tpsp_tests::{bin_dir, stderr_lines, temp_dir};

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// One node, a learner and two actors (a vanilla run has no perturber).
fn write_topology(dir: &Path, timeout_s: u32) -> PathBuf {
    let p = dir.join("two_actors.toml");
    std::fs::write(
        &p,
        format!(
            "name = \"two_actors\"\nnodes = 1\n[learner]\ncount = 1\n[actor]\ncount = 2\n\
             [transport]\nnode_0 = \"iceoryx2\"\n[quorum]\ntimeout_s = {timeout_s}\n"
        ),
    )
    .unwrap();
    p
}

/// `coordinator up --serve-only --topology …` on a free port, its stderr lines sent to a
/// channel (and kept whole by the thread returned).
fn serve(topology: &Path, run_dir: &Path) -> (Child, Receiver<String>, std::thread::JoinHandle<String>, String) {
    let mut up = Command::new(bin_dir().join("coordinator"))
        .args(["up", "--serve-only", "--topology"])
        .arg(topology)
        .args(["--addr", "127.0.0.1:0", "--env-steps", "20000", "--no-eval", "--run-dir"])
        .arg(run_dir)
        .args(["--config", "configs/vanilla_ppo.toml"])
        .args(["--set", "run.scenes=gen:*@0..20", "--set", "actor.num_envs=16", "--set", "actor.chunk_steps=32"])
        .args(["--set", "actor.scene_prefetch=16", "--set", "learner.batch_size=1024"])
        .args(["--set", "learner.minibatch_size=512", "--set", "coordinator.http_addr="])
        .args(["--set", "coordinator.lease_ms=3000"])
        .env("TPSP_PROGRESS_S", "1")
        .current_dir(root())
        .stderr(Stdio::piped())
        .spawn()
        .expect("coordinator up starts");
    let (rx, reader) = stderr_lines(&mut up);
    let url = wait_for(&rx, "serving on ", Duration::from_secs(60));
    let url =
        url[url.find("serving on ").unwrap() + "serving on ".len()..].split(';').next().unwrap().trim().to_string();
    (up, rx, reader, url)
}

/// The first line from `rx` that holds `needle` (panics after `within`).
fn wait_for(rx: &Receiver<String>, needle: &str, within: Duration) -> String {
    let deadline = Instant::now() + within;
    loop {
        match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
            Ok(line) if line.contains(needle) => return line,
            Ok(_) => {}
            Err(e) => panic!("no line with {needle:?} within {within:?} ({e})"),
        }
    }
}

fn learner(url: &str, run_dir: &Path) -> Child {
    Command::new(bin_dir().join("learner"))
        .args(["--coordinator", url, "--name", "learner-0", "--run-dir"])
        .arg(run_dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the learner starts")
}

fn actor(url: &str, id: u32) -> Child {
    Command::new(bin_dir().join("actor"))
        .args(["run", "--coordinator", url, "--name", &format!("actor-{id}"), "--id", &id.to_string()])
        .args(["--transport", "shm"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the actor starts")
}

fn stats_json(url: &str) -> serde_json::Value {
    let out = Command::new(bin_dir().join("coordinator")).args(["stats", "--json", "--addr", url]).output().unwrap();
    assert!(out.status.success(), "coordinator stats: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn finish(mut up: Child, reader: std::thread::JoinHandle<String>, workers: Vec<Child>) -> String {
    let status = up.wait().unwrap();
    let err = reader.join().unwrap();
    assert!(status.success(), "coordinator up failed:\n{err}");
    for mut w in workers {
        let deadline = Instant::now() + Duration::from_secs(60);
        while w.try_wait().unwrap().is_none() {
            assert!(Instant::now() < deadline, "a worker did not stop by itself:\n{err}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    err
}

#[test]
fn the_run_waits_for_the_topologys_quorum_and_stats_show_host_and_transport() {
    let dir = temp_dir("topology-quorum");
    let (topology, run_dir) = (write_topology(&dir, 300), dir.join("run"));
    let (up, rx, reader, url) = serve(&topology, &run_dir);
    let learner = learner(&url, &run_dir);
    let a0 = actor(&url, 0);
    // Held: the learner and one actor of two have joined, and nothing is collected.
    wait_for(&rx, "(2 of 3 workers joined, 1 of 2 actors needed; missing actor-1", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(2));
    let held = stats_json(&url);
    assert_eq!(held["env_steps"], 0, "the run collected before its quorum: {held}");
    let a1 = actor(&url, 1);
    let line = wait_for(&rx, "the quorum of topology two_actors joined after", Duration::from_secs(120));
    assert!(line.contains("(3 of 3 workers); the run starts"), "{line}");
    // Host and transport per worker, once the actors have said theirs in a heartbeat.
    let deadline = Instant::now() + Duration::from_secs(60);
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
    loop {
        let s = stats_json(&url);
        if s["stopping"] == true {
            panic!("the run ended before every worker said its transport: {s}");
        }
        let workers = s["workers"].as_array().unwrap().clone();
        let said = |name: &str| workers.iter().find(|w| w["name"] == name).map(|w| w["transport"].clone());
        if said("actor-0").is_some_and(|t| t == "shm")
            && said("actor-1").is_some_and(|t| t == "shm")
            && said("learner-0").is_some_and(|t| t == "shm")
        {
            for w in &workers {
                assert_eq!(w["host"], host.as_str(), "{w}");
                assert!(w["peer"].as_str().unwrap().starts_with("127.0.0.1:"), "{w}");
            }
            break;
        }
        assert!(Instant::now() < deadline, "transports not reported: {s}");
        std::thread::sleep(Duration::from_millis(300));
    }
    let text = Command::new(bin_dir().join("coordinator")).args(["stats", "--addr", &url]).output().unwrap();
    let text = String::from_utf8_lossy(&text.stdout).to_string();
    assert!(text.contains("transport") && text.lines().any(|l| l.contains("actor-1") && l.contains(" shm ")), "{text}");
    let err = finish(up, reader, vec![learner, a0, a1]);
    assert!(err.contains("finished after"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn past_the_timeout_the_run_starts_short_naming_who_is_missing() {
    let dir = temp_dir("topology-timeout");
    let (topology, run_dir) = (write_topology(&dir, 3), dir.join("run"));
    let (up, rx, reader, url) = serve(&topology, &run_dir);
    let a0 = actor(&url, 0);
    // An actor alone does not start the run, even past the timeout: there is no learner.
    wait_for(
        &rx,
        "past the 3 s timeout, it starts once the learner and one actor have joined",
        Duration::from_secs(120),
    );
    let learner = learner(&url, &run_dir);
    let line = wait_for(&rx, "no full quorum after the 3 s timeout", Duration::from_secs(120));
    assert!(
        line.contains("starting with 2 of 3 workers (1 of the 2 actors the quorum asks for); missing actor-1"),
        "{line}"
    );
    let err = finish(up, reader, vec![learner, a0]);
    assert!(err.contains("finished after"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_topology_that_disagrees_with_the_run_config_is_refused_before_anything_starts() {
    let dir = temp_dir("topology-refused");
    let run_dir = dir.join("run");
    let out = Command::new(bin_dir().join("coordinator"))
        .args(["up", "--serve-only", "--topology", "deploy/topologies/cluster_16gpu.toml", "--addr", "127.0.0.1:0"])
        .arg("--run-dir")
        .arg(&run_dir)
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("places 16 actors; the run config has actor.num_actors = 2"), "{err}");
    assert!(!run_dir.exists(), "a refused start left a run directory");
    let out = Command::new(bin_dir().join("coordinator"))
        .args(["up", "--topology", "deploy/topologies/single_host.toml"])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--serve-only"), "--topology needs --serve-only");
    let _ = std::fs::remove_dir_all(&dir);
}
