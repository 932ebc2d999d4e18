//! The Kubernetes manifests (`deploy/k8s/`) checked by tools no one here wrote, and against the
//! binaries and configs they run:
//! - every object validates, strictly (no unknown field), against the Kubernetes OpenAPI
//!   schemas of 1.27 (the oldest the manifests claim: gRPC probes) and of the newest release the
//!   pinned `kubernetes-validate` knows, and a copy with one field misspelt does not;
//! - every container's command is accepted by the role binary it names (its flags parse);
//! - the ConfigMap's run config carries configs/tpsp.toml's method settings, so a cluster run
//!   trains the method measured on one host.
//!
//! The validator lives in a venv under `target/` (PyPI's `kubernetes-validate`, with PyYAML);
//! the test skips, with a message, where python3, venv or PyPI is not available.

use std::path::PathBuf;
use std::process::Command;
use tpsp_tests::{bin_dir, python_venv, temp_dir};

const VALIDATOR: &str = "kubernetes-validate==1.37.0";

fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn manifests() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(repo().join("deploy/k8s"))
        .expect("deploy/k8s")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    v.sort();
    assert!(v.len() >= 7, "deploy/k8s holds {} manifests", v.len());
    v
}

fn validate(venv: &std::path::Path, version: &str, files: &[PathBuf]) -> std::process::Output {
    Command::new(venv.join("bin/kubernetes-validate"))
        .args(["--strict", "--quiet", "-k", version])
        .args(files)
        .output()
        .expect("kubernetes-validate runs")
}

/// The manifests' objects as JSON, read by PyYAML.
fn objects(venv: &std::path::Path) -> Vec<serde_json::Value> {
    let script = "import json, sys, yaml\n\
                  out = []\n\
                  for f in sys.argv[1:]:\n    \
                      out += [d for d in yaml.safe_load_all(open(f)) if d]\n\
                  print(json.dumps(out))";
    let out = Command::new(venv.join("bin/python")).arg("-c").arg(script).args(manifests()).output().unwrap();
    assert!(out.status.success(), "reading the manifests: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON from PyYAML")
}

#[test]
fn the_manifests_validate_run_our_binaries_and_carry_the_main_jobs_method() {
    let Some(venv) = python_venv("k8s", &[VALIDATOR]) else { return };
    let files = manifests();
    for version in ["1.27.0", "1.37.0"] {
        let out = validate(&venv, version, &files);
        // --quiet prints only warnings and failures: a kind without a schema is a warning
        // with exit 0, so the output must be empty too.
        assert!(
            out.status.success() && out.stdout.is_empty(),
            "the manifests do not validate against Kubernetes {version}:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The validator can fail, and is strict: one misspelt optional field in a copy is refused.
    let dir = temp_dir("k8s");
    let node0 = std::fs::read_to_string(repo().join("deploy/k8s/40-node0.yaml")).unwrap();
    assert!(node0.contains("imagePullPolicy:"));
    let bad = dir.join("40-node0.yaml");
    std::fs::write(&bad, node0.replacen("imagePullPolicy:", "imagePulPolicy:", 1)).unwrap();
    let out = validate(&venv, "1.37.0", std::slice::from_ref(&bad));
    assert!(!out.status.success(), "a misspelt field passed:\n{}", String::from_utf8_lossy(&out.stdout));

    let objs = objects(&venv);
    // Every container's command parses with its binary (flags known, values where they go).
    let bins = bin_dir();
    let mut commands = 0;
    let (mut cluster_toml, mut topology_toml) = (None, None);
    for o in &objs {
        if o["kind"] == "ConfigMap" {
            cluster_toml = o["data"]["cluster.toml"].as_str().map(str::to_string);
            topology_toml = o["data"]["topology.toml"].as_str().map(str::to_string);
        }
        let Some(containers) = o["spec"]["template"]["spec"]["containers"].as_array() else { continue };
        for c in containers {
            let cmd: Vec<String> = c["command"]
                .as_array()
                .unwrap_or_else(|| panic!("container {} has no command", c["name"]))
                .iter()
                .chain(c["args"].as_array().into_iter().flatten())
                .map(|a| a.as_str().expect("string arguments").to_string())
                .collect();
            assert_eq!(c["image"], "tpsp:local", "container {}", c["name"]);
            // `--help` after the manifest's own arguments: clap checks every flag before it.
            let out = Command::new(bins.join(&cmd[0])).args(&cmd[1..]).arg("--help").output().unwrap();
            assert!(
                out.status.success(),
                "{}: {:?} is refused by its binary:\n{}",
                c["name"],
                cmd,
                String::from_utf8_lossy(&out.stderr)
            );
            commands += 1;
        }
    }
    assert_eq!(commands, 19, "containers: the coordinator, the perturber, the learner and 16 actors");

    // The cluster's run config: the method of configs/tpsp.toml.
    let cluster: toml::Table =
        cluster_toml.expect("a ConfigMap with cluster.toml").parse().expect("cluster.toml is TOML");
    let main: toml::Table = std::fs::read_to_string(repo().join("configs/tpsp.toml")).unwrap().parse().unwrap();
    let mut ours = cluster["perturber"].as_table().unwrap().clone();
    ours.remove("addr");
    assert_eq!(&ours, main["perturber"].as_table().unwrap(), "[perturber] differs from configs/tpsp.toml");
    for section in ["buffer", "sim"] {
        assert_eq!(cluster.get(section), main.get(section), "[{section}] differs from configs/tpsp.toml");
    }
    // The method's learner keys (the cluster's [learner] adds its relay address).
    for (key, value) in main["learner"].as_table().expect("configs/tpsp.toml has a [learner]") {
        assert_eq!(cluster["learner"].get(key), Some(value), "learner.{key} differs from configs/tpsp.toml");
    }
    for key in ["scenes", "eval_scenes", "eval_episodes"] {
        assert_eq!(cluster["run"].get(key), main["run"].get(key), "run.{key} differs from configs/tpsp.toml");
    }
    // The topology the coordinator waits for (`up --serve-only --topology`) is the committed one.
    let topology: toml::Table =
        topology_toml.expect("a ConfigMap with topology.toml").parse().expect("topology.toml is TOML");
    let committed: toml::Table =
        std::fs::read_to_string(repo().join("deploy/topologies/cluster_16gpu.toml")).unwrap().parse().unwrap();
    assert_eq!(topology, committed, "the ConfigMap's topology.toml differs from deploy/topologies/cluster_16gpu.toml");
    // And it loads as the coordinator loads it (over the built-in defaults, every key checked).
    let text = toml::to_string(&cluster).unwrap();
    if let Err(e) = tpsp_proto::config::RunConfig::from_layers(&[&text], &[]) {
        panic!("cluster.toml does not load as a run config: {e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
