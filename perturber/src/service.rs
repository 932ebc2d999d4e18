//! The Perturber service (ARCHITECTURE §1 steps 3, 5, 7; §9): [`PerturberCore`] is the
//! synchronous state — its own copy of π_θ̄, G_φ, the perturbations awaiting their paired
//! threat reports, the update batch and the stats — and [`PerturberService`] the
//! `tpsp.v1.Perturber` gRPC layer over it. Every request is checked before anything changes:
//! bad input gets `INVALID_ARGUMENT` naming the field, and the service keeps serving.

use crate::features::{FeatureExtractor, SceneFeatures};
use crate::mode::{Mode, PerturberConfig, Proposer};
use crate::update::{ReinforceConfig, UpdateStats, buffer_candidates_top};
use crate::{LinearSchedule, Sample};
use candle_core::Device;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use tonic::{Request, Response, Status};
use tpsp_policy::Policy;
use tpsp_proto::config::RunConfig;
use tpsp_proto::convert::{ThreatBatch, perturbation_from_proto, perturbation_to_proto};
use tpsp_proto::v1;
use tpsp_sim::rng::Rng;
use tpsp_sim::scene::ObjectType;
use tpsp_sim::source::SceneSource;
use tpsp_sim::threat::threat;
use tpsp_sim::{Perturbation, ZMax};

/// Perturbations kept while they wait for their threat report; older ones are forgotten.
pub const MAX_PENDING: usize = 65_536;
/// Most scenes one `Perturb` call may carry.
pub const MAX_PERTURB_SCENES: usize = 4096;
/// Bins of the Δξ histogram over [-1, 1].
pub const DXI_HIST_BINS: usize = 20;

/// A perturbation issued for a paired episode, awaiting its report.
#[derive(Clone, Debug)]
struct Pending {
    features: SceneFeatures,
    z_pi: Vec<f32>,
    sample: Sample,
    scene_id: String,
    scene_index: u64,
    /// As applied: the stored z composed with the new one.
    z: Perturbation,
    policy_version: u64,
    /// G_φ updates done when it was drawn: reports more than `perturber.max_generation_lag`
    /// updates old do not train it.
    generation: u64,
}

/// A scored pair in the update batch.
#[derive(Clone, Debug)]
struct Scored {
    p: Pending,
    xi_per: f32,
    dxi: f32,
}

/// Stats over the reports since the last push to the coordinator.
#[derive(Clone, Debug, Default)]
struct Window {
    n: u64,
    dxi: f64,
    dxi_sq: f64,
    xi_per: f64,
    xi_org: f64,
    infeasible: u64,
    hist: [u64; DXI_HIST_BINS],
}

impl Window {
    fn add(&mut self, xi_per: f32, xi_org: f32, dxi: f32, infeasible: bool) {
        self.n += 1;
        self.dxi += dxi as f64;
        self.dxi_sq += (dxi as f64) * (dxi as f64);
        self.xi_per += xi_per as f64;
        self.xi_org += xi_org as f64;
        self.infeasible += infeasible as u64;
        let b = (((dxi + 1.0) / 2.0 * DXI_HIST_BINS as f32).floor() as isize).clamp(0, DXI_HIST_BINS as isize - 1);
        self.hist[b as usize] += 1;
    }

    /// Fold in another window's reports (the sums add, so means and spreads stay exact).
    fn merge(&mut self, o: &Window) {
        self.n += o.n;
        self.dxi += o.dxi;
        self.dxi_sq += o.dxi_sq;
        self.xi_per += o.xi_per;
        self.xi_org += o.xi_org;
        self.infeasible += o.infeasible;
        for (h, &k) in self.hist.iter_mut().zip(&o.hist) {
            *h += k;
        }
    }
}

/// A stats window taken for a push to the coordinator ([`PerturberCore::take_stats`]). Where
/// the push fails, [`PerturberCore::restore_stats`] gives it back, so that its reports count in
/// the next push instead of being lost.
#[derive(Debug)]
pub struct TakenStats {
    pub stats: v1::PerturberStats,
    window: Window,
}

/// One G_φ update (or, in `random` mode, one scored batch): a row of `perturber.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchRecord {
    /// Batches scored so far (1-based), = G_φ updates in the network modes.
    pub batch: u64,
    pub policy_version: u64,
    pub env_steps: u64,
    pub lambda: f32,
    pub size: usize,
    pub dxi_mean: f32,
    pub dxi_std: f32,
    pub xi_per_mean: f32,
    pub xi_org_mean: f32,
    pub candidates: usize,
    /// The update's figures (`None` in `random` mode).
    pub update: Option<UpdateStats>,
}

