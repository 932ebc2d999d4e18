//! `coordinator up`'s supervisor: spawns the other roles as child processes by binary path,
//! restarts any that die (with exponential backoff), and gives up with a clear message when one
//! crashes more than `max_restarts` times within `restart_window`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What to run for one child.
#[derive(Clone, Debug)]
pub struct ChildSpec {
    /// "learner", "actor", "perturber".
    pub role: String,
    pub id: u32,
    pub program: PathBuf,
    pub args: Vec<String>,
    /// Extra environment variables.
    pub env: Vec<(String, String)>,
    pub log: PathBuf,
}

impl ChildSpec {
    pub fn name(&self) -> String {
        format!("{}-{}", self.role, self.id)
    }
}

#[derive(Debug)]
struct Supervised {
    spec: ChildSpec,
    child: Option<Child>,
    restarts: Vec<Instant>,
    next_start: Option<Instant>,
    total_restarts: u32,
}

/// A supervisor error.
#[derive(Debug, thiserror::Error)]
pub enum SuperviseError {
    #[error("cannot start {name} ({program}): {source}")]
    Spawn { name: String, program: String, source: std::io::Error },
    #[error("{name} crashed {count} times within {window_s} s (last exit: {status}); stopping the run. See {log}")]
    CrashLoop { name: String, count: usize, window_s: u64, status: String, log: String },
}

/// Restart policy.
#[derive(Clone, Copy, Debug)]
pub struct RestartPolicy {
    pub max_restarts: u32,
    pub window: Duration,
    pub base_backoff: Duration,
    pub max_backoff: Duration,
}

/// An event worth telling the user about.
#[derive(Clone, Debug, PartialEq)]
pub enum SuperviseEvent {
    Exited { name: String, status: String, restart_in: Duration },
    Restarted { name: String, pid: u32 },
}

/// Supervises a set of children.
#[derive(Debug)]
pub struct Supervisor {
    children: Vec<Supervised>,
    policy: RestartPolicy,
}

