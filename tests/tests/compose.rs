//! The compose deployment (`deploy/docker-compose.yml`) on the real binaries, as issue #14 asks:
//! the image is built from this build's own role binaries (`deploy/build-images.sh --bin-dir`,
//! no pull), a short full-TPSP run goes up with two actors on shared memory and one remote actor
//! on the trajectory relay, and the remote actor's process is killed mid-run. Then:
//! - both actor groups contributed chunks (the learner's per-source counts, `chunks_shm` and
//!   `chunks_relay`), and the relay's count grew after the kill (the restarted actor rejoined);
//! - the killed actor was restarted by compose's restart policy, and nothing else restarted;
//! - the run ended by itself, and every container exited 0;
//! - `down -v` leaves no container, network or volume of the project behind.
//!
//! It skips, with a message, where there is no Docker engine or no compose (`docker compose` or
//! `docker-compose`).
//!
//! The kill is `docker kill --signal SIGHUP`: nothing in the actor handles SIGHUP (iceoryx2's
//! handler takes SIGINT, SIGTERM, SIGUSR1/2, SIGQUIT and SIGABRT), so the process dies at once
//! with no clean-up, as in a crash, and tini (`init: true`) exits 129. A plain `docker kill`
//! (SIGKILL) would kill it the same way, but Docker then disables the container's restart
//! policy until it is started by hand (Docker's `docker kill` documentation), so it could not
//! show a restart.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use tpsp_tests::{bin_dir, temp_dir};

/// What an actor prints once per start when it takes the relay (actor/src/main.rs).
const RELAY_LINE: &str = "chunks go to the learner's trajectory relay";

fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// Runs `cmd`; its stdout, or a panic with everything it printed.
fn run(cmd: &mut Command, what: &str) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `docker compose` (v2) or `docker-compose` (v1), whichever answers `version`.
fn compose_program() -> Option<Vec<String>> {
    let ok = |p: &[&str]| Command::new(p[0]).args(&p[1..]).arg("version").output().is_ok_and(|o| o.status.success());
    if ok(&["docker", "compose"]) {
        Some(vec!["docker".into(), "compose".into()])
    } else if ok(&["docker-compose"]) {
        Some(vec!["docker-compose".into()])
    } else {
        None
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

/// One compose project: its name, its variables, and `down -v` plus the image's removal when it
/// is dropped, so that a failing test leaves nothing running.
struct Project {
    program: Vec<String>,
    name: String,
    env: Vec<(String, String)>,
    image: String,
    down: bool,
}

impl Project {
    fn compose(&self) -> Command {
        let mut c = Command::new(&self.program[0]);
        c.args(&self.program[1..])
            .args(["-p", &self.name, "-f"])
            .arg(repo().join("deploy/docker-compose.yml"))
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    /// (container id, service) of every container of the project, running or not.
    fn containers(&self) -> Vec<(String, String)> {
        let out = run(
            Command::new("docker")
                .args(["ps", "-a", "--no-trunc", "--filter"])
                .arg(self.label())
                .args(["--format", "{{.ID}} {{.Label \"com.docker.compose.service\"}}"]),
            "docker ps",
        );
        out.lines()
            .filter_map(|l| l.split_once(' ').map(|(id, svc)| (id.to_string(), svc.trim().to_string())))
            .collect()
    }

    fn label(&self) -> String {
        format!("label=com.docker.compose.project={}", self.name)
    }

    fn id_of(&self, service: &str) -> Option<String> {
        self.containers().into_iter().find(|(_, s)| s == service).map(|(id, _)| id)
    }

    /// A container's status, exit code and restart count (`docker inspect`).
    fn state(id: &str) -> (String, i64, u64) {
        let out = run(
            Command::new("docker").args([
                "inspect",
                "--format",
                "{{.State.Status}} {{.State.ExitCode}} {{.RestartCount}}",
                id,
            ]),
            "docker inspect",
        );
        let f: Vec<&str> = out.split_whitespace().collect();
        (f[0].to_string(), f[1].parse().unwrap_or(-1), f[2].parse().unwrap_or(u64::MAX))
    }

    fn logs(id: &str) -> String {
        let out = Command::new("docker").args(["logs", id]).output().expect("docker logs");
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
    }

    /// Every service's logs, for a failure message.
    fn all_logs(&self) -> String {
        let mut s = String::new();
        for (id, svc) in self.containers() {
            let log = Self::logs(&id);
            let tail: Vec<&str> = log.lines().rev().take(40).collect();
            s += &format!("---- {svc} {:?}\n", Self::state(&id));
            for l in tail.into_iter().rev() {
                s += l;
                s.push('\n');
            }
        }
        s
    }

    fn down(&mut self) -> String {
        self.down = true;
        run(self.compose().args(["down", "-v", "--remove-orphans"]), "compose down -v")
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        if !self.down {
            let _ = self.compose().args(["down", "-v", "--remove-orphans"]).output();
        }
        let _ = Command::new("docker").args(["rmi", "-f", &self.image]).output();
    }
}

/// The value of `key=N` in the last line of `log` that contains `marker`.
fn field(log: &str, marker: &str, key: &str) -> Option<u64> {
    let line = log.lines().rev().find(|l| l.contains(marker))?;
    let rest = &line[line.find(&format!("{key}="))? + key.len() + 1..];
    rest.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
}

/// The compose smoke config with this test's budget, a short lease (heartbeats every second: a
/// restarted remote actor learns the relay's address from one), and a learner that keeps up
/// with its actors: in the test's debug build its PPO update is the slowest part (about 4 s per
/// 1,024 samples at 2 epochs, against 2.2 s for the three actors to make them), so chunks queue
/// and, at `max_policy_lag = 1`, go stale in whole runs (measured: 93 of 179 chunks stale, and
/// every relayed one, in a 100k-step run). One epoch and a lag of 4 keep both groups' chunks.
fn write_config(dir: &Path, env_steps: u64) {
    let smoke = std::fs::read_to_string(repo().join("deploy/configs/compose_smoke.toml")).expect("compose_smoke.toml");
    for part in ["env_steps = 200000\n", "[coordinator]\n", "[learner]\n"] {
        assert!(smoke.contains(part), "compose_smoke.toml changed shape: no {part:?}");
    }
    let cfg = smoke
        .replace("env_steps = 200000\n", &format!("env_steps = {env_steps}\n"))
        .replace("[coordinator]\n", "[coordinator]\nlease_ms = 3000\n")
        .replace("[learner]\n", "[learner]\nepochs = 1\nmax_policy_lag = 4\n");
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("compose_test.toml"), cfg).unwrap();
}

#[test]
fn compose_runs_both_actor_groups_survives_a_killed_remote_actor_and_leaves_nothing() {
    if !Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output()
        .is_ok_and(|o| o.status.success())
    {
        eprintln!("SKIP: no Docker engine answers `docker info`; the compose test needs one");
        return;
    }
    let Some(program) = compose_program() else {
        eprintln!("SKIP: neither `docker compose` nor `docker-compose` is installed");
        return;
    };
    let bins = bin_dir();
    let pid = std::process::id();
    let image = format!("tpsp-test:{pid}");
    run(
        Command::new("bash").arg(repo().join("deploy/build-images.sh")).args(["--tag", &image, "--bin-dir"]).arg(&bins),
        "deploy/build-images.sh",
    );
    let dir = temp_dir("compose");
    let (configs, runs) = (dir.join("configs"), dir.join("runs"));
    std::fs::create_dir_all(&runs).unwrap();
    write_config(&configs, 100_000);
    let mut p = Project {
        program,
        name: format!("tpsptest{pid}"),
        env: vec![
            ("TPSP_IMAGE".into(), image.clone()),
            ("TPSP_CONFIGS".into(), configs.display().to_string()),
            ("TPSP_CONFIG".into(), "compose_test.toml".into()),
            ("TPSP_RUNS".into(), runs.display().to_string()),
            ("TPSP_RUN".into(), "run".into()),
            ("TPSP_PORT".into(), free_port().to_string()),
            // Token mode, as a shared host would run it: every worker reads it from compose.
            ("TPSP_TOKEN".into(), format!("compose-test-{pid}")),
        ],
        image,
        down: false,
    };
    let started = Instant::now();
    run(p.compose().args(["up", "-d"]), "compose up -d");

    // Mid-run: once the learner has taken chunks from the relay, kill the remote actor.
    let deadline = Instant::now() + Duration::from_secs(900);
    let (remote, relay_at_kill) = loop {
        assert!(Instant::now() < deadline, "no chunk came over the relay in 900 s:\n{}", p.all_logs());
        if let (Some(learner), Some(remote)) = (p.id_of("learner"), p.id_of("actor-remote")) {
            let relay = field(&Project::logs(&learner), "batch done", "chunks_relay");
            if relay.is_some_and(|n| n > 0) && Project::state(&remote).0 == "running" {
                break (remote, relay.unwrap());
            }
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    run(Command::new("docker").args(["kill", "--signal", "SIGHUP", &remote]), "docker kill actor-remote");
    eprintln!("killed actor-remote at {:.1?}, after {relay_at_kill} relay chunks", started.elapsed());

    // Restarted by compose, it takes the relay again; from then on, the learner's relay count
    // can only grow through it (chunks of the killed process are long taken by then).
    let learner_id = p.id_of("learner").unwrap();
    let relay_after_restart = loop {
        assert!(Instant::now() < deadline, "the killed actor-remote did not come back:\n{}", p.all_logs());
        let (_, _, restarts) = Project::state(&remote);
        if restarts >= 1 && Project::logs(&remote).matches(RELAY_LINE).count() >= 2 {
            std::thread::sleep(Duration::from_secs(2));
            break field(&Project::logs(&learner_id), "batch done", "chunks_relay").unwrap_or(0);
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    eprintln!("actor-remote rejoined at {:.1?}; {relay_after_restart} relay chunks so far", started.elapsed());

    // The run ends by itself: every container exits, none is left restarting.
    loop {
        assert!(Instant::now() < deadline, "the run did not end by itself in 900 s:\n{}", p.all_logs());
        let cs = p.containers();
        if cs.len() == 6 && cs.iter().all(|(id, _)| Project::state(id).0 == "exited") {
            break;
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    eprintln!("the run ended by itself after {:.1?}", started.elapsed());
    let logs = p.all_logs();
    for (id, svc) in p.containers() {
        let (_, code, restarts) = Project::state(&id);
        assert_eq!(code, 0, "{svc} exited {code}:\n{logs}");
        if svc == "actor-remote" {
            assert!(restarts >= 1, "the killed actor-remote was not restarted:\n{logs}");
            let log = Project::logs(&id);
            assert!(
                log.matches(RELAY_LINE).count() >= 2,
                "actor-remote did not take the relay again after its restart:\n{log}"
            );
        } else {
            assert_eq!(restarts, 0, "{svc} restarted {restarts} times:\n{logs}");
        }
    }
    let learner = Project::logs(&learner_id);
    let (shm, relay) = (field(&learner, "stopping", "chunks_shm"), field(&learner, "stopping", "chunks_relay"));
    eprintln!(
        "learner chunks: shared memory {shm:?}, relay {relay:?} ({relay_at_kill} before the kill, \
         {relay_after_restart} when the restarted actor had rejoined)"
    );
    assert!(shm.is_some_and(|n| n > 0), "no chunk over shared memory ({shm:?}):\n{learner}");
    assert!(
        relay.is_some_and(|n| n > relay_after_restart),
        "no relay chunk from the restarted actor ({relay:?}, {relay_after_restart} when it rejoined):\n{learner}"
    );
    assert_eq!(field(&learner, "stopping", "dropped_bad"), Some(0), "{learner}");
    let coord = Project::logs(&p.id_of("coordinator").unwrap());
    assert!(coord.contains("coordinator: finished"), "the coordinator did not finish the run:\n{coord}");
    assert!(runs.join("run/metrics.csv").is_file(), "no metrics.csv in the run directory");

    // `down -v` leaves nothing of the project.
    p.down();
    let label = p.label();
    for what in [&["ps", "-a", "-q"][..], &["network", "ls", "-q"][..], &["volume", "ls", "-q"][..]] {
        let left = run(Command::new("docker").args(what).args(["--filter", &label]), "docker ls");
        assert!(left.trim().is_empty(), "`down -v` left {what:?}: {left}");
    }
    drop(p);
    // The run directory's files belong to the containers' user (root); where the test is not
    // root they may stay behind in the temporary directory.
    let _ = std::fs::remove_dir_all(&dir);
}
