//! The learner's checkpoints in `RUN_DIR/checkpoints`: the policy and the optimizer moments of
//! every published version, then `latest`. A learner killed at any point resumes from the last
//! version it published; versions that are not a multiple of `checkpoint_every` (nor the initial
//! v1, kept for the before/after evaluation) are transient, and only the newest of them stays.

use anyhow::Result;
use std::path::Path;
use tpsp_policy::optim::AdamW;
use tpsp_policy::{Policy, SnapshotMeta};

/// The version `latest` names, if any.
pub fn latest(dir: &Path) -> Option<u64> {
    std::fs::read_to_string(dir.join("latest")).ok()?.trim().parse().ok()
}

/// The policy file of checkpoint `v`.
pub fn policy_path(dir: &Path, v: u64) -> std::path::PathBuf {
    dir.join(format!("policy-v{v}.safetensors"))
}

/// The optimizer file of checkpoint `v`.
pub fn optim_path(dir: &Path, v: u64) -> std::path::PathBuf {
    dir.join(format!("optim-v{v}.safetensors"))
}

/// Write checkpoint `meta.policy_version`: the policy, the optimizer moments, then `latest`
/// (renamed into place, so it always names a complete checkpoint); then remove the transient
/// checkpoints other than this one.
pub fn save(dir: &Path, policy: &Policy, opt: &AdamW, meta: &SnapshotMeta, every: u64) -> Result<()> {
    let v = meta.policy_version;
    std::fs::write(policy_path(dir, v), policy.to_snapshot(meta)?)?;
    candle_core::safetensors::save(&opt.state_tensors()?, optim_path(dir, v))?;
    let tmp = dir.join("latest.tmp");
    std::fs::write(&tmp, v.to_string())?;
    std::fs::rename(&tmp, dir.join("latest"))?;
    if v.is_multiple_of(every.max(1)) {
        tracing::info!(version = v, "checkpoint written");
    }
    remove_transient(dir, v, every);
    Ok(())
}

/// The version of a checkpoint file name: `policy-v12.safetensors` → 12.
pub fn version_of(name: &str) -> Option<u64> {
    let rest = name.strip_prefix("policy-v").or_else(|| name.strip_prefix("optim-v"))?;
    rest.strip_suffix(".safetensors")?.parse().ok()
}

/// Remove the transient checkpoints other than `newest` (see [`save`]).
pub fn remove_transient(dir: &Path, newest: u64, every: u64) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(v) = name.to_str().and_then(version_of) else { continue };
        if v != newest && v != 1 && !v.is_multiple_of(every.max(1)) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_newest_transient_checkpoint_stays_beside_the_milestones() {
        let dir = std::env::temp_dir().join(format!("tpsp-learner-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for v in [1u64, 9, 10, 11, 12, 20, 21] {
            for kind in ["policy", "optim"] {
                std::fs::write(dir.join(format!("{kind}-v{v}.safetensors")), b"x").unwrap();
            }
        }
        std::fs::write(dir.join("latest"), "21").unwrap();
        remove_transient(&dir, 21, 10);
        let mut left: Vec<u64> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().to_str().and_then(version_of))
            .collect();
        left.sort();
        left.dedup();
        assert_eq!(left, vec![1, 10, 20, 21]);
        assert!(dir.join("optim-v21.safetensors").exists() && latest(&dir) == Some(21));
        assert_eq!(version_of("policy-final.safetensors"), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