impl BatchRecord {
    /// The CSV header of [`BatchRecord::csv`].
    pub const CSV_HEADER: &'static str = "batch,policy_version,env_steps,lambda,size,dxi_mean,dxi_std,xi_per_mean,\
xi_org_mean,candidates,loss,entropy,grad_norm,mu_abs,log_std";

    pub fn csv(&self) -> String {
        let f = |v: f32| format!("{v:.6}");
        let (loss, ent, gn, mu, ls) = match &self.update {
            Some(u) => (f(u.loss), f(u.entropy), f(u.grad_norm), f(u.mu_abs_mean), f(u.log_std_mean)),
            None => Default::default(),
        };
        format!(
            "{},{},{},{:.4},{},{:.6},{:.6},{:.6},{:.6},{},{loss},{ent},{gn},{mu},{ls}\n",
            self.batch,
            self.policy_version,
            self.env_steps,
            self.lambda,
            self.size,
            self.dxi_mean,
            self.dxi_std,
            self.xi_per_mean,
            self.xi_org_mean,
            self.candidates
        )
    }
}

/// What a report call produced beyond its count: finished batches and buffer candidates.
#[derive(Clone, Debug, Default)]
pub struct ReportOutcome {
    pub accepted: u64,
    pub batches: Vec<BatchRecord>,
    pub candidates: Vec<v1::BufferCandidate>,
    /// Reports of perturbations drawn by a G_φ more than `max_generation_lag` updates old:
    /// scored for stats, not trained on.
    pub stale: u64,
}

/// The perturber's synchronous state.
#[derive(Debug)]
pub struct PerturberCore {
    cfg: RunConfig,
    mode: Mode,
    proposer: Proposer,
    extractor: FeatureExtractor,
    source: Arc<SceneSource>,
    zmax: ZMax,
    policy: Option<Policy>,
    policy_version: u64,
    policy_env_steps: u64,
    /// The run's env steps as the coordinator counts them (it answers every push).
    run_env_steps: u64,
    schedule_progress: Option<f32>,
    rng: Rng,
    next_id: u64,
    pending: HashMap<u64, Pending>,
    order: VecDeque<u64>,
    batch: Vec<Scored>,
    window: Window,
    batches: u64,
    perturbations: u64,
    reports: u64,
    selected_types: [u64; 3],
    last_update: Option<UpdateStats>,
}

/// The perturber core's config from the run config.
pub fn perturber_config(cfg: &RunConfig) -> Result<PerturberConfig, String> {
    let p = &cfg.perturber;
    let mode = p.mode_kind()?;
    let train = ReinforceConfig {
        lr: p.lr,
        entropy_coef: p.ent_coef,
        max_grad_norm: p.max_grad_norm,
        ..ReinforceConfig::default()
    };
    Ok(PerturberConfig {
        mode,
        train,
        z_max: p.z_max,
        lambda: LinearSchedule { start: p.lambda_start, end: p.lambda_end },
        ..PerturberConfig::default()
    })
}

fn invalid(field: impl std::fmt::Display, msg: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {msg}"))
}

impl PerturberCore {
    /// A core for the run `cfg` over scenes `source`; G_φ seeded from the run seed.
    pub fn new(cfg: RunConfig, source: Arc<SceneSource>) -> Result<PerturberCore, String> {
        let pcfg = perturber_config(&cfg)?;
        let proposer = Proposer::new(&pcfg, cfg.run.seed ^ 0x6_F1, &Device::Cpu).map_err(|e| e.to_string())?;
        let extractor = FeatureExtractor::new(cfg.sim).map_err(|e| e.to_string())?;
        Ok(PerturberCore {
            mode: pcfg.mode,
            zmax: cfg.perturber.z_max,
            rng: Rng::stream(cfg.run.seed, 0x9E87),
            cfg,
            proposer,
            extractor,
            source,
            policy: None,
            policy_version: 0,
            policy_env_steps: 0,
            run_env_steps: 0,
            schedule_progress: None,
            // Ids of a restarted perturber must not collide with the ones actors still hold:
            // each start takes its own range (start time in seconds, in the high 32 bits).
            next_id: (std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs() & 0xFFFF_FFFF)
                << 32)
                | 1,
            pending: HashMap::new(),
            order: VecDeque::new(),
            batch: Vec::new(),
            window: Window::default(),
            batches: 0,
            perturbations: 0,
            reports: 0,
            selected_types: [0; 3],
            last_update: None,
        })
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn proposer_mut(&mut self) -> &mut Proposer {
        &mut self.proposer
    }

