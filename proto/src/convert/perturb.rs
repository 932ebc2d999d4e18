//! Perturbations and threat reports at the wire boundary: `v1::Perturbation` ↔
//! [`tpsp_sim::Perturbation`], and checked `ThreatReport`s. Errors name the field
//! (`reports[2].c_per[17]`) and become `INVALID_ARGUMENT`.

use super::{FieldError, worker_id};
use crate::v1;
use tpsp_sim::perturb::{EgoPerturbation, MAX_SELECTED, ObjectPerturbation};

/// Longest accepted threat series: T + 1 states of an episode of at most 80 controlled steps
/// (log steps 10..=90), plus slack for longer configured episodes.
pub const MAX_THREAT_SERIES: usize = 1024;
/// Most reports one `ReportThreat` call may carry.
pub const MAX_THREAT_REPORTS: usize = 4096;

/// Wire form of a perturbation.
pub fn perturbation_to_proto(z: &tpsp_sim::Perturbation) -> v1::Perturbation {
    v1::Perturbation {
        objects: z.objects().iter().map(|o| v1::ObjectPerturbation { obj: o.obj, dv: o.dv, dt_s: o.dt_s }).collect(),
        ego: Some(v1::EgoPerturbation {
            ds_m: z.ego.ds_m,
            dd_m: z.ego.dd_m,
            dpsi_rad: z.ego.dpsi_rad,
            dv_mps: z.ego.dv_mps,
        }),
    }
}

/// Checked perturbation: at most K objects, no duplicates, finite values, speed scales > −1.
/// (Whether the objects exist is checked against the scene when it is applied.)
pub fn perturbation_from_proto(z: &v1::Perturbation) -> Result<tpsp_sim::Perturbation, FieldError> {
    if z.objects.len() > MAX_SELECTED {
        return Err(FieldError::new("objects", format!("at most {MAX_SELECTED} objects, got {}", z.objects.len())));
    }
    let objs: Vec<ObjectPerturbation> =
        z.objects.iter().map(|o| ObjectPerturbation { obj: o.obj, dv: o.dv, dt_s: o.dt_s }).collect();
    let ego = z
        .ego
        .map(|e| EgoPerturbation { ds_m: e.ds_m, dd_m: e.dd_m, dpsi_rad: e.dpsi_rad, dv_mps: e.dv_mps })
        .unwrap_or_default();
    tpsp_sim::Perturbation::new(&objs, ego).map_err(|e| {
        let msg = e.to_string();
        // PerturbError messages start with the field path ("objects[1].dv: …").
        match msg.split_once(": ") {
            Some((field, rest)) if !field.contains(' ') => FieldError::new(field.to_string(), rest.to_string()),
            _ => FieldError::new("z", msg),
        }
    })
}

/// A checked `ThreatReport`.
#[derive(Clone, Debug, PartialEq)]
pub struct ThreatSeries {
    /// Non-zero: an id `Perturb` returned.
    pub perturbation_id: u64,
    /// 1..=[`MAX_THREAT_SERIES`] values in [0, 1].
    pub c_per: Vec<f32>,
    /// Same bounds.
    pub c_org: Vec<f32>,
    pub infeasible: bool,
}

fn series(field: &'static str, c: Vec<f32>) -> Result<Vec<f32>, FieldError> {
    if c.is_empty() || c.len() > MAX_THREAT_SERIES {
        return Err(FieldError::new(field, format!("must hold 1..={MAX_THREAT_SERIES} values, got {}", c.len())));
    }
    if let Some((t, x)) = c.iter().enumerate().find(|(_, x)| !(0.0..=1.0).contains(*x)) {
        return Err(FieldError::new(format!("{field}[{t}]"), format!("must be in [0, 1], got {x}")));
    }
    Ok(c)
}

impl TryFrom<v1::ThreatReport> for ThreatSeries {
    type Error = FieldError;

    fn try_from(r: v1::ThreatReport) -> Result<Self, FieldError> {
        if r.perturbation_id == 0 {
            return Err(FieldError::new("perturbation_id", "must be set (an id Perturb returned)"));
        }
        Ok(Self {
            perturbation_id: r.perturbation_id,
            c_per: series("c_per", r.c_per)?,
            c_org: series("c_org", r.c_org)?,
            infeasible: r.infeasible,
        })
    }
}

