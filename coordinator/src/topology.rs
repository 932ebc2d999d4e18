//! A deployment topology (`deploy/topologies/*.toml`, ARCHITECTURE §11): which workers a run
//! expects, on which node, and over which transport each node's actors send their chunks.
//!
//! `coordinator up --serve-only --topology FILE` reads it, checks it against the run config,
//! and holds the run (its `SampleScenes` answer UNAVAILABLE, "the run has not started") until
//! the quorum has joined: the learner, the perturber where the run has one, and
//! `quorum.actors` of the actors (default: all). Past `quorum.timeout_s` it starts with whoever
//! joined, naming who is missing, as long as the learner, the perturber and one actor are there.
//! The orchestrator (Kubernetes, compose, Slurm) places and restarts the workers; this file only
//! says what to wait for.

use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tpsp_proto::config::RunConfig;
use tpsp_proto::v1;

/// How long the coordinator waits for a full quorum when the file does not say.
pub const DEFAULT_QUORUM_TIMEOUT_S: f64 = 300.0;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    name: String,
    preset: Option<String>,
    nodes: u32,
    gpus_per_node: Option<u32>,
    /// Documentation for the orchestrator (where the coordinator listens); not checked here.
    coordinator: Option<toml::Table>,
    perturber: Option<RoleSection>,
    learner: RoleSection,
    actor: ActorSection,
    transport: Option<BTreeMap<String, String>>,
    /// Documentation for the orchestrator (the pod's shared memory); not checked here.
    shm: Option<toml::Table>,
    /// Documentation for the orchestrator (the shared run directory); not checked here.
    run_dir: Option<toml::Table>,
    quorum: Option<QuorumSection>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RoleSection {
    count: u32,
    node: Option<u32>,
    addr: Option<String>,
    advertise: Option<String>,
    gpus: Option<u32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActorSection {
    count: u32,
    per_node: Option<Vec<u32>>,
    ids: Option<Vec<Vec<u32>>>,
    gpus_each: Option<u32>,
    device: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct QuorumSection {
    actors: Option<u32>,
    timeout_s: Option<f64>,
}

/// One worker the topology expects.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    pub role: v1::Role,
    /// The name it joins under (`learner-0`, `perturber-0`, `actor-<id>`).
    pub name: String,
    pub node: u32,
    /// The transport its node's chunks take (`shm` or `grpc`), where the file says.
    pub transport: Option<&'static str>,
}

/// A checked topology.
#[derive(Clone, Debug)]
pub struct Topology {
    pub name: String,
    pub path: PathBuf,
    pub nodes: u32,
    pub preset: Option<String>,
    /// Every worker the file places, in order: learner, perturber, actors by id.
    pub workers: Vec<Expected>,
    /// Actors that must have joined for the quorum (the rest may join later).
    pub min_actors: usize,
    /// How long to wait for the quorum before starting short.
    pub timeout: Duration,
}

/// A member of the run as the quorum sees it: role, name, transport (if it said).
pub type Present<'a> = (v1::Role, &'a str, Option<&'a str>);

/// Who has joined, against the topology.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Roll {
    /// Expected workers that are members now.
    pub joined: Vec<String>,
    /// Expected workers that are not.
    pub missing: Vec<String>,
    /// Members the topology does not place (admitted; named so the operator sees them).
    pub unexpected: Vec<String>,
    /// Members whose transport is not their node's: (name, expected, said).
    pub wrong_transport: Vec<(String, &'static str, String)>,
    /// Actors among `joined`.
    pub actors_joined: usize,
    /// Are the learner and (where expected) the perturber among `joined`?
    pub essentials_joined: bool,
}

fn transport_of(value: &str, key: &str) -> anyhow::Result<&'static str> {
    match value {
        "iceoryx2" | "shm" => Ok("shm"),
        "trajectory_relay" | "grpc" => Ok("grpc"),
        v => anyhow::bail!("transport.{key}: {v:?} is not a transport (iceoryx2 | trajectory_relay, or shm | grpc)"),
    }
}