    /// Install policy version `version` (trained on `env_steps` steps) from a snapshot.
    pub fn set_policy(&mut self, version: u64, env_steps: u64, bytes: &[u8]) -> Result<(), String> {
        match &mut self.policy {
            Some(p) => {
                p.load_weights_from(bytes).map_err(|e| e.to_string())?;
            }
            None => {
                let (p, _) =
                    Policy::from_snapshot(bytes, &self.cfg.sim.obs, &Device::Cpu).map_err(|e| e.to_string())?;
                self.policy = Some(p);
            }
        }
        self.policy_version = version;
        self.policy_env_steps = env_steps;
        Ok(())
    }

    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    /// The run's env steps, from the coordinator (the λ clock, like p_B's).
    pub fn set_run_env_steps(&mut self, env_steps: u64) {
        self.run_env_steps = self.run_env_steps.max(env_steps);
    }

    /// Where the coordinator says the λ and p_B schedules stand (`schedule_progress` of its
    /// latest PushBuffer reply; it can move back under the schedule gate).
    pub fn set_schedule_progress(&mut self, progress: Option<f64>) {
        if let Some(p) = progress.filter(|p| p.is_finite()) {
            self.schedule_progress = Some(p.clamp(0.0, 1.0) as f32);
        }
    }

    /// λ now: at the coordinator's schedule progress, the same clock as p_B's; before the
    /// first reply (or from a coordinator that does not send it), at the run's env steps as the
    /// coordinator counts them or the latest policy's, whichever is further.
    pub fn lambda(&self) -> f32 {
        match self.schedule_progress {
            Some(p) => self.cfg.lambda_at(p),
            None => self.cfg.lambda(self.run_env_steps.max(self.policy_env_steps)),
        }
    }

    /// `Perturb`: one item per scene, in order.
    pub fn perturb(&mut self, req: &v1::PerturbRequest) -> Result<v1::PerturbReply, Status> {
        if req.worker_id == 0 {
            return Err(invalid("worker_id", "must be set (the id Join returned)"));
        }
        if req.scenes.is_empty() || req.scenes.len() > MAX_PERTURB_SCENES {
            return Err(invalid("scenes", format!("must hold 1..={MAX_PERTURB_SCENES}, got {}", req.scenes.len())));
        }
        // Check every scene before anything is drawn.
        let mut scenes = Vec::with_capacity(req.scenes.len());
        let mut bases = Vec::with_capacity(req.scenes.len());
        for (i, s) in req.scenes.iter().enumerate() {
            let n = self.source.len() as u64;
            if s.scene_index >= n {
                return Err(invalid(
                    format!("scenes[{i}].scene_index"),
                    format!("{} is out of range (D holds {n})", s.scene_index),
                ));
            }
            let id = self.source.id(s.scene_index as usize).map_err(|e| Status::internal(e.to_string()))?;
            if id != s.scene_id {
                return Err(invalid(
                    format!("scenes[{i}].scene_id"),
                    format!("{:?} is not scene {} ({id:?})", s.scene_id, s.scene_index),
                ));
            }
            let scene = self
                .source
                .get(s.scene_index as usize)
                .map_err(|e| Status::failed_precondition(format!("scenes[{i}]: {e}")))?;
            let base = match &s.base {
                Some(b) => {
                    perturbation_from_proto(b).map_err(|e| invalid(format!("scenes[{i}].base.{}", e.field), e.msg))?
                }
                None => Perturbation::ZERO,
            };
            if let Some(o) = base.objects().iter().find(|o| o.obj as usize >= scene.objects.num_objects) {
                return Err(invalid(format!("scenes[{i}].base.objects"), format!("object {} does not exist", o.obj)));
            }
            if !base.within(&self.zmax) {
                return Err(invalid(format!("scenes[{i}].base"), "exceeds z_max"));
            }
            scenes.push(scene);
            bases.push(base);
        }
        let feats: Vec<SceneFeatures> = scenes
            .iter()
            .map(|s| self.extractor.extract(s))
            .collect::<Result<_, _>>()
            .map_err(|e| Status::internal(format!("scene features: {e}")))?;
        let latent = self.policy.as_ref().map(|p| p.config().latent).unwrap_or(0);
        let z_pi: Vec<f32> = if self.mode == Mode::Tpsp {
            let Some(policy) = &self.policy else {
                return Err(Status::unavailable("no policy π_θ̄ yet: the perturber is waiting for the learner"));
            };
            let obs: Vec<f32> = feats.iter().flat_map(|f| f.obs.iter().copied()).collect();
            policy.latent(&obs, feats.len()).map_err(|e| Status::internal(format!("z_π̄: {e}")))?
        } else {
            Vec::new()
        };
        let lambda = self.lambda();
        let proposals = self
            .proposer
            .propose(&feats, &z_pi, lambda, &mut self.rng)
            .map_err(|e| Status::internal(format!("G_φ: {e}")))?;
        let paired = self.cfg.is_update_iteration(req.policy_version);
        let generation = self.generation();
        let mut items = Vec::with_capacity(proposals.len());
        for (i, (prop, f)) in proposals.iter().zip(feats).enumerate() {
            let z = bases[i].compose(&prop.perturbation, &self.zmax);
            for o in prop.perturbation.objects() {
                match scenes[i].objects.kind[o.obj as usize] {
                    ObjectType::Vehicle => self.selected_types[0] += 1,
                    ObjectType::Pedestrian => self.selected_types[1] += 1,
                    ObjectType::Cyclist => self.selected_types[2] += 1,
                }
            }
            self.perturbations += 1;
            let mut id = 0;
            if paired {
                id = self.next_id;
                self.next_id += 1;
                let zp = if latent > 0 && !z_pi.is_empty() {
                    z_pi[i * latent..(i + 1) * latent].to_vec()
                } else {
                    Vec::new()
                };
                self.pending.insert(
                    id,
                    Pending {
                        features: f,
                        z_pi: zp,
                        sample: prop.sample,
                        scene_id: req.scenes[i].scene_id.clone(),
                        scene_index: req.scenes[i].scene_index,
                        z,
                        policy_version: req.policy_version,
                        generation,
                    },
                );
                self.order.push_back(id);
                // `order` may still hold reported ids; the cap is on what is really pending.
                while self.pending.len() > MAX_PENDING {
                    match self.order.pop_front() {
                        Some(old) => {
                            self.pending.remove(&old);
                        }
                        None => break,
                    }
                }
            }
            items.push(v1::PerturbItem { perturbation_id: id, z: Some(perturbation_to_proto(&z)), paired });
        }
        Ok(v1::PerturbReply { items, lambda })
    }