/// A checked `ReportThreatRequest`: every report valid, or the whole request is refused.
#[derive(Clone, Debug, PartialEq)]
pub struct ThreatBatch {
    pub worker_id: u64,
    pub reports: Vec<ThreatSeries>,
}

impl TryFrom<v1::ReportThreatRequest> for ThreatBatch {
    type Error = FieldError;

    fn try_from(req: v1::ReportThreatRequest) -> Result<Self, FieldError> {
        let worker_id = worker_id("worker_id", req.worker_id)?;
        if req.reports.len() > MAX_THREAT_REPORTS {
            return Err(FieldError::new(
                "reports",
                format!("at most {MAX_THREAT_REPORTS} per call, got {}", req.reports.len()),
            ));
        }
        let reports = req
            .reports
            .into_iter()
            .enumerate()
            .map(|(i, r)| ThreatSeries::try_from(r).map_err(|e| e.within(&format!("reports[{i}]"))))
            .collect::<Result<_, _>>()?;
        Ok(Self { worker_id, reports })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturbation_round_trips_and_bad_fields_are_named() {
        let z = tpsp_sim::Perturbation::new(
            &[ObjectPerturbation { obj: 3, dv: 0.25, dt_s: -1.0 }],
            EgoPerturbation { ds_m: 1.0, dd_m: -0.5, dpsi_rad: 0.1, dv_mps: 2.0 },
        )
        .unwrap();
        assert_eq!(perturbation_from_proto(&perturbation_to_proto(&z)).unwrap(), z);
        let mut bad = perturbation_to_proto(&z);
        bad.objects[0].dv = f32::NAN;
        assert_eq!(perturbation_from_proto(&bad).unwrap_err().field, "objects[0].dv");
        let mut dup = perturbation_to_proto(&z);
        dup.objects.push(dup.objects[0]);
        assert_eq!(perturbation_from_proto(&dup).unwrap_err().field, "objects[1].obj");
        let mut ego = perturbation_to_proto(&z);
        ego.ego.as_mut().unwrap().dd_m = f32::INFINITY;
        assert_eq!(perturbation_from_proto(&ego).unwrap_err().field, "ego.dd_m");
        let many = v1::Perturbation {
            objects: (0..9).map(|i| v1::ObjectPerturbation { obj: i, dv: 0.0, dt_s: 0.0 }).collect(),
            ego: None,
        };
        assert_eq!(perturbation_from_proto(&many).unwrap_err().field, "objects");
    }

    #[test]
    fn threat_reports_are_checked() {
        let ok = v1::ThreatReport { perturbation_id: 7, c_per: vec![0.1, 0.5], c_org: vec![0.0], infeasible: false };
        let req = |r: v1::ThreatReport| v1::ReportThreatRequest { worker_id: 1, reports: vec![ok.clone(), r] };
        assert_eq!(ThreatBatch::try_from(req(ok.clone())).unwrap().reports.len(), 2);
        let e = ThreatBatch::try_from(req(v1::ThreatReport { c_per: vec![0.1, f32::NAN], ..ok.clone() })).unwrap_err();
        assert_eq!(e.field, "reports[1].c_per[1]");
        let e = ThreatBatch::try_from(req(v1::ThreatReport { c_org: vec![], ..ok.clone() })).unwrap_err();
        assert_eq!(e.field, "reports[1].c_org");
        let e = ThreatBatch::try_from(req(v1::ThreatReport { c_org: vec![0.0; 2000], ..ok.clone() })).unwrap_err();
        assert_eq!(e.field, "reports[1].c_org");
        let e = ThreatBatch::try_from(req(v1::ThreatReport { perturbation_id: 0, ..ok.clone() })).unwrap_err();
        assert_eq!(e.field, "reports[1].perturbation_id");
        let e = ThreatBatch::try_from(v1::ReportThreatRequest { worker_id: 0, reports: vec![] }).unwrap_err();
        assert_eq!(e.field, "worker_id");
    }
}