impl Topology {
    /// Read and check `path`; every error names the file and the key.
    pub fn load(path: &Path) -> anyhow::Result<Topology> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading the topology {}: {e}", path.display()))?;
        Topology::parse(&text, path).map_err(|e| anyhow::anyhow!("topology {}: {e:#}", path.display()))
    }

    /// Check the text of a topology file (`path` only names it).
    pub fn parse(text: &str, path: &Path) -> anyhow::Result<Topology> {
        let f: File = toml::from_str(text)?;
        let _ = (&f.coordinator, &f.shm, &f.run_dir, f.gpus_per_node);
        anyhow::ensure!(f.nodes >= 1, "nodes: must be at least 1, got 0");
        anyhow::ensure!(f.nodes <= 1024, "nodes: at most 1024, got {}", f.nodes);
        let node_ok = |key: &str, n: Option<u32>| -> anyhow::Result<u32> {
            let n = n.unwrap_or(0);
            anyhow::ensure!(n < f.nodes, "{key}.node: {n} is not a node of this topology (nodes = {})", f.nodes);
            Ok(n)
        };
        let mut transports: BTreeMap<u32, &'static str> = BTreeMap::new();
        for (k, v) in f.transport.iter().flatten() {
            let n: u32 = k
                .strip_prefix("node_")
                .and_then(|n| n.parse().ok())
                .ok_or_else(|| anyhow::anyhow!("transport.{k}: keys are node_<N>"))?;
            anyhow::ensure!(
                n < f.nodes,
                "transport.{k}: node {n} is not a node of this topology (nodes = {})",
                f.nodes
            );
            transports.insert(n, transport_of(v, k)?);
        }
        anyhow::ensure!(
            f.learner.count == 1,
            "learner.count: a run has one learner (data-parallel learners are not built), got {}",
            f.learner.count
        );
        let _ = (&f.learner.addr, &f.learner.advertise, f.learner.gpus);
        let learner_node = node_ok("learner", f.learner.node)?;
        let mut workers =
            vec![Expected { role: v1::Role::Learner, name: "learner-0".into(), node: learner_node, transport: None }];
        if let Some(p) = &f.perturber {
            anyhow::ensure!(p.count <= 1, "perturber.count: a run has at most one perturber, got {}", p.count);
            let _ = (&p.addr, &p.advertise, p.gpus);
            if p.count == 1 {
                let node = node_ok("perturber", p.node)?;
                workers.push(Expected { role: v1::Role::Perturber, name: "perturber-0".into(), node, transport: None });
            }
        }
        let a = &f.actor;
        let _ = (a.gpus_each, &a.device);
        anyhow::ensure!(a.count >= 1, "actor.count: at least 1, got 0");
        anyhow::ensure!(a.count <= 4096, "actor.count: at most 4096, got {}", a.count);
        let per_node = match &a.per_node {
            Some(p) => {
                anyhow::ensure!(
                    p.len() == f.nodes as usize,
                    "actor.per_node: {} entries for {} nodes",
                    p.len(),
                    f.nodes
                );
                let sum: u32 = p.iter().sum();
                anyhow::ensure!(sum == a.count, "actor.per_node: sums to {sum}, actor.count is {}", a.count);
                p.clone()
            }
            None if f.nodes == 1 => vec![a.count],
            None => anyhow::bail!("actor.per_node: say how many actors each of the {} nodes runs", f.nodes),
        };
        let ids: Vec<Vec<u32>> = match &a.ids {
            Some(ids) => {
                anyhow::ensure!(ids.len() == f.nodes as usize, "actor.ids: {} lists for {} nodes", ids.len(), f.nodes);
                for (n, (l, want)) in ids.iter().zip(&per_node).enumerate() {
                    anyhow::ensure!(
                        l.len() == *want as usize,
                        "actor.ids[{n}]: {} ids, actor.per_node[{n}] is {want}",
                        l.len()
                    );
                }
                ids.clone()
            }
            None => {
                let mut next = 0u32;
                per_node
                    .iter()
                    .map(|&k| {
                        let l = (next..next + k).collect();
                        next += k;
                        l
                    })
                    .collect()
            }
        };
        let mut seen = BTreeSet::new();
        for (n, l) in ids.iter().enumerate() {
            for &id in l {
                anyhow::ensure!(id < a.count, "actor.ids[{n}]: id {id} is not below actor.count = {}", a.count);
                anyhow::ensure!(seen.insert(id), "actor.ids[{n}]: id {id} is placed twice");
                workers.push(Expected {
                    role: v1::Role::Actor,
                    name: format!("actor-{id}"),
                    node: n as u32,
                    transport: transports.get(&(n as u32)).copied(),
                });
            }
        }
        let q = f.quorum.as_ref();
        let min_actors = q.and_then(|q| q.actors).unwrap_or(a.count);
        anyhow::ensure!(
            (1..=a.count).contains(&min_actors),
            "quorum.actors: must be in 1..={} (actor.count), got {min_actors}",
            a.count
        );
        let timeout_s = q.and_then(|q| q.timeout_s).unwrap_or(DEFAULT_QUORUM_TIMEOUT_S);
        anyhow::ensure!(
            timeout_s.is_finite() && (0.0..=86_400.0).contains(&timeout_s),
            "quorum.timeout_s: must be in 0..=86400 seconds, got {timeout_s}"
        );
        Ok(Topology {
            name: f.name,
            path: path.to_path_buf(),
            nodes: f.nodes,
            preset: f.preset,
            workers,
            min_actors: min_actors as usize,
            timeout: Duration::from_secs_f64(timeout_s),
        })
    }

    /// The quorum timeout from the command line instead of the file's.
    pub fn with_timeout(mut self, timeout: Option<Duration>) -> Topology {
        if let Some(t) = timeout {
            self.timeout = t;
        }
        self
    }

    /// Check the topology against the run it is to serve. Errors: the counts disagree with the
    /// run config, or a node's actors use the relay the learner does not serve. A perturber the
    /// run does not have is dropped from the expected workers (returned as a note).
    pub fn check_run(&mut self, cfg: &RunConfig) -> anyhow::Result<Vec<String>> {
        let mut notes = Vec::new();
        let actors = self.count(v1::Role::Actor);
        anyhow::ensure!(
            actors == cfg.actor.num_actors as usize,
            "topology {} places {actors} actors; the run config has actor.num_actors = {} (use a matching \
             preset, or --set actor.num_actors={actors})",
            self.name,
            cfg.actor.num_actors
        );
        let has_perturber = self.count(v1::Role::Perturber) == 1;
        if cfg.perturber.enabled && !has_perturber {
            anyhow::bail!(
                "topology {} places no perturber; the run has perturber.enabled = true (a vanilla run sets it false)",
                self.name
            );
        }
        if !cfg.perturber.enabled && has_perturber {
            self.workers.retain(|w| w.role != v1::Role::Perturber);
            notes.push(format!(
                "topology {} places a perturber; this run has none (perturber.enabled = false), so none is waited for",
                self.name
            ));
        }
        if self.workers.iter().any(|w| w.transport == Some("grpc")) && cfg.learner.relay_addr.is_empty() {
            let nodes: BTreeSet<u32> =
                self.workers.iter().filter(|w| w.transport == Some("grpc")).map(|w| w.node).collect();
            anyhow::bail!(
                "topology {}: the actors of node(s) {nodes:?} send over the trajectory relay, and the run config's \
                 learner.relay_addr is empty (the learner would serve no relay; set e.g. --set learner.relay_addr=0.0.0.0:50063)",
                self.name
            );
        }
        Ok(notes)
    }

    /// How many workers of `role` the topology expects.
    pub fn count(&self, role: v1::Role) -> usize {
        self.workers.iter().filter(|w| w.role == role).count()
    }

    /// Who of the expected workers is present among `members`.
    pub fn roll<'a>(&self, members: impl IntoIterator<Item = Present<'a>>) -> Roll {
        let present: BTreeMap<(i32, &str), Option<&str>> =
            members.into_iter().map(|(r, n, t)| ((r as i32, n), t)).collect();
        let mut roll = Roll::default();
        let mut essentials = true;
        for w in &self.workers {
            match present.get(&(w.role as i32, w.name.as_str())) {
                Some(said) => {
                    roll.joined.push(w.name.clone());
                    if w.role == v1::Role::Actor {
                        roll.actors_joined += 1;
                    }
                    if let (Some(want), Some(said)) = (w.transport, said)
                        && want != *said
                    {
                        roll.wrong_transport.push((w.name.clone(), want, said.to_string()));
                    }
                }
                None => {
                    roll.missing.push(w.name.clone());
                    if w.role != v1::Role::Actor {
                        essentials = false;
                    }
                }
            }
        }
        roll.essentials_joined = essentials;
        let expected: BTreeSet<(i32, &str)> = self.workers.iter().map(|w| (w.role as i32, w.name.as_str())).collect();
        roll.unexpected = present.keys().filter(|k| !expected.contains(*k)).map(|(_, n)| n.to_string()).collect();
        roll
    }

    /// Who of the expected workers is among the live members of `core`.
    pub fn roll_of(&self, core: &crate::state::Core) -> Roll {
        self.roll(core.members.values().map(|m| (m.role, m.name.as_str(), m.transport.as_deref())))
    }

    /// Has the quorum joined: the learner, the perturber (where expected), `min_actors` actors?
    pub fn quorum_met(&self, roll: &Roll) -> bool {
        roll.essentials_joined && roll.actors_joined >= self.min_actors
    }

    /// May the run start short of its quorum once the timeout has passed: the learner, the
    /// perturber (where expected) and at least one actor?
    pub fn can_start_short(&self, roll: &Roll) -> bool {
        roll.essentials_joined && roll.actors_joined >= 1
    }
}