    fn generation(&self) -> u64 {
        self.proposer.trainer().map_or(self.batches, |t| t.num_updates())
    }

    /// Number the next batch after `done` (a restarted perturber continues `perturber.csv`
    /// where it stopped, instead of counting from 1 again).
    pub fn continue_batches_after(&mut self, done: u64) {
        self.batches = self.batches.max(done);
    }

    /// Batches scored so far.
    pub fn batches(&self) -> u64 {
        self.batches
    }

    /// `ReportThreat`: every report is checked (ids known and not repeated) before any is used.
    pub fn report(&mut self, req: v1::ReportThreatRequest) -> Result<ReportOutcome, Status> {
        let batch = ThreatBatch::try_from(req)?;
        let mut seen = HashSet::new();
        for (i, r) in batch.reports.iter().enumerate() {
            if !self.pending.contains_key(&r.perturbation_id) {
                return Err(invalid(
                    format!("reports[{i}].perturbation_id"),
                    format!("{} is unknown (never issued for a pair, already reported, or expired)", r.perturbation_id),
                ));
            }
            if !seen.insert(r.perturbation_id) {
                return Err(invalid(
                    format!("reports[{i}].perturbation_id"),
                    format!("{} is repeated", r.perturbation_id),
                ));
            }
        }
        let tcfg = self.cfg.perturber.threat;
        let mut out = ReportOutcome::default();
        let generation = self.generation();
        for r in batch.reports {
            let Some(p) = self.pending.remove(&r.perturbation_id) else { continue };
            let xi_per = threat(&r.c_per, &tcfg);
            let xi_org = threat(&r.c_org, &tcfg);
            let dxi = xi_per - xi_org;
            self.window.add(xi_per, xi_org, dxi, r.infeasible);
            self.reports += 1;
            out.accepted += 1;
            if generation - p.generation.min(generation) <= self.cfg.perturber.max_generation_lag {
                self.batch.push(Scored { p, xi_per, dxi });
            } else {
                out.stale += 1;
            }
            if self.batch.len() >= self.cfg.perturber.update_batch as usize {
                // The reports are used either way: a failed update is logged and its batch
                // dropped, and the caller still gets its count.
                match self.finish_batch() {
                    Ok((rec, cands)) => {
                        out.batches.push(rec);
                        out.candidates.extend(cands);
                    }
                    Err(e) => tracing::error!("G_φ batch dropped: {}", e.message()),
                }
            }
        }
        // Forget the order entries of reported ids lazily.
        if self.order.len() > 2 * self.pending.len() + 1024 {
            let pending = &self.pending;
            self.order.retain(|id| pending.contains_key(id));
        }
        Ok(out)
    }

