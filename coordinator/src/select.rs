//! Checkpoint selection on a validation range, the same rule for every method: after training,
//! `coordinator up` evaluates a few of the run's checkpoints greedily on `run.select_scenes`
//! (generated seeds disjoint from training and from the held-out `run.eval_scenes`) and names
//! the one with the most *clean* episodes — goal reached, no collision of any kind, never off
//! the road, TTC test passed — as the run's selected policy. The held-out evaluation then
//! reports the final and the selected policy side by side, so selection never touches the
//! scenes it is judged on.
//!
//! Why: a TPSP run's policy can be competent mid-run and lose its pace later (issue #15 note,
//! round 3: the grid's `tpsp-s1` met every stage-1 target at 5.2M steps and crawled on the
//! highways by 8.2M). Selecting on validation is the common remedy in supervised learning and
//! in RL benchmarks; it costs `select_candidates + 1` short evaluations.

use serde::{Deserialize, Serialize};

/// The outcome flags of one evaluated episode: the fields of `actor eval`'s `per_episode`
/// records that the rule reads (the others are ignored).
#[derive(Clone, Debug, Deserialize)]
pub struct Outcome {
    pub goal: bool,
    pub collided: bool,
    pub off_road: bool,
    /// 1 when the episode passed the TTC test, 0 when it failed.
    pub ttc: f32,
}

impl Outcome {
    /// Goal reached, no collision of any kind, never off the road, TTC test passed.
    pub fn clean(&self) -> bool {
        self.goal && !self.collided && !self.off_road && self.ttc >= 1.0
    }
}

/// The part of an `actor eval` JSON report that selection reads.
#[derive(Clone, Debug, Deserialize)]
pub struct EvalJson {
    pub policy_version: u64,
    pub nc: f64,
    pub ttc: f64,
    pub goal: f64,
    pub collision: f64,
    pub off_road: f64,
    pub per_episode: Vec<Outcome>,
}

/// One validated checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub version: u64,
    pub episodes: usize,
    /// Percent of episodes that were clean ([`Outcome::clean`]): the selection score.
    pub clean: f64,
    pub nc: f64,
    pub ttc: f64,
    pub goal: f64,
    pub collision: f64,
    pub off_road: f64,
}

impl Candidate {
    pub fn of(r: &EvalJson) -> Candidate {
        let n = r.per_episode.len();
        let clean = r.per_episode.iter().filter(|e| e.clean()).count();
        Candidate {
            version: r.policy_version,
            episodes: n,
            clean: if n == 0 { 0.0 } else { 100.0 * clean as f64 / n as f64 },
            nc: r.nc,
            ttc: r.ttc,
            goal: r.goal,
            collision: r.collision,
            off_road: r.off_road,
        }
    }
}

/// What `eval/select.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Selection {
    pub scenes: String,
    pub episodes: u32,
    pub rule: String,
    pub candidates: Vec<Candidate>,
    pub selected: u64,
}

/// The rule, in words, as `eval/select.json` records it.
pub const RULE: &str =
    "most clean episodes (goal, no collision of any kind, never off-road, TTC passed); ties go to the later version";

/// The checkpoint versions to validate, from the kept ones: for k = 1..=n the latest kept
/// version ≤ k·V/n, where V is the latest kept version (always included), without repeats,
/// ascending. Version 1 (the untrained policy) is never a candidate unless nothing else is kept.
pub fn candidates(kept: &[u64], n: u32) -> Vec<u64> {
    let mut kept: Vec<u64> = kept.to_vec();
    kept.sort_unstable();
    kept.dedup();
    let Some(&last) = kept.last() else { return Vec::new() };
    let trained: Vec<u64> = kept.iter().copied().filter(|&v| v > 1).collect();
    if trained.is_empty() {
        return vec![last];
    }
    let mut out = Vec::new();
    for k in 1..=n.max(1) as u64 {
        let target = last * k / n.max(1) as u64;
        if let Some(&v) = trained.iter().rev().find(|&&v| v <= target)
            && !out.contains(&v)
        {
            out.push(v);
        }
    }
    if !out.contains(&last) {
        out.push(last);
    }
    out.sort_unstable();
    out
}

/// The selected candidate: the highest clean rate; on a tie, the later version.
pub fn pick(cands: &[Candidate]) -> Option<&Candidate> {
    cands.iter().max_by(|a, b| a.clean.total_cmp(&b.clean).then(a.version.cmp(&b.version)))
}

/// A markdown table of the candidates, the selected one in bold.
pub fn table(s: &Selection) -> String {
    let mut t =
        format!("Checkpoint selection on `{}` ({} greedy episodes each); rule: {}.\n\n", s.scenes, s.episodes, s.rule);
    t.push_str("| version | clean | NC | TTC | goal | collision | off-road |\n|---|---|---|---|---|---|---|\n");
    for c in &s.candidates {
        let v =
            if c.version == s.selected { format!("**v{}** (selected)", c.version) } else { format!("v{}", c.version) };
        t.push_str(&format!(
            "| {v} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            c.clean, c.nc, c.ttc, c.goal, c.collision, c.off_road
        ));
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(goal: bool, collided: bool, off_road: bool, ttc: f32) -> Outcome {
        Outcome { goal, collided, off_road, ttc }
    }

    #[test]
    fn clean_needs_every_condition() {
        assert!(ep(true, false, false, 1.0).clean());
        assert!(!ep(false, false, false, 1.0).clean());
        assert!(!ep(true, true, false, 1.0).clean());
        assert!(!ep(true, false, true, 1.0).clean());
        assert!(!ep(true, false, false, 0.0).clean());
    }

    #[test]
    fn clean_rate_counts_episodes() {
        let r = EvalJson {
            policy_version: 7,
            nc: 0.0,
            ttc: 0.0,
            goal: 0.0,
            collision: 0.0,
            off_road: 0.0,
            per_episode: vec![
                ep(true, false, false, 1.0),
                ep(true, false, false, 0.0),
                ep(false, false, false, 1.0),
                ep(true, false, false, 1.0),
            ],
        };
        let c = Candidate::of(&r);
        assert_eq!((c.version, c.episodes), (7, 4));
        assert_eq!(c.clean, 50.0);
    }

    #[test]
    fn candidates_spread_over_the_run_and_end_at_the_latest() {
        // Checkpoints every 10 versions up to 940, then the final 948.
        let mut kept: Vec<u64> = (1..=94).map(|i| i * 10).collect();
        kept.push(1);
        kept.push(948);
        // 948·k/4 = 237, 474, 711, 948 → 230, 470, 710, 948.
        assert_eq!(candidates(&kept, 4), vec![230, 470, 710, 948]);
        // Fewer checkpoints than candidates: no repeats.
        assert_eq!(candidates(&[1, 10, 20], 8), vec![10, 20]);
        // Only the untrained policy: that is all there is.
        assert_eq!(candidates(&[1], 8), vec![1]);
        assert!(candidates(&[], 8).is_empty());
    }

    fn cand(version: u64, clean: f64) -> Candidate {
        Candidate { version, episodes: 100, clean, nc: 0.0, ttc: 0.0, goal: 0.0, collision: 0.0, off_road: 0.0 }
    }

    #[test]
    fn pick_takes_the_most_clean_and_breaks_ties_late() {
        let c = [cand(100, 60.0), cand(200, 80.0), cand(300, 80.0), cand(400, 40.0)];
        assert_eq!(pick(&c).map(|c| c.version), Some(300));
        assert!(pick(&[]).is_none());
    }
}