/// Waiting for a topology's quorum: what to do at each look at the members.
#[derive(Debug)]
pub struct QuorumWait {
    pub topology: Topology,
    since: std::time::Instant,
    said: Option<std::time::Instant>,
    say_every: Duration,
}

/// What [`QuorumWait::step`] decided.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Step {
    /// Keep the run held; `reason` is what callers of `SampleScenes` hear, `say` a progress
    /// line for the operator (at most one every `say_every`).
    Hold { reason: String, say: Option<String> },
    /// Start the run now; `say` says why (the quorum, or the timeout and who is missing).
    Start { say: String },
}

impl QuorumWait {
    pub fn new(topology: Topology, now: std::time::Instant, say_every: Duration) -> QuorumWait {
        QuorumWait { topology, since: now, said: None, say_every }
    }

    /// Look at `roll` (the members now) at time `now`.
    pub fn step(&mut self, roll: &Roll, now: std::time::Instant) -> Step {
        let t = &self.topology;
        let waited = now.saturating_duration_since(self.since).as_secs_f64();
        let (j, n) = (roll.joined.len(), t.workers.len());
        let missing =
            if roll.missing.is_empty() { String::new() } else { format!("; missing {}", list(&roll.missing, 8)) };
        if t.quorum_met(roll) {
            return Step::Start {
                say: format!(
                    "the quorum of topology {} joined after {waited:.0} s ({j} of {n} workers{missing}); the run starts",
                    t.name
                ),
            };
        }
        let timed_out = waited >= t.timeout.as_secs_f64();
        if timed_out && t.can_start_short(roll) {
            return Step::Start {
                say: format!(
                    "topology {}: no full quorum after the {:.0} s timeout; starting with {j} of {n} workers \
                     ({} of the {} actors the quorum asks for){missing}",
                    t.name,
                    t.timeout.as_secs_f64(),
                    roll.actors_joined,
                    t.min_actors
                ),
            };
        }
        let reason = format!(
            "waiting for the quorum of topology {} ({j} of {n} workers joined, {} of {} actors needed{missing})",
            t.name, roll.actors_joined, t.min_actors
        );
        let due = self.said.is_none_or(|at| now.saturating_duration_since(at) >= self.say_every);
        let say = due.then(|| {
            self.said = Some(now);
            if timed_out {
                format!(
                    "{reason}: past the {:.0} s timeout, it starts once the learner{} and one actor have joined",
                    t.timeout.as_secs_f64(),
                    if t.count(v1::Role::Perturber) > 0 { ", the perturber" } else { "" }
                )
            } else {
                format!("{reason}; {:.0} s of {:.0} s", waited, t.timeout.as_secs_f64())
            }
        });
        Step::Hold { reason, say }
    }
}