    /// Train G_φ on the batch (network modes) and pick its buffer candidates.
    fn finish_batch(&mut self) -> Result<(BatchRecord, Vec<v1::BufferCandidate>), Status> {
        let batch = std::mem::take(&mut self.batch);
        let dxi: Vec<f32> = batch.iter().map(|s| s.dxi).collect();
        let xi_per: Vec<f32> = batch.iter().map(|s| s.xi_per).collect();
        let n = batch.len() as f64;
        let mean = dxi.iter().map(|&d| d as f64).sum::<f64>() / n;
        let std = (dxi.iter().map(|&d| (d as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        let update = if self.mode.uses_network() {
            let feats: Vec<SceneFeatures> = batch.iter().map(|s| s.p.features.clone()).collect();
            let z_pi: Vec<f32> = batch.iter().flat_map(|s| s.p.z_pi.iter().copied()).collect();
            let samples: Vec<Sample> = batch.iter().map(|s| s.p.sample).collect();
            self.proposer
                .update(&feats, &z_pi, &samples, &dxi)
                .map_err(|e| Status::internal(format!("G_φ update: {e}")))?
        } else {
            None
        };
        self.batches += 1;
        if update.is_some() {
            self.last_update = update;
        }
        let cands: Vec<v1::BufferCandidate> = buffer_candidates_top(&xi_per, &dxi, self.cfg.buffer.top_fraction)
            .into_iter()
            .map(|i| {
                let s = &batch[i];
                v1::BufferCandidate {
                    scene_id: s.p.scene_id.clone(),
                    scene_index: s.p.scene_index,
                    z: Some(perturbation_to_proto(&s.p.z)),
                    xi_per: s.xi_per,
                    delta_xi: s.dxi,
                    policy_version: s.p.policy_version,
                }
            })
            .collect();
        let rec = BatchRecord {
            batch: self.batches,
            policy_version: self.policy_version,
            env_steps: self.run_env_steps.max(self.policy_env_steps),
            lambda: self.lambda(),
            size: batch.len(),
            dxi_mean: mean as f32,
            dxi_std: std as f32,
            xi_per_mean: (xi_per.iter().map(|&x| x as f64).sum::<f64>() / n) as f32,
            xi_org_mean: batch.iter().map(|s| (s.xi_per - s.dxi) as f64).sum::<f64>() as f32 / n as f32,
            candidates: cands.len(),
            update,
        };
        Ok((rec, cands))
    }

    /// Stats over the reports since the last [`PerturberCore::take_stats`], plus totals.
    pub fn stats(&self) -> v1::PerturberStats {
        let w = &self.window;
        let n = w.n.max(1) as f64;
        let mean = w.dxi / n;
        v1::PerturberStats {
            mode: self.mode.as_str().into(),
            lambda: self.lambda() as f64,
            updates: self.proposer.trainer().map_or(0, |t| t.num_updates()),
            perturbations: self.perturbations,
            reports: self.reports,
            delta_xi_mean: mean,
            delta_xi_std: (w.dxi_sq / n - mean * mean).max(0.0).sqrt(),
            xi_per_mean: w.xi_per / n,
            xi_org_mean: w.xi_org / n,
            infeasible_fraction: w.infeasible as f64 / n,
            delta_xi_hist: w.hist.to_vec(),
            selected_types: self.selected_types.to_vec(),
            policy_version: self.policy_version,
            loss: self.last_update.as_ref().map_or(0.0, |u| u.loss as f64),
            entropy: self.last_update.as_ref().map_or(0.0, |u| u.entropy as f64),
        }
    }

    /// [`PerturberCore::stats`], then start a new window.
    pub fn take_stats(&mut self) -> TakenStats {
        let stats = self.stats();
        TakenStats { stats, window: std::mem::take(&mut self.window) }
    }

    /// Give back a window whose push failed: its reports join the current window.
    pub fn restore_stats(&mut self, taken: TakenStats) {
        self.window.merge(&taken.window);
    }

    /// G_φ checkpoint bytes (`None` in `random` mode).
    pub fn checkpoint(&self) -> Option<Result<Vec<u8>, String>> {
        self.proposer.trainer().map(|t| t.checkpoint().map_err(|e| e.to_string()))
    }

    /// Pairs awaiting their report.
    pub fn num_pending(&self) -> usize {
        self.pending.len()
    }
}

/// Sink for what the service produces: batches for `perturber.csv`, candidates for B.
pub type OutcomeSink = tokio::sync::mpsc::UnboundedSender<ReportOutcome>;

/// The `tpsp.v1.Perturber` service over a shared [`PerturberCore`].
#[derive(Debug, Clone)]
pub struct PerturberService {
    core: Arc<Mutex<PerturberCore>>,
    token: Option<String>,
    outcomes: Option<OutcomeSink>,
    /// The stats as of the end of the last Perturb or ReportThreat, for a GetPerturberStats
    /// that arrives while the core is busy (a G_φ update holds its lock for up to seconds).
    last_stats: Arc<Mutex<v1::PerturberStats>>,
}

impl PerturberService {
    pub fn new(core: Arc<Mutex<PerturberCore>>, token: Option<String>, outcomes: Option<OutcomeSink>) -> Self {
        let last_stats = Arc::new(Mutex::new(Self::lock(&core).stats()));
        PerturberService { core, token: token.filter(|t| !t.is_empty()), outcomes, last_stats }
    }

    /// Keep `stats` as the latest for [`Self::get_perturber_stats`].
    fn remember(last: &Mutex<v1::PerturberStats>, stats: v1::PerturberStats) {
        *last.lock().unwrap_or_else(|p| p.into_inner()) = stats;
    }

    fn lock(core: &Mutex<PerturberCore>) -> MutexGuard<'_, PerturberCore> {
        core.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn authorize<T>(&self, req: &Request<T>) -> Result<(), Status> {
        tpsp_proto::client::check_bearer(self.token.as_deref(), req)
    }
}

#[tonic::async_trait]
impl v1::perturber_server::Perturber for PerturberService {
    async fn perturb(&self, req: Request<v1::PerturbRequest>) -> Result<Response<v1::PerturbReply>, Status> {
        self.authorize(&req)?;
        let core = self.core.clone();
        let req = req.into_inner();
        let last = self.last_stats.clone();
        let reply = tokio::task::spawn_blocking(move || {
            let mut c = Self::lock(&core);
            let reply = c.perturb(&req);
            Self::remember(&last, c.stats());
            reply
        })
        .await
        .map_err(|e| Status::internal(format!("perturb task: {e}")))??;
        Ok(Response::new(reply))
    }

    async fn report_threat(
        &self,
        req: Request<v1::ReportThreatRequest>,
    ) -> Result<Response<v1::ReportThreatReply>, Status> {
        self.authorize(&req)?;
        let core = self.core.clone();
        let req = req.into_inner();
        let last = self.last_stats.clone();
        let out = tokio::task::spawn_blocking(move || {
            let mut c = Self::lock(&core);
            let out = c.report(req);
            Self::remember(&last, c.stats());
            out
        })
        .await
        .map_err(|e| Status::internal(format!("report task: {e}")))??;
        let accepted = out.accepted;
        if let Some(tx) = &self.outcomes
            && (!out.batches.is_empty() || !out.candidates.is_empty() || out.stale > 0)
        {
            let _ = tx.send(out);
        }
        Ok(Response::new(v1::ReportThreatReply { accepted }))
    }

    async fn get_perturber_stats(
        &self,
        _req: Request<v1::GetPerturberStatsRequest>,
    ) -> Result<Response<v1::PerturberStats>, Status> {
        // The core's lock is held for a whole G_φ update (up to seconds on 2 cores), and
        // waiting for it here blocked the async runtime (issue #13: a median of 206 ms, up to
        // 1.7 s). Fresh stats when the core is free; the ones of the last Perturb or
        // ReportThreat when it is busy. Never a wait.
        let stats = match self.core.try_lock() {
            Ok(c) => c.stats(),
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().stats(),
            Err(std::sync::TryLockError::WouldBlock) => {
                return Ok(Response::new(self.last_stats.lock().unwrap_or_else(|p| p.into_inner()).clone()));
            }
        };
        Self::remember(&self.last_stats, stats.clone());
        Ok(Response::new(stats))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;
    use tpsp_policy::{PolicyConfig, SnapshotMeta};

    fn core(mode: &str) -> PerturberCore {
        let mut cfg = RunConfig::default();
        cfg.perturber.enabled = true;
        cfg.perturber.mode = mode.into();
        cfg.perturber.update_batch = 4;
        cfg.run.scenes = "gen:*@0..10".into();
        cfg.validate().unwrap();
        let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
        let mut c = PerturberCore::new(cfg, source).unwrap();
        let p = Policy::new(PolicyConfig::default(), 3, &Device::Cpu).unwrap();
        let snap = p.to_snapshot(&SnapshotMeta { policy_version: 1, env_steps: 0 }).unwrap();
        c.set_policy(1, 0, &snap).unwrap();
        c
    }

    fn assignment(c: &PerturberCore, idx: u64) -> v1::SceneAssignment {
        v1::SceneAssignment {
            scene_id: c.source.id(idx as usize).unwrap(),
            seed: idx,
            scene_index: idx,
            base: None,
            as_drawn: false,
        }
    }

    fn perturb(c: &mut PerturberCore, version: u64, n: u64) -> Result<v1::PerturbReply, Status> {
        let scenes = (0..n).map(|i| assignment(c, i)).collect();
        c.perturb(&v1::PerturbRequest { worker_id: 1, policy_version: version, scenes })
    }

    fn report(id: u64, c_per: Vec<f32>, c_org: Vec<f32>) -> v1::ReportThreatRequest {
        v1::ReportThreatRequest {
            worker_id: 1,
            reports: vec![v1::ThreatReport { perturbation_id: id, c_per, c_org, infeasible: false }],
        }
    }

    fn message(r: Result<impl std::fmt::Debug, Status>) -> String {
        let e = r.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        e.message().to_string()
    }

    /// λ follows env steps until the coordinator sends its schedule progress, then that
    /// progress, also when it moves back (the schedule gate); a NaN is ignored.
    #[test]
    fn lambda_follows_the_coordinators_schedule_progress() {
        let mut c = core("tpsp");
        let budget = c.cfg.run.env_steps;
        c.set_run_env_steps(budget / 2);
        assert!((c.lambda() - c.cfg.lambda_at(0.5)).abs() < 1e-6);
        c.set_schedule_progress(Some(0.1));
        assert!((c.lambda() - c.cfg.lambda_at(0.1)).abs() < 1e-6, "the gate's clock, behind env steps");
        c.set_schedule_progress(Some(0.05));
        assert!((c.lambda() - c.cfg.lambda_at(0.05)).abs() < 1e-6, "and back");
        c.set_schedule_progress(Some(f64::NAN));
        c.set_schedule_progress(None);
        assert!((c.lambda() - c.cfg.lambda_at(0.05)).abs() < 1e-6);
    }

    #[test]
    fn bad_perturb_requests_are_refused_and_the_core_keeps_serving() {
        let mut c = core("tpsp");
        let mut bad = assignment(&c, 3);
        bad.scene_index = 99;
        let req = |s: v1::SceneAssignment| v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: vec![s] };
        assert!(message(c.perturb(&req(bad))).starts_with("scenes[0].scene_index"));
        let mut wrong_id = assignment(&c, 3);
        wrong_id.scene_id = "gen/merge/123456".into();
        assert!(message(c.perturb(&req(wrong_id))).starts_with("scenes[0].scene_id"));
        let mut nan_base = assignment(&c, 3);
        nan_base.base = Some(v1::Perturbation {
            objects: vec![v1::ObjectPerturbation { obj: 1, dv: f32::NAN, dt_s: 0.0 }],
            ego: None,
        });
        assert!(message(c.perturb(&req(nan_base))).starts_with("scenes[0].base.objects[0].dv"));
        assert!(
            message(c.perturb(&v1::PerturbRequest { worker_id: 1, policy_version: 1, scenes: vec![] }))
                .starts_with("scenes")
        );
        // Still serving; an update iteration (version 1) pairs every item, version 2 none.
        let r = perturb(&mut c, 1, 5).unwrap();
        assert_eq!(r.items.len(), 5);
        assert!(r.items.iter().all(|i| i.paired && i.perturbation_id != 0));
        let zmax = c.zmax;
        for i in &r.items {
            let z = perturbation_from_proto(i.z.as_ref().unwrap()).unwrap();
            let lam = c.lambda();
            assert!(lam > 0.0 && z.within(&zmax));
        }
        let r = perturb(&mut c, 2, 3).unwrap();
        assert!(r.items.iter().all(|i| !i.paired && i.perturbation_id == 0));
    }

    #[test]
    fn bad_threat_reports_are_refused_and_good_ones_train() {
        let mut c = core("tpsp");
        let ids: Vec<u64> = perturb(&mut c, 1, 6).unwrap().items.iter().map(|i| i.perturbation_id).collect();
        assert!(message(c.report(report(987_654, vec![0.1], vec![0.1]))).contains("unknown"));
        assert!(message(c.report(report(ids[0], vec![0.1, f32::NAN], vec![0.1]))).starts_with("reports[0].c_per[1]"));
        assert!(message(c.report(report(ids[0], vec![0.1], vec![]))).starts_with("reports[0].c_org"));
        assert!(message(c.report(report(ids[0], vec![0.1; 5000], vec![0.1]))).starts_with("reports[0].c_per"));
        assert!(message(c.report(report(ids[0], vec![1.5], vec![0.1]))).starts_with("reports[0].c_per[0]"));
        let mut twice = report(ids[0], vec![0.2], vec![0.1]);
        twice.reports.push(twice.reports[0].clone());
        assert!(message(c.report(twice)).contains("repeated"));
        assert_eq!(c.num_pending(), 6, "refused requests consume nothing");
        // Good reports: the 4th completes a batch and G_φ takes one step.
        let mut batches = Vec::new();
        for (k, &id) in ids.iter().take(4).enumerate() {
            let out = c.report(report(id, vec![0.1 * k as f32, 0.5, 0.2], vec![0.1, 0.1])).unwrap();
            assert_eq!(out.accepted, 1);
            batches.extend(out.batches);
        }
        assert_eq!(batches.len(), 1);
        assert_eq!(batches[0].size, 4);
        assert!(batches[0].update.is_some());
        assert_eq!(c.stats().updates, 1);
        assert!(message(c.report(report(ids[0], vec![0.1], vec![0.1]))).contains("unknown"), "reported once only");
        let s = c.take_stats().stats;
        assert_eq!(s.reports, 4);
        assert!(s.delta_xi_mean > 0.0 && s.delta_xi_hist.iter().sum::<u64>() == 4);
        assert_eq!(c.stats().delta_xi_hist.iter().sum::<u64>(), 0, "a new window after take_stats");
    }

    /// A window given back after a failed push counts in the next one: the stats then equal
    /// those of a core whose pushes never failed.
    #[test]
    fn a_window_given_back_counts_in_the_next_push() {
        let threats = [
            (vec![0.9, 0.9], vec![0.1]),
            (vec![0.3], vec![0.6, 0.2]),
            (vec![0.5, 0.1], vec![0.5]),
            (vec![0.8], vec![0.0]),
        ];
        // The same four reports to two cores; one of them has a push fail after the second.
        let (mut failing, mut steady) = (core("random"), core("random"));
        for (fails, c) in [(true, &mut failing), (false, &mut steady)] {
            let ids: Vec<u64> = perturb(c, 1, 4).unwrap().items.iter().map(|i| i.perturbation_id).collect();
            let mut failed_push = None;
            for (k, (&id, (c_per, c_org))) in ids.iter().zip(&threats).enumerate() {
                c.report(report(id, c_per.clone(), c_org.clone())).unwrap();
                if fails && k == 1 {
                    failed_push = Some(c.take_stats());
                }
            }
            if let Some(taken) = failed_push {
                assert_eq!(taken.stats.delta_xi_hist.iter().sum::<u64>(), 2, "the failed push's window");
                c.restore_stats(taken);
            }
        }
        let (given_back, want) = (failing.take_stats().stats, steady.take_stats().stats);
        assert_eq!(given_back.delta_xi_hist.iter().sum::<u64>(), 4, "both windows");
        assert_eq!(given_back, want);
    }

    #[test]
    fn random_mode_scores_batches_without_training() {
        let mut c = core("random");
        let ids: Vec<u64> = perturb(&mut c, 1, 4).unwrap().items.iter().map(|i| i.perturbation_id).collect();
        let mut n = 0;
        for &id in &ids {
            n += c.report(report(id, vec![0.9, 0.9], vec![0.1])).unwrap().batches.len();
        }
        assert_eq!(n, 1);
        assert_eq!(c.stats().updates, 0);
        assert!(c.checkpoint().is_none());
    }
}