fn spawn(spec: &ChildSpec) -> Result<Child, SuperviseError> {
    let err = |source| SuperviseError::Spawn { name: spec.name(), program: spec.program.display().to_string(), source };
    let log = std::fs::OpenOptions::new().create(true).append(true).open(&spec.log).map_err(err)?;
    let log2 = log.try_clone().map_err(err)?;
    Command::new(&spec.program)
        .args(&spec.args)
        .envs(spec.env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .stdin(Stdio::null())
        .stdout(Stdio::from(log))
        .stderr(Stdio::from(log2))
        .spawn()
        .map_err(err)
}

/// The directory of the running executable: sibling role binaries live there.
pub fn sibling_binary(name: &str) -> PathBuf {
    let dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."));
    dir.join(name)
}

impl Supervisor {
    /// Start every child.
    pub fn start(specs: Vec<ChildSpec>, policy: RestartPolicy) -> Result<Supervisor, SuperviseError> {
        let mut children = Vec::new();
        for spec in specs {
            let child = spawn(&spec)?;
            children.push(Supervised {
                spec,
                child: Some(child),
                restarts: Vec::new(),
                next_start: None,
                total_restarts: 0,
            });
        }
        Ok(Supervisor { children, policy })
    }

    /// Process ids of the running children, by name.
    pub fn pids(&self) -> Vec<(String, u32)> {
        self.children.iter().filter_map(|c| c.child.as_ref().map(|ch| (c.spec.name(), ch.id()))).collect()
    }

    pub fn total_restarts(&self) -> u32 {
        self.children.iter().map(|c| c.total_restarts).sum()
    }

    /// Reap exited children and restart due ones. Call it periodically.
    pub fn poll(&mut self) -> Result<Vec<SuperviseEvent>, SuperviseError> {
        let mut events = Vec::new();
        let now = Instant::now();
        for c in &mut self.children {
            if let Some(ch) = c.child.as_mut()
                && let Ok(Some(status)) = ch.try_wait()
            {
                c.child = None;
                c.restarts.retain(|t| now.duration_since(*t) < self.policy.window);
                c.restarts.push(now);
                let status = status.to_string();
                if c.restarts.len() > self.policy.max_restarts as usize {
                    return Err(SuperviseError::CrashLoop {
                        name: c.spec.name(),
                        count: c.restarts.len(),
                        window_s: self.policy.window.as_secs(),
                        status,
                        log: c.spec.log.display().to_string(),
                    });
                }
                let shift = (c.restarts.len() as u32).saturating_sub(1).min(16);
                let backoff = (self.policy.base_backoff * (1u32 << shift)).min(self.policy.max_backoff);
                c.next_start = Some(now + backoff);
                events.push(SuperviseEvent::Exited { name: c.spec.name(), status, restart_in: backoff });
            }
            if c.child.is_none()
                && let Some(t) = c.next_start
                && now >= t
            {
                let child = spawn(&c.spec)?;
                events.push(SuperviseEvent::Restarted { name: c.spec.name(), pid: child.id() });
                c.child = Some(child);
                c.next_start = None;
                c.total_restarts += 1;
            }
        }
        Ok(events)
    }

    /// Ask every child to stop (SIGTERM), the last started first (actors before the learner they
    /// feed), wait up to `grace`, then kill what is left.
    pub fn shutdown(&mut self, grace: Duration) {
        for c in self.children.iter_mut().rev() {
            c.next_start = None;
            if let Some(ch) = &c.child {
                // No libc dependency: `kill -TERM` does the job on every Unix we target.
                let _ = Command::new("kill").arg("-TERM").arg(ch.id().to_string()).status();
            }
        }
        let deadline = Instant::now() + grace;
        loop {
            let mut alive = 0;
            for c in &mut self.children {
                if let Some(ch) = c.child.as_mut() {
                    match ch.try_wait() {
                        Ok(Some(_)) | Err(_) => c.child = None,
                        Ok(None) => alive += 1,
                    }
                }
            }
            if alive == 0 || Instant::now() >= deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        for c in &mut self.children {
            if let Some(mut ch) = c.child.take() {
                let _ = ch.kill();
                let _ = ch.wait();
            }
        }
    }

    /// Wait for every child to exit by itself, up to `timeout`; returns whether all did.
    pub fn wait_all(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            let mut alive = 0;
            for c in &mut self.children {
                c.next_start = None;
                if let Some(ch) = c.child.as_mut() {
                    match ch.try_wait() {
                        Ok(Some(_)) | Err(_) => c.child = None,
                        Ok(None) => alive += 1,
                    }
                }
            }
            if alive == 0 {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(id: u32, script: &str, log: &Path) -> ChildSpec {
        ChildSpec {
            role: "test".into(),
            id,
            program: "/bin/sh".into(),
            args: vec!["-c".into(), script.into()],
            env: Vec::new(),
            log: log.to_path_buf(),
        }
    }

    #[test]
    fn a_crashing_child_is_restarted_then_the_run_stops() {
        let log = std::env::temp_dir().join(format!("tpsp-sup-{}.log", std::process::id()));
        let policy = RestartPolicy {
            max_restarts: 2,
            window: Duration::from_secs(60),
            base_backoff: Duration::from_millis(10),
            max_backoff: Duration::from_millis(40),
        };
        let mut s = Supervisor::start(vec![spec(0, "exit 3", &log), spec(1, "sleep 30", &log)], policy).unwrap();
        let mut restarted = 0;
        let err = loop {
            match s.poll() {
                Ok(ev) => restarted += ev.iter().filter(|e| matches!(e, SuperviseEvent::Restarted { .. })).count(),
                Err(e) => break e,
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(restarted, 2);
        let msg = err.to_string();
        assert!(msg.contains("test-0 crashed 3 times") && msg.contains("exit status: 3"), "{msg}");
        s.shutdown(Duration::from_secs(2));
        assert!(s.pids().is_empty());
        let _ = std::fs::remove_file(&log);
    }

    #[test]
    fn children_get_their_environment() {
        let log = std::env::temp_dir().join(format!("tpsp-sup-env-{}.log", std::process::id()));
        let _ = std::fs::remove_file(&log);
        let mut sp = spec(0, "echo \"value=$TPSP_SUPERVISOR_TEST\"", &log);
        sp.env = vec![("TPSP_SUPERVISOR_TEST".into(), "set-by-spec".into())];
        let policy = RestartPolicy {
            max_restarts: 0,
            window: Duration::from_secs(60),
            base_backoff: Duration::from_millis(10),
            max_backoff: Duration::from_millis(10),
        };
        let mut s = Supervisor::start(vec![sp], policy).unwrap();
        assert!(s.wait_all(Duration::from_secs(5)), "the child exits");
        let text = std::fs::read_to_string(&log).unwrap();
        assert!(text.contains("value=set-by-spec"), "{text:?}");
        let _ = std::fs::remove_file(&log);
    }
}
