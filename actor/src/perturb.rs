//! The actor's link to the perturber: one `Perturb` call per prefetched batch of scene
//! assignments, and `ReportThreat` for finished pairs. The address comes from the
//! coordinator's heartbeats, so a restarted perturber is found again. While there is no
//! perturber, or it fails, scenes run as drawn and the actor says so (at most every 10 s).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tpsp_proto::client::{PerturberClient, connect_perturber};
use tpsp_proto::v1;

/// Lazily connected perturber client.
#[derive(Clone)]
pub struct PerturberLink {
    addr: Arc<Mutex<String>>,
    /// The actor's worker id, as its session holds it (it changes when the actor joins again).
    worker_id: Arc<AtomicU64>,
    client: Option<(String, PerturberClient)>,
    last_warning: Option<Instant>,
    /// Scene assignments that ran unperturbed because the perturber was unavailable.
    pub unperturbed: u64,
    /// Threat reports lost because the perturber was unavailable.
    pub reports_lost: u64,
}

impl std::fmt::Debug for PerturberLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PerturberLink").field("worker_id", &self.worker_id()).finish_non_exhaustive()
    }
}

impl PerturberLink {
    pub fn new(addr: Arc<Mutex<String>>, worker_id: Arc<AtomicU64>) -> PerturberLink {
        PerturberLink { addr, worker_id, client: None, last_warning: None, unperturbed: 0, reports_lost: 0 }
    }

    fn worker_id(&self) -> u64 {
        self.worker_id.load(Ordering::SeqCst)
    }

    fn warn(&mut self, msg: std::fmt::Arguments<'_>) {
        if self.last_warning.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            self.last_warning = Some(Instant::now());
            tracing::warn!("perturber: {msg}");
        }
    }

    async fn client(&mut self) -> Option<&mut PerturberClient> {
        let addr = self.addr.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if addr.is_empty() {
            self.client = None;
            self.warn(format_args!("none has joined the coordinator yet"));
            return None;
        }
        if self.client.as_ref().is_none_or(|(a, _)| *a != addr) {
            match connect_perturber(&addr).await {
                Ok(c) => self.client = Some((addr, c)),
                Err(e) => {
                    self.warn(format_args!("{e}"));
                    return None;
                }
            }
        }
        self.client.as_mut().map(|(_, c)| c)
    }

    /// Perturbations for `scenes` (one item per scene), or `None` when the perturber is not
    /// available: the caller then runs the scenes as drawn.
    pub async fn perturb(
        &mut self,
        policy_version: u64,
        scenes: &[v1::SceneAssignment],
    ) -> Option<Vec<v1::PerturbItem>> {
        let worker_id = self.worker_id();
        let req = v1::PerturbRequest { worker_id, policy_version, scenes: scenes.to_vec() };
        let result = match self.client().await {
            Some(c) => c.perturb(req).await,
            None => {
                self.unperturbed += scenes.len() as u64;
                return None;
            }
        };
        match result {
            Ok(r) if r.get_ref().items.len() == scenes.len() => Some(r.into_inner().items),
            Ok(r) => {
                let n = r.get_ref().items.len();
                self.warn(format_args!("Perturb answered {n} items for {} scenes; ignoring it", scenes.len()));
                self.unperturbed += scenes.len() as u64;
                None
            }
            Err(e) => {
                self.client = None;
                self.warn(format_args!("Perturb failed: {e}; running {} scenes as drawn", scenes.len()));
                self.unperturbed += scenes.len() as u64;
                None
            }
        }
    }

    /// Send finished pairs; a failure is logged and the reports are dropped (the perturber
    /// learns from the next ones).
    pub async fn report(&mut self, reports: Vec<v1::ThreatReport>) {
        let n = reports.len() as u64;
        let req = v1::ReportThreatRequest { worker_id: self.worker_id(), reports };
        let result = match self.client().await {
            Some(c) => c.report_threat(req).await,
            None => {
                self.reports_lost += n;
                return;
            }
        };
        if let Err(e) = result {
            self.client = None;
            self.reports_lost += n;
            self.warn(format_args!("ReportThreat failed: {e}; {n} reports dropped"));
        }
    }
}