/// `a, b, c` — or, past `max`, the first `max` and how many more.
pub fn list(names: &[String], max: usize) -> String {
    if names.len() <= max {
        names.join(", ")
    } else {
        format!("{} and {} more", names[..max].join(", "), names.len() - max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO_NODES: &str = r#"
name = "t"
preset = "cluster_16gpu"
nodes = 2
[learner]
count = 1
[perturber]
count = 1
[actor]
count = 4
per_node = [2, 2]
ids = [[0, 2], [1, 3]]
[transport]
node_0 = "iceoryx2"
node_1 = "trajectory_relay"
[quorum]
actors = 3
timeout_s = 12
"#;

    fn parse(text: &str) -> anyhow::Result<Topology> {
        Topology::parse(text, Path::new("t.toml"))
    }

    fn err(text: &str) -> String {
        format!("{:#}", parse(text).unwrap_err())
    }

    #[test]
    fn the_committed_topologies_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/topologies");
        let single = Topology::load(&dir.join("single_host.toml")).unwrap();
        let names: Vec<&str> = single.workers.iter().map(|w| w.name.as_str()).collect();
        assert_eq!(names, ["learner-0", "perturber-0", "actor-0", "actor-1"]);
        assert_eq!(single.min_actors, 2);
        let cluster = Topology::load(&dir.join("cluster_16gpu.toml")).unwrap();
        assert_eq!(cluster.count(v1::Role::Actor), 16);
        let relay: Vec<&str> =
            cluster.workers.iter().filter(|w| w.transport == Some("grpc")).map(|w| w.name.as_str()).collect();
        assert_eq!(relay, (8..16).map(|i| format!("actor-{i}")).collect::<Vec<_>>());
    }

    #[test]
    fn the_cluster_topology_fits_the_cluster_run_config() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/topologies");
        let mut t = Topology::load(&dir.join("cluster_16gpu.toml")).unwrap();
        let cfg = RunConfig::from_layers(
            &["preset = \"cluster_16gpu\""],
            &["learner.relay_addr=0.0.0.0:50063".into(), "perturber.enabled=true".into()],
        )
        .unwrap();
        assert_eq!(t.check_run(&cfg).unwrap(), Vec::<String>::new());
        assert_eq!((t.min_actors, t.timeout), (16, Duration::from_secs(600)));
        let mut single = Topology::load(&dir.join("single_host.toml")).unwrap();
        let e = format!("{:#}", single.check_run(&cfg).unwrap_err());
        assert!(e.contains("places 2 actors; the run config has actor.num_actors = 16"), "{e}");
    }

    #[test]
    fn actors_are_placed_by_id_with_their_nodes_transport() {
        let t = parse(TWO_NODES).unwrap();
        let actors: Vec<(&str, u32, Option<&str>)> = t
            .workers
            .iter()
            .filter(|w| w.role == v1::Role::Actor)
            .map(|w| (w.name.as_str(), w.node, w.transport))
            .collect();
        assert_eq!(
            actors,
            [
                ("actor-0", 0, Some("shm")),
                ("actor-2", 0, Some("shm")),
                ("actor-1", 1, Some("grpc")),
                ("actor-3", 1, Some("grpc"))
            ]
        );
        assert_eq!((t.min_actors, t.timeout), (3, Duration::from_secs(12)));
    }

    #[test]
    fn a_bad_topology_is_refused_naming_its_key() {
        let cases = [
            (TWO_NODES.replace("per_node = [2, 2]", "per_node = [2, 1]"), "actor.per_node: sums to 3"),
            (TWO_NODES.replace("ids = [[0, 2], [1, 3]]", "ids = [[0, 2], [1, 2]]"), "id 2 is placed twice"),
            (TWO_NODES.replace("ids = [[0, 2], [1, 3]]", "ids = [[0, 2], [1, 9]]"), "id 9 is not below"),
            (TWO_NODES.replace("node_1 = \"trajectory_relay\"", "node_1 = \"carrier_pigeon\""), "transport.node_1"),
            (TWO_NODES.replace("node_1 =", "node_7 ="), "transport.node_7: node 7"),
            (TWO_NODES.replace("actors = 3", "actors = 5"), "quorum.actors: must be in 1..=4"),
            (TWO_NODES.replace("timeout_s = 12", "timeout_s = -1"), "quorum.timeout_s"),
            (TWO_NODES.replace("[learner]\ncount = 1", "[learner]\ncount = 2"), "learner.count"),
            (TWO_NODES.replace("[perturber]\ncount = 1", "[perturber]\ncount = 1\nnode = 2"), "perturber.node: 2"),
            (TWO_NODES.replace("nodes = 2", "nodes = 2\nnodez = 3"), "unknown field `nodez`"),
            (TWO_NODES.replace("per_node = [2, 2]\n", ""), "actor.per_node: say how many"),
        ];
        for (text, want) in cases {
            let e = err(&text);
            assert!(e.contains(want), "wanted {want:?} in {e:?}");
        }
    }

    #[test]
    fn the_quorum_counts_the_essentials_and_enough_actors() {
        let t = parse(TWO_NODES).unwrap();
        use v1::Role::{Actor, Learner, Perturber};
        let roll = t.roll([
            (Learner, "learner-0", Some("shm+grpc")),
            (Actor, "actor-0", Some("shm")),
            (Actor, "actor-1", None),
        ]);
        assert_eq!(roll.missing, ["perturber-0", "actor-2", "actor-3"]);
        assert!(!roll.essentials_joined && !t.quorum_met(&roll) && !t.can_start_short(&roll));
        let roll = t.roll([
            (Learner, "learner-0", None),
            (Perturber, "perturber-0", None),
            (Actor, "actor-0", Some("shm")),
            (Actor, "actor-1", Some("shm")),
            (Actor, "actor-99", Some("grpc")),
        ]);
        assert_eq!(roll.actors_joined, 2);
        assert!(!t.quorum_met(&roll), "3 actors make the quorum");
        assert!(t.can_start_short(&roll));
        assert_eq!(roll.unexpected, ["actor-99"]);
        assert_eq!(roll.wrong_transport, [("actor-1".to_string(), "grpc", "shm".to_string())]);
        let roll = t.roll([
            (Learner, "learner-0", None),
            (Perturber, "perturber-0", None),
            (Actor, "actor-0", None),
            (Actor, "actor-1", None),
            (Actor, "actor-3", None),
        ]);
        assert!(t.quorum_met(&roll));
        assert_eq!(roll.missing, ["actor-2"]);
        // A learner that joined as an actor is not the learner.
        let roll = t.roll([(Actor, "learner-0", None), (Perturber, "perturber-0", None), (Actor, "actor-0", None)]);
        assert!(!roll.essentials_joined);
    }

    #[test]
    fn the_run_config_must_agree_with_the_topology() {
        let mut cfg =
            RunConfig::from_layers(&[], &["actor.num_actors=4".into(), "perturber.enabled=true".into()]).unwrap();
        let mut t = parse(TWO_NODES).unwrap();
        let e = format!("{:#}", t.check_run(&cfg).unwrap_err());
        assert!(e.contains("learner.relay_addr is empty"), "{e}");
        cfg.learner.relay_addr = "0.0.0.0:0".into();
        t.check_run(&cfg).unwrap();
        cfg.actor.num_actors = 2;
        let e = format!("{:#}", t.check_run(&cfg).unwrap_err());
        assert!(e.contains("places 4 actors; the run config has actor.num_actors = 2"), "{e}");
        cfg.actor.num_actors = 4;
        cfg.perturber.enabled = false;
        let notes = t.check_run(&cfg).unwrap();
        assert!(notes[0].contains("none is waited for"), "{notes:?}");
        assert_eq!(t.count(v1::Role::Perturber), 0);
        let mut no_perturber = parse(&TWO_NODES.replace("[perturber]\ncount = 1", "[perturber]\ncount = 0")).unwrap();
        cfg.perturber.enabled = true;
        let e = format!("{:#}", no_perturber.check_run(&cfg).unwrap_err());
        assert!(e.contains("places no perturber"), "{e}");
    }

    #[test]
    fn the_wait_starts_on_the_quorum_or_short_after_the_timeout() {
        use std::time::Instant;
        use v1::Role::{Actor, Learner, Perturber};
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut w = QuorumWait::new(parse(TWO_NODES).unwrap(), t0, Duration::from_secs(10));
        let essentials_and_one = t_roll(&w, &[(Learner, "learner-0"), (Perturber, "perturber-0"), (Actor, "actor-1")]);
        match w.step(&essentials_and_one, at(0)) {
            Step::Hold { reason, say } => {
                assert!(
                    reason.contains("3 of 6 workers joined, 1 of 3 actors needed; missing actor-0, actor-2, actor-3"),
                    "{reason}"
                );
                assert!(say.unwrap().ends_with("0 s of 12 s"));
            }
            s => panic!("{s:?}"),
        }
        assert!(matches!(w.step(&essentials_and_one, at(5)), Step::Hold { say: None, .. }), "said once per 10 s");
        assert!(matches!(w.step(&essentials_and_one, at(10)), Step::Hold { say: Some(_), .. }));
        match w.step(&essentials_and_one, at(12)) {
            Step::Start { say } => {
                assert!(say.contains("timeout; starting with 3 of 6 workers (1 of the 3 actors"), "{say}")
            }
            s => panic!("{s:?}"),
        }
        let mut w = QuorumWait::new(parse(TWO_NODES).unwrap(), t0, Duration::from_secs(10));
        let no_learner = t_roll(&w, &[(Perturber, "perturber-0"), (Actor, "actor-0"), (Actor, "actor-1")]);
        match w.step(&no_learner, at(60)) {
            Step::Hold { say: Some(say), .. } => {
                assert!(say.contains("past the 12 s timeout, it starts once the learner, the perturber"), "{say}")
            }
            s => panic!("{s:?}"),
        }
        let quorum = t_roll(
            &w,
            &[
                (Learner, "learner-0"),
                (Perturber, "perturber-0"),
                (Actor, "actor-0"),
                (Actor, "actor-1"),
                (Actor, "actor-2"),
            ],
        );
        match w.step(&quorum, at(61)) {
            Step::Start { say } => {
                assert!(say.contains("joined after 61 s (5 of 6 workers; missing actor-3)"), "{say}")
            }
            s => panic!("{s:?}"),
        }
    }

    fn t_roll(w: &QuorumWait, members: &[(v1::Role, &str)]) -> Roll {
        w.topology.roll(members.iter().map(|(r, n)| (*r, *n, None)))
    }

    #[test]
    fn long_lists_are_cut() {
        let n: Vec<String> = (0..5).map(|i| format!("actor-{i}")).collect();
        assert_eq!(list(&n, 5), "actor-0, actor-1, actor-2, actor-3, actor-4");
        assert_eq!(list(&n, 2), "actor-0, actor-1 and 3 more");
    }
}
