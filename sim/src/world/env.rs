//! One simulated world: episode state as structure-of-arrays over the scene's objects.
//!
//! `reset(init)` places every object (controlled agents from their start, the rest from their
//! warped log); `step(actions)` moves the controlled agents with the bicycle model, replays the
//! others, then detects collisions, off-road and goals and pays the reward (paper Appendix A).
//! After warm-up neither allocates: buffers only grow to the largest scene seen.

use super::collision::{DynamicGrid, LaneCache, outside_drivable_cached, touches_edge};
use super::dynamics::{KinState, bicycle_step, decode_action_with};
use super::replay::{log_at, replay, warped_log_step};
use super::traffic::{Bodies, advance_along_log, nearest_leader, reactive_accel};
use crate::config::{Control, SimConfig, Traffic};
use crate::math::Obb;
use crate::perturb::EpisodeInit;
use crate::scene::{DT_S, EPISODE_END_STEP, EPISODE_START_STEP, ObjectLogs, ObjectType, Scene};
use std::sync::Arc;

/// Controlled steps in an episode (log steps 10 → 90).
pub const EPISODE_STEPS: usize = EPISODE_END_STEP - EPISODE_START_STEP;
/// Smallest distance scale of the goal-progress shaping, so an agent whose goal is (almost)
/// where it starts is not paid for centimetres.
pub const GOAL_PROGRESS_MIN_SCALE_M: f32 = 10.0;
/// A log whose last valid speed is below this ends stopped (`goal_stop_speed_mps`), m/s.
pub const LOG_STOPPED_SPEED_MPS: f32 = 0.5;
/// Objects every world reserves room for at construction.
pub const MIN_CAPACITY: usize = 128;
/// Up to this many objects, collision uses a brute-force bounding-circle broadphase (faster
/// than building a grid); above it, the spatial hash grid.
pub const BRUTE_FORCE_MAX_OBJECTS: usize = 48;
/// Marks an object that is not a controlled agent.
pub const NOT_AGENT: u32 = u32::MAX;

/// What a controlled agent hit at a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepEvents {
    /// Index of the object collided with (vehicle → d_veh, pedestrian/cyclist → d_obj).
    pub collided_with: Option<u32>,
    /// The agent's box touches a road edge, or its centre is beyond one (outside the drivable
    /// area, see [`super::collision::outside_drivable`]) (d_off).
    pub off_road: bool,
    /// The goal was reached (d_goal).
    pub goal: bool,
}

impl StepEvents {
    pub fn d_veh(&self, scene: &Scene) -> bool {
        self.collided_with.is_some_and(|j| scene.objects.kind[j as usize] == ObjectType::Vehicle)
    }
    pub fn d_obj(&self, scene: &Scene) -> bool {
        self.collided_with.is_some_and(|j| scene.objects.kind[j as usize] != ObjectType::Vehicle)
    }
}

/// A world: one scene being simulated.
#[derive(Debug)]
pub struct World {
    pub cfg: SimConfig,
    pub scene: Arc<Scene>,
    /// Episode step k (0 at t₀, [`EPISODE_STEPS`] at the end).
    pub step_idx: usize,
    // Per object.
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub heading: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub speed: Vec<f32>,
    pub present: Vec<bool>,
    /// Agent index of an object, or [`NOT_AGENT`].
    pub agent_of: Vec<u32>,
    /// Objects that overlapped the ego at t₀; ignored in its collision tests.
    pub ego_ignore: Vec<bool>,
    clock_dv: Vec<f32>,
    clock_shift_steps: Vec<f32>,
    /// Reactive traffic ([`super::traffic`]): each object's position τ on its log path, its
    /// speed, the acceleration chosen this step, whether it is on its path yet, and whether a
    /// leader holds it back this step.
    traffic_tau: Vec<f32>,
    traffic_v: Vec<f32>,
    traffic_acc: Vec<f32>,
    traffic_live: Vec<bool>,
    traffic_held: Vec<bool>,
    // Per controlled agent; agent 0 is always the ego.
    pub agents: Vec<u32>,
    /// Agents that replay their own log instead of acting (the "expert" policy). Cleared by
    /// `reset`; set it after reset.
    pub expert: Vec<bool>,
    /// The ego (agent 0) is driven along its logged path by IDM, as reactive traffic is
    /// ([`super::traffic`]), instead of by its action: the reference driver of the reachable
    /// goal (`perturb::reachable_goal`). Kept across `reset`.
    pub idm_ego: bool,
    /// Per agent: its goal (the ego's from the episode's init, which may have moved it).
    pub goal: Vec<[f32; 2]>,
    /// Per agent: the highest speed at which its goal counts (`goal_stop_speed_mps`; infinite
    /// where the rule is off or does not apply).
    pub goal_speed_cap: Vec<f32>,
    pub done: Vec<bool>,
    pub events: Vec<StepEvents>,
    pub reward: Vec<f32>,
    pub episode_return: Vec<f32>,
    /// Per agent: off-road at the last step (only such an agent can be beyond a road edge
    /// without touching one, so only it needs the drivable-area test).
    was_off_road: Vec<bool>,
    /// Per agent: has failed the TTC test this episode (`reward.ttc_first` is paid once).
    ttc_failed: Vec<bool>,
    /// Per agent: distance to the goal at the last step, and at t₀ (goal-progress shaping).
    goal_dist: Vec<f32>,
    goal_dist0: Vec<f32>,
    /// Per agent: lane segments around it for the drivable-area test.
    lane_cache: Vec<LaneCache>,
    grid: DynamicGrid,
    max_radius: f32,
}

impl World {
    /// A world for `init`, already reset.
    pub fn new(cfg: SimConfig, init: &EpisodeInit) -> World {
        let mut w = World {
            cfg,
            scene: Arc::clone(&init.scene),
            step_idx: 0,
            x: Vec::new(),
            y: Vec::new(),
            heading: Vec::new(),
            vx: Vec::new(),
            vy: Vec::new(),
            speed: Vec::new(),
            present: Vec::new(),
            agent_of: Vec::new(),
            ego_ignore: Vec::new(),
            clock_dv: Vec::new(),
            clock_shift_steps: Vec::new(),
            traffic_tau: Vec::new(),
            traffic_v: Vec::new(),
            traffic_acc: Vec::new(),
            traffic_live: Vec::new(),
            traffic_held: Vec::new(),
            agents: Vec::new(),
            expert: Vec::new(),
            idm_ego: false,
            goal: Vec::new(),
            goal_speed_cap: Vec::new(),
            done: Vec::new(),
            events: Vec::new(),
            reward: Vec::new(),
            episode_return: Vec::new(),
            was_off_road: Vec::new(),
            ttc_failed: Vec::new(),
            goal_dist: Vec::new(),
            goal_dist0: Vec::new(),
            lane_cache: Vec::new(),
            grid: DynamicGrid::default(),
            max_radius: 0.0,
        };
        w.reserve(MIN_CAPACITY);
        w.reset(init);
        w
    }

    pub fn num_agents(&self) -> usize {
        self.agents.len()
    }

    /// Agents among the first `slots` that are not done (those a step moves).
    pub fn live_agents(&self, slots: usize) -> usize {
        self.done.iter().take(slots).filter(|d| !**d).count()
    }

    /// The ego's object index.
    pub fn ego_obj(&self) -> usize {
        self.scene.sdc_idx
    }

    /// Box of object `j` at its current state (scaled by `collision_box_scale` when `scaled`).
    #[inline]
    pub fn obb(&self, j: usize, scaled: bool) -> Obb {
        let o = &self.scene.objects;
        let s = if scaled { self.cfg.collision_box_scale } else { 1.0 };
        Obb::new(self.x[j], self.y[j], self.heading[j], o.length[j] * s, o.width[j] * s)
    }

    /// The per-object f32 columns, for sizing them together.
    fn f32_columns(&mut self) -> [&mut Vec<f32>; 11] {
        [
            &mut self.traffic_tau,
            &mut self.traffic_v,
            &mut self.traffic_acc,
            &mut self.x,
            &mut self.y,
            &mut self.heading,
            &mut self.vx,
            &mut self.vy,
            &mut self.speed,
            &mut self.clock_dv,
            &mut self.clock_shift_steps,
        ]
    }

    /// Reserve room for scenes of up to `num_objects` objects, so later resets never allocate.
    pub fn reserve(&mut self, num_objects: usize) {
        for v in self.f32_columns() {
            v.reserve(num_objects.saturating_sub(v.len()));
        }
        for v in [
            &mut self.present,
            &mut self.ego_ignore,
            &mut self.expert,
            &mut self.done,
            &mut self.was_off_road,
            &mut self.ttc_failed,
            &mut self.traffic_live,
            &mut self.traffic_held,
        ] {
            v.reserve(num_objects.saturating_sub(v.len()));
        }
        self.agent_of.reserve(num_objects.saturating_sub(self.agent_of.len()));
        self.agents.reserve(num_objects.saturating_sub(self.agents.len()));
        self.events.reserve(num_objects.saturating_sub(self.events.len()));
        self.reward.reserve(num_objects.saturating_sub(self.reward.len()));
        self.episode_return.reserve(num_objects.saturating_sub(self.episode_return.len()));
        self.goal_dist.reserve(num_objects.saturating_sub(self.goal_dist.len()));
        self.goal_dist0.reserve(num_objects.saturating_sub(self.goal_dist0.len()));
        self.goal_speed_cap.reserve(num_objects.saturating_sub(self.goal_speed_cap.len()));
        self.grid.reserve(num_objects);
    }

    /// Start a new episode. Allocates only when the scene is larger than any reserved or seen.
    pub fn reset(&mut self, init: &EpisodeInit) {
        self.scene = Arc::clone(&init.scene);
        let scene = Arc::clone(&self.scene);
        let o = &scene.objects;
        let n = o.num_objects;
        for v in self.f32_columns() {
            v.clear();
            v.resize(n, 0.0);
        }
        self.present.clear();
        self.present.resize(n, false);
        self.ego_ignore.clear();
        self.ego_ignore.resize(n, false);
        self.agent_of.clear();
        self.agent_of.resize(n, NOT_AGENT);
        self.agents.clear();
        self.step_idx = 0;
        self.max_radius = 0.0;
        for j in 0..n {
            let (dv, dt_s) = init.perturbation.clock_of(j);
            self.clock_dv[j] = dv;
            self.clock_shift_steps[j] = dt_s / DT_S;
            let r = 0.5 * (o.length[j] * o.length[j] + o.width[j] * o.width[j]).sqrt();
            self.max_radius = self.max_radius.max(r);
        }
        // Agents: the ego first, then (all_vehicles) every controllable vehicle.
        self.agents.push(scene.sdc_idx as u32);
        if self.cfg.control == Control::AllVehicles {
            for j in 0..n {
                if j != scene.sdc_idx && scene.controllable(j) {
                    self.agents.push(j as u32);
                }
            }
        }
        for (a, &j) in self.agents.iter().enumerate() {
            self.agent_of[j as usize] = a as u32;
        }
        self.traffic_live.clear();
        self.traffic_live.resize(n, false);
        self.traffic_held.clear();
        self.traffic_held.resize(n, false);
        for j in 0..n {
            self.place_log_object(j, 0);
            if self.present[j] {
                self.traffic_live[j] = true;
                self.traffic_tau[j] = warped_log_step(0, self.clock_dv[j], self.clock_shift_steps[j]);
                self.traffic_v[j] = self.speed[j];
            }
        }
        // Controlled agents start from their (log) state at t₀; the ego from the perturbed start.
        for a in 0..self.agents.len() {
            let j = self.agents[a] as usize;
            if a == 0 {
                let e = init.ego;
                self.set_kin(j, KinState { x: e.x, y: e.y, heading: e.heading, speed: e.speed });
                self.present[j] = true;
            } else {
                let s = replay(o, j, 0, self.clock_dv[j], self.clock_shift_steps[j]);
                if let Some(s) = s {
                    let speed = (s.vx * s.vx + s.vy * s.vy).sqrt();
                    self.set_kin(j, KinState { x: s.x, y: s.y, heading: s.heading, speed });
                }
            }
        }
        // The feasible start (`perturb::start_conflict`): an object whose changed clock z puts
        // it where the ego could not stop for it at t₀, when on its logged clock it was not, is
        // not there yet; it waits at its entry point and enters through the spawn gate, as a
        // delayed object does. A conflict the log itself has (crossing traffic closing fast at
        // an intersection, a lead the ego is gaining on) is left alone: removing such objects
        // for any change of clock, however small, took away 0.75 of the 1.6 selected objects
        // per generated intersection under small random speed changes alone (issue #16 note).
        let e = self.agents[0] as usize;
        let (ego, ev) = (self.obb(e, false), [self.vx[e], self.vy[e]]);
        for j in 0..n {
            if self.agent_of[j] == NOT_AGENT
                && self.present[j]
                && (self.clock_dv[j] != 0.0 || self.clock_shift_steps[j] != 0.0)
                && crate::perturb::start_conflict(&ego, ev, &self.obb(j, false), [self.vx[j], self.vy[j]])
                && !replay(o, j, 0, 0.0, 0.0).is_some_and(|s| {
                    let logged = Obb::new(s.x, s.y, s.heading, o.length[j], o.width[j]);
                    crate::perturb::start_conflict(&ego, ev, &logged, [s.vx, s.vy])
                })
            {
                self.present[j] = false;
                self.traffic_live[j] = false;
                self.clock_shift_steps[j] += 1.0;
            }
        }
        let na = self.agents.len();
        self.done.clear();
        self.done.resize(na, false);
        self.expert.clear();
        self.expert.resize(na, false);
        self.events.clear();
        self.events.resize(na, StepEvents::default());
        self.reward.clear();
        self.reward.resize(na, 0.0);
        self.episode_return.clear();
        self.episode_return.resize(na, 0.0);
        self.was_off_road.clear();
        self.was_off_road.resize(na, false);
        self.ttc_failed.clear();
        self.ttc_failed.resize(na, false);
        self.goal_dist.clear();
        self.goal_dist0.clear();
        // Lane caches keep their room across episodes (new ones only for more agents).
        while self.lane_cache.len() < na {
            self.lane_cache.push(LaneCache::with_capacity());
        }
        for c in &mut self.lane_cache {
            c.invalidate();
        }
        self.goal.clear();
        self.goal_speed_cap.clear();
        for a in 0..na {
            let j = self.agents[a] as usize;
            self.goal.push(if a == 0 { init.ego_goal } else { [o.goal_x[j], o.goal_y[j]] });
            let own_goal = a != 0 || init.goal_moved_m == 0.0;
            let cap = self.cfg.goal_stop_speed_mps;
            let stops = cap > 0.0
                && own_goal
                && o.valid_span(j).is_some_and(|(_, last)| {
                    let i = ObjectLogs::at(j, last);
                    o.vx[i].hypot(o.vy[i]) < LOG_STOPPED_SPEED_MPS
                });
            self.goal_speed_cap.push(if stops { cap } else { f32::INFINITY });
        }
        for a in 0..na {
            let d = self.goal_distance(a);
            self.goal_dist.push(d);
            self.goal_dist0.push(d.max(GOAL_PROGRESS_MIN_SCALE_M));
        }
        for a in 1..na {
            if !self.present[self.agents[a] as usize] {
                self.done[a] = true;
            }
        }
        // Objects overlapping the ego at t₀ are ignored for it (NAVSIM does the same).
        let ego = scene.sdc_idx;
        let ego_box = self.obb(ego, true);
        for j in 0..n {
            if j != ego && self.present[j] && ego_box.intersects(&self.obb(j, true)) {
                self.ego_ignore[j] = true;
            }
        }
    }

    /// Distance from agent `a` to its goal.
    #[inline]
    fn goal_distance(&self, a: usize) -> f32 {
        let j = self.agents[a] as usize;
        let (dx, dy) = (self.goal[a][0] - self.x[j], self.goal[a][1] - self.y[j]);
        (dx * dx + dy * dy).sqrt()
    }

    #[inline]
    fn set_kin(&mut self, j: usize, s: KinState) {
        self.x[j] = s.x;
        self.y[j] = s.y;
        self.heading[j] = s.heading;
        self.speed[j] = s.speed;
        let (sn, cs) = s.heading.sin_cos();
        self.vx[j] = s.speed * cs;
        self.vy[j] = s.speed * sn;
    }

    #[inline]
    fn place_log_object(&mut self, j: usize, k: usize) {
        let mut state = replay(&self.scene.objects, j, k, self.clock_dv[j], self.clock_shift_steps[j]);
        if let Some(s) = &state
            && k > 0
            && !self.present[j]
            && (self.clock_dv[j] != 0.0 || self.clock_shift_steps[j] != 0.0)
            && self.entry_blocked(j, s)
        {
            // The spawn gate (`SimConfig::spawn_clearance_m`): wait a step at the entry point.
            self.clock_shift_steps[j] += 1.0;
            state = None;
        }
        match state {
            Some(s) => {
                self.x[j] = s.x;
                self.y[j] = s.y;
                self.heading[j] = s.heading;
                self.vx[j] = s.vx;
                self.vy[j] = s.vy;
                self.speed[j] = (s.vx * s.vx + s.vy * s.vy).sqrt();
                self.present[j] = true;
            }
            None => self.present[j] = false,
        }
    }

    /// Would object `j`, entering at `s`, come within the spawn gate's margin of a controlled
    /// agent still driving? The margin is `spawn_clearance_m` plus `spawn_headway_s` times the
    /// speed at which the two close in, on every side of `j`'s box.
    fn entry_blocked(&self, j: usize, s: &super::replay::ReplayState) -> bool {
        let o = &self.scene.objects;
        for a in 0..self.agents.len() {
            if self.done[a] {
                continue;
            }
            let e = self.agents[a] as usize;
            let (dx, dy) = (s.x - self.x[e], s.y - self.y[e]);
            let d = (dx * dx + dy * dy).sqrt().max(1e-6);
            let closing = (((self.vx[e] - s.vx) * dx + (self.vy[e] - s.vy) * dy) / d).max(0.0);
            let g = self.cfg.spawn_clearance_m + self.cfg.spawn_headway_s * closing;
            // Quick reject: farther apart than both bounding circles and the margin.
            let re = 0.5 * (o.length[e] * o.length[e] + o.width[e] * o.width[e]).sqrt();
            let rj = 0.5 * (o.length[j] * o.length[j] + o.width[j] * o.width[j]).sqrt();
            if d > re + rj + g * std::f32::consts::SQRT_2 {
                continue;
            }
            let grown = Obb::new(s.x, s.y, s.heading, o.length[j] + 2.0 * g, o.width[j] + 2.0 * g);
            if grown.intersects(&self.obb(e, false)) {
                return true;
            }
        }
        false
    }

    /// Load (and so bring into cache) what the next [`World::step`] reads first: the log frames
    /// of the replayed objects, the state columns, the object attributes and the ego's road-edge
    /// cells. Stepping many worlds one after another misses cache on each world's first touch of
    /// its (scene's) data; touching the next world's data while this one steps overlaps those
    /// misses with work. Returns a value to pass to `std::hint::black_box` so the loads stay.
    pub fn touch_next_step(&self) -> u32 {
        let o = &self.scene.objects;
        let n = o.num_objects;
        let k = self.step_idx + 1;
        let mut acc = 0u32;
        for j in 0..n {
            if self.agent_of[j] == NOT_AGENT {
                let tau = super::replay::warped_log_step(k, self.clock_dv[j], self.clock_shift_steps[j]);
                let i0 = (tau.max(0.0) as usize).min(crate::scene::LOG_STEPS - 1);
                acc = acc.wrapping_add(o.frame(j, i0).valid as u32);
            }
        }
        // One load per 64-byte line of each per-object column (16 f32 per line).
        for j in (0..n).step_by(16) {
            for v in [&self.x, &self.y, &self.heading, &self.vx, &self.vy, &self.speed, &o.length, &o.width] {
                acc = acc.wrapping_add(v[j].to_bits());
            }
            acc = acc.wrapping_add(o.goal_x[j].to_bits() ^ o.goal_y[j].to_bits());
        }
        for j in (0..n).step_by(64) {
            acc = acc.wrapping_add(self.present[j] as u32 + o.kind[j] as u32 + self.ego_ignore[j] as u32);
        }
        let map = &self.scene.map;
        if let Some(&ego) = self.agents.first() {
            let (x, y) = (self.x[ego as usize], self.y[ego as usize]);
            let g = &map.edge_grid;
            let (x0, y0, _, _) = g.cell_range(&[x, y, x, y]);
            let c = y0 * g.nx + x0;
            let lo = g.start[c] as usize;
            acc = acc.wrapping_add(lo as u32);
            if let Some(&e) = g.items.get(lo) {
                acc = acc.wrapping_add(map.edges[e as usize].0[0].to_bits());
            }
        }
        acc
    }

    /// Load what starting an episode of `init` reads first: the objects' attributes and first
    /// log frames, and the map's segment records around the ego's start (the first observation
    /// gathers them). A new episode's scene is cold; touching it as soon as it is known lets
    /// those misses overlap instead of following one another through the reset. Returns a
    /// value to pass to `std::hint::black_box` so the loads stay.
    pub fn touch_episode_start(init: &EpisodeInit) -> u32 {
        let o = &init.scene.objects;
        let n = o.num_objects;
        let mut acc = 0u32;
        // One load per 64-byte line (16 f32, 2 or more 24-byte records).
        for j in (0..n).step_by(16) {
            for v in [&o.length, &o.width, &o.goal_x, &o.goal_y] {
                acc = acc.wrapping_add(v[j].to_bits());
            }
        }
        for j in (0..n).step_by(64) {
            acc = acc.wrapping_add(o.kind[j] as u32);
        }
        for j in (0..n).step_by(2) {
            acc = acc.wrapping_add(o.frame(j, crate::scene::EPISODE_START_STEP).x.to_bits());
        }
        let map = &init.scene.map;
        let r = super::obs::FULL_GATHER_RADIUS_M;
        for span in map.segment_grid.row_spans(init.ego.x, init.ego.y, r) {
            for rec in map.segment_grid_records[span].iter().step_by(2) {
                acc = acc.wrapping_add(rec.id_kind);
            }
        }
        acc
    }

    /// Has the episode ended (the ego is done in `sdc` mode, every agent in `all_vehicles`
    /// mode, or time is up)?
    pub fn is_over(&self) -> bool {
        self.truncated() || self.terminated()
    }

    /// Ended by collision or goal of the controlled agents.
    pub fn terminated(&self) -> bool {
        match self.cfg.control {
            Control::Sdc => self.done[0],
            Control::AllVehicles => self.done.iter().all(|&d| d),
        }
    }

    /// Ended by the time limit.
    pub fn truncated(&self) -> bool {
        self.step_idx >= EPISODE_STEPS && !self.terminated()
    }

    /// Advance one step. `actions[a]` drives agent a; done agents ignore theirs.
    #[inline]
    pub fn step(&mut self, actions: &[u16]) {
        self.advance(actions);
        self.detect_events();
        self.pay_ttc_shaping();
        self.pay_timeout();
    }

    /// The time-out cost (`reward.timeout`, off by default): paid at the last step of the
    /// episode by every agent still driving then.
    pub fn pay_timeout(&mut self) {
        let w = self.cfg.reward.timeout;
        if w == 0.0 || self.step_idx < EPISODE_STEPS {
            return;
        }
        for a in 0..self.agents.len() {
            if !self.done[a] {
                self.reward[a] += w;
                self.episode_return[a] += w;
            }
        }
    }

    /// TTC shaping (`reward.ttc_violation`, `reward.ttc_first` and `reward.ttc_margin`, off
    /// by default): −`ttc_margin` for every agent that drove this step and fails the TTC test
    /// stretched to `ttc_margin_s`, and −w for
    /// every agent that drove this step and fails the TTC metric's test after it, the step
    /// that ended its episode included (the metric counts that step too: an ego that reaches
    /// its goal at speed, a few metres behind a stopped car, fails TTC there), and
    /// −`ttc_first` once, at its first such step of the episode.
    pub fn pay_ttc_shaping(&mut self) {
        let (w, first) = (self.cfg.reward.ttc_violation, self.cfg.reward.ttc_first);
        let (w_margin, margin_s) = (self.cfg.reward.ttc_margin, self.cfg.reward.ttc_margin_s);
        if w == 0.0 && first == 0.0 && w_margin == 0.0 {
            return;
        }
        for a in 0..self.agents.len() {
            // A done agent's events are cleared each step, so any event means it drove this one.
            let e = self.events[a];
            let drove = !self.done[a] || e.goal || e.off_road || e.collided_with.is_some();
            if w_margin != 0.0 && drove {
                // The stretched test tests a superset of the metric's projections: where it
                // finds nothing, the metric's test would not either.
                if !crate::metrics::ttc_hit_within(self, self.agents[a] as usize, margin_s) {
                    continue;
                }
                self.reward[a] -= w_margin;
                self.episode_return[a] -= w_margin;
            }
            if w == 0.0 && first == 0.0 {
                continue;
            }
            // With only `ttc_first`, an agent that has paid it owes nothing more: skip the test.
            let owes = w != 0.0 || !self.ttc_failed[a];
            if drove && owes && crate::metrics::ttc_hit(self, self.agents[a] as usize) {
                let pay = if self.ttc_failed[a] { w } else { w + first };
                self.ttc_failed[a] = true;
                self.reward[a] -= pay;
                self.episode_return[a] -= pay;
            }
        }
    }

    /// Phase 1 of a step: move controlled agents (bicycle) and replay logged objects.
    pub fn advance(&mut self, actions: &[u16]) {
        // Borrow the scene through its field (no Arc clone: its refcount is shared by every
        // env on the scene and would bounce between cores).
        let k = self.step_idx + 1;
        if self.idm_ego && !self.done[0] {
            self.advance_idm_ego(self.agents[0] as usize, k);
        }
        let o = &self.scene.objects;
        // 1. Controlled agents.
        for a in 0..self.agents.len() {
            self.reward[a] = 0.0;
            self.events[a] = StepEvents::default();
            if self.done[a] {
                continue;
            }
            let j = self.agents[a] as usize;
            if a == 0 && self.idm_ego {
                continue;
            }
            if self.expert[a] {
                // The expert replays the agent's own unperturbed log.
                match replay(o, j, k, 0.0, 0.0) {
                    Some(s) => {
                        self.x[j] = s.x;
                        self.y[j] = s.y;
                        self.heading[j] = s.heading;
                        self.vx[j] = s.vx;
                        self.vy[j] = s.vy;
                        self.speed[j] = (s.vx * s.vx + s.vy * s.vy).sqrt();
                    }
                    None => self.done[a] = true,
                }
                continue;
            }
            // The lowest bin brakes at `max_brake_mps2` (−4 on GPUDrive's grid).
            let (acc, steer) = decode_action_with(actions.get(a).copied().unwrap_or(0), self.cfg.max_brake_mps2);
            let w_acc = self.cfg.reward.accel;
            if w_acc != 0.0 {
                // The control cost of this step's action, paid with the step's other rewards.
                let c = -w_acc * (acc / super::dynamics::MAX_ACCEL_MPS2).powi(2);
                self.reward[a] = c;
                self.episode_return[a] += c;
            }
            let mut s = KinState { x: self.x[j], y: self.y[j], heading: self.heading[j], speed: self.speed[j] };
            bicycle_step(&mut s, acc, steer, o.length[j]);
            let (sn, cs) = s.heading.sin_cos();
            self.x[j] = s.x;
            self.y[j] = s.y;
            self.heading[j] = s.heading;
            self.speed[j] = s.speed;
            self.vx[j] = s.speed * cs;
            self.vy[j] = s.speed * sn;
        }
        // 2. Logged objects on their warped clocks, or along their logged paths (reactive).
        match self.cfg.traffic {
            Traffic::Log => {
                for j in 0..self.scene.objects.num_objects {
                    if self.agent_of[j] == NOT_AGENT {
                        self.place_log_object(j, k);
                    }
                }
            }
            Traffic::Reactive => self.advance_reactive(k),
        }
        self.step_idx = k;
    }

    /// The IDM ego ([`World::idm_ego`]) to episode step `k`: it tracks its log's speed along its
    /// logged path and brakes for whatever is ahead, exactly as a reactive object on its logged
    /// clock does (the state at k − 1 decides), never running ahead of its log.
    fn advance_idm_ego(&mut self, j: usize, k: usize) {
        let o = &self.scene.objects;
        let lead = nearest_leader(
            &Bodies {
                x: &self.x,
                y: &self.y,
                heading: &self.heading,
                vx: &self.vx,
                vy: &self.vy,
                present: &self.present,
                length: &o.length,
                width: &o.width,
            },
            j,
        );
        let v0 = match replay(o, j, k, 0.0, 0.0) {
            Some(s) => (s.vx * s.vx + s.vy * s.vy).sqrt(),
            None => 0.0,
        };
        let (a, _) = reactive_accel(self.traffic_v[j], v0, lead, DT_S);
        if !self.move_along_log(j, a, warped_log_step(k, 0.0, 0.0)) {
            self.done[0] = true;
        }
    }

    /// The IDM ego's position τ on its logged path (log steps); meaningful with [`World::idm_ego`].
    pub fn idm_ego_tau(&self) -> f32 {
        self.traffic_tau[self.agents[0] as usize]
    }

    /// Reactive traffic to episode step `k` ([`super::traffic`]): every object's acceleration
    /// is chosen from the state at k − 1 (the agents already moved), then all move.
    fn advance_reactive(&mut self, k: usize) {
        let n = self.scene.objects.num_objects;
        {
            let o = &self.scene.objects;
            let bodies = Bodies {
                x: &self.x,
                y: &self.y,
                heading: &self.heading,
                vx: &self.vx,
                vy: &self.vy,
                present: &self.present,
                length: &o.length,
                width: &o.width,
            };
            for j in 0..n {
                if self.agent_of[j] != NOT_AGENT || !self.traffic_live[j] {
                    continue;
                }
                let (dv, shift) = (self.clock_dv[j], self.clock_shift_steps[j]);
                // Desired speed: the log's at the nominal clock, else at the object's place.
                let v0 = match replay(o, j, k, dv, shift) {
                    Some(s) => (s.vx * s.vx + s.vy * s.vy).sqrt(),
                    None => {
                        log_at(o, j, self.traffic_tau[j], 1.0 + dv).map_or(0.0, |s| (s.vx * s.vx + s.vy * s.vy).sqrt())
                    }
                };
                let (a, held) = reactive_accel(self.traffic_v[j], v0, nearest_leader(&bodies, j), DT_S);
                self.traffic_acc[j] = a;
                self.traffic_held[j] = held;
            }
        }
        for j in 0..n {
            if self.agent_of[j] != NOT_AGENT {
                continue;
            }
            let (dv, shift) = (self.clock_dv[j], self.clock_shift_steps[j]);
            let tau_nom = warped_log_step(k, dv, shift);
            if !self.traffic_live[j] {
                // Not on its path yet (spawn shift, late log) or off it (path ended): the log clock.
                self.place_log_object(j, k);
                if self.present[j] {
                    self.traffic_live[j] = true;
                    self.traffic_tau[j] = tau_nom;
                    self.traffic_v[j] = self.speed[j];
                }
                continue;
            }
            let held = self.traffic_held[j];
            let in_step = self.traffic_tau[j] >= warped_log_step(k - 1, dv, shift) - 1e-4;
            if in_step && !held {
                // In step with its log and nothing in the way: exactly log replay.
                self.place_log_object(j, k);
                if self.present[j] {
                    self.traffic_tau[j] = tau_nom;
                    self.traffic_v[j] = self.speed[j];
                } else {
                    self.traffic_live[j] = false;
                }
                continue;
            }
            if !self.move_along_log(j, self.traffic_acc[j], tau_nom) {
                self.present[j] = false;
                self.traffic_live[j] = false;
            }
        }
    }

    /// Move object `j` along its logged path for one step at acceleration `a` from its speed
    /// `traffic_v`, never past log position `tau_nom`. False when its path ended (it is left
    /// where it was).
    fn move_along_log(&mut self, j: usize, a: f32, tau_nom: f32) -> bool {
        let v = self.traffic_v[j];
        let v1 = (v + a * DT_S).max(0.0);
        // Mean speed over the step, integrated only up to a stop.
        let v_mid = if v + a * DT_S >= 0.0 { 0.5 * (v + v1) } else { 0.5 * v * (v / -a) / DT_S };
        let adv = advance_along_log(&self.scene.objects, j, self.traffic_tau[j], v_mid * DT_S, tau_nom);
        let state = if adv.ended { None } else { log_at(&self.scene.objects, j, adv.tau, 1.0) };
        let Some(s) = state else { return false };
        let (sn, cs) = s.heading.sin_cos();
        self.x[j] = s.x;
        self.y[j] = s.y;
        self.heading[j] = s.heading;
        self.speed[j] = v1;
        self.vx[j] = v1 * cs;
        self.vy[j] = v1 * sn;
        self.traffic_tau[j] = adv.tau;
        self.traffic_v[j] = v1;
        true
    }

    /// Phase 2 of a step: collisions (grid broadphase + parry2d), off-road, goal, reward, and
    /// removal of agents whose episode ended.
    pub fn detect_events(&mut self) {
        let scene = &*self.scene;
        let o = &scene.objects;
        // Broadphase: a brute-force bounding-circle pass for small scenes, the spatial hash
        // grid once there are many objects.
        let use_grid = o.num_objects > BRUTE_FORCE_MAX_OBJECTS;
        if use_grid {
            self.grid.rebuild(&self.x, &self.y, &self.present);
        }
        let rw = self.cfg.reward;
        for a in 0..self.agents.len() {
            if self.done[a] {
                continue;
            }
            let j = self.agents[a] as usize;
            let me = self.obb(j, true);
            let reach = me.radius() + self.max_radius * self.cfg.collision_box_scale;
            let mut hit: Option<u32> = None;
            let is_ego = a == 0;
            let (present, ignore) = (&self.present, &self.ego_ignore);
            let (xs, ys, hs) = (&self.x, &self.y, &self.heading);
            let scale = self.cfg.collision_box_scale;
            let mut test = |i: usize| {
                if hit.is_some() || i == j || !present[i] || (is_ego && ignore[i]) {
                    return;
                }
                let other = Obb::new(xs[i], ys[i], hs[i], o.length[i] * scale, o.width[i] * scale);
                if me.intersects(&other) {
                    hit = Some(i as u32);
                }
            };
            if use_grid {
                self.grid.for_each_near(me.cx, me.cy, reach, test);
            } else {
                for i in 0..o.num_objects {
                    test(i);
                }
            }
            // Off-road: the box touches a road edge, or the agent is beyond one. Getting beyond
            // an edge means touching it first, so the drivable-area test runs only for agents
            // that were off-road at the last step (it ends their off-road run once they are back).
            let off_road = touches_edge(&scene.map, &self.obb(j, false))
                || (self.was_off_road[a]
                    && outside_drivable_cached(&scene.map, [self.x[j], self.y[j]], &mut self.lane_cache[a]));
            self.was_off_road[a] = off_road;
            let (gx, gy) = (self.goal[a][0] - self.x[j], self.goal[a][1] - self.y[j]);
            let goal = hit.is_none()
                && gx * gx + gy * gy < self.cfg.goal_radius_m * self.cfg.goal_radius_m
                && self.speed[j] <= self.goal_speed_cap[a];
            let mut r = rw.per_step;
            if hit.is_some() {
                r += rw.collision;
            }
            if off_road {
                r += rw.off_road;
            }
            if goal {
                r += rw.goal;
            }
            if rw.goal_progress != 0.0 {
                let d = (gx * gx + gy * gy).sqrt();
                r += rw.goal_progress * (self.goal_dist[a] - d) / self.goal_dist0[a];
                self.goal_dist[a] = d;
            }
            self.events[a] = StepEvents { collided_with: hit, off_road, goal };
            // `advance` set the reward to this step's control cost (0 without one).
            self.reward[a] += r;
            self.episode_return[a] += r;
        }
        // 4. Collided or arrived agents are removed and their episode ends.
        for a in 0..self.agents.len() {
            let ev = self.events[a];
            if !self.done[a]
                && (ev.collided_with.is_some() || ev.goal || (self.cfg.offroad_ends_episode && ev.off_road))
            {
                self.done[a] = true;
                self.present[self.agents[a] as usize] = false;
                if rw.offroad_pays_rest && ev.off_road && ev.collided_with.is_none() && !ev.goal {
                    // Steps k+1..=EPISODE_STEPS are no longer driven; the limit would have
                    // ended the episode with the time-out cost.
                    let rest = rw.per_step * EPISODE_STEPS.saturating_sub(self.step_idx) as f32 + rw.timeout;
                    self.reward[a] += rest;
                    self.episode_return[a] += rest;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RewardConfig;
    use crate::perturb::{Perturbation, apply};
    use crate::testkit::{Car, compile, straight_road};
    use crate::world::dynamics::encode_action;

    /// Ego alone on a straight road at 10 m/s; its goal is 80 m ahead (log step 10 → 90).
    fn run(reward: RewardConfig, accel: f32) -> (f32, bool, usize) {
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let cfg = SimConfig { reward, ..SimConfig::default() };
        let mut w = World::new(cfg, &apply(&scene, &Perturbation::ZERO).unwrap());
        let a = encode_action(accel, 0.0);
        let mut goal = false;
        while !w.is_over() {
            w.step(&[a]);
            goal |= w.events[0].goal;
        }
        (w.episode_return[0], goal, w.step_idx)
    }

    #[test]
    fn goal_progress_shaping_is_a_potential_difference() {
        let sparse = RewardConfig::default();
        let shaped = RewardConfig { goal_progress: 2.0, ..sparse };
        // Holding 10 m/s: at step 79 the ego is 79 m along, 1 m from the goal, which ends the
        // episode. Sparse: the goal reward alone. Shaped: + 2 · (80 − 1)/80 on top.
        let (r0, g0, k0) = run(sparse, 0.0);
        assert!(g0 && k0 == 79, "goal {g0} at step {k0}");
        assert_eq!(r0, 0.5);
        let (r1, g1, k1) = run(shaped, 0.0);
        assert!(g1 && k1 == 79);
        assert!((r1 - (0.5 + 2.0 * 79.0 / 80.0)).abs() < 1e-3, "{r1}");
        // Braking at 4 m/s² from 10 m/s stops after 12.5 m (the bicycle model integrates the
        // mean speed exactly): no goal, shaping 2 · 12.5/80.
        let (r2, g2, _) = run(shaped, -4.0);
        assert!(!g2);
        assert!((r2 - 2.0 * 12.5 / 80.0).abs() < 1e-3, "{r2}");
    }

    #[test]
    fn the_timeout_cost_is_paid_once_by_an_ego_that_runs_out_of_time() {
        let cost = RewardConfig { timeout: -1.0, ..RewardConfig::default() };
        // Braking to a stop after 12.5 m: the episode runs its 80 steps, and the last one pays.
        let (r, g, k) = run(cost, -4.0);
        assert!(!g && k == EPISODE_STEPS, "goal {g} at step {k}");
        assert_eq!(r, -1.0);
        // Holding 10 m/s the goal ends the episode at step 79: nothing to pay.
        let (r, g, k) = run(cost, 0.0);
        assert!(g && k == 79);
        assert_eq!(r, 0.5);
    }

    #[test]
    fn the_acceleration_cost_is_paid_on_every_step_driven() {
        let cost = RewardConfig { accel: 0.02, ..RewardConfig::default() };
        // Holding 10 m/s (the 0 m/s² bin) costs nothing: the goal at step 79, +0.5.
        let (r, g, k) = run(cost, 0.0);
        assert!(g && k == 79);
        assert_eq!(r, 0.5);
        // Braking at 4 m/s² (the full scale) from 10 m/s stops after 12.5 m and runs out the
        // 80 steps: 0.02 · (4/4)² = 0.02 on each, whether moving or stopped.
        let (r, g, k) = run(cost, -4.0);
        assert!(!g && k == EPISODE_STEPS);
        assert!((r + 0.02 * 80.0).abs() < 1e-5, "{r}");
        // The 4/3 m/s² bin pays 0.02 · (1/3)² a step, until the goal ends the episode.
        let (r, g, k) = run(cost, 4.0 / 3.0);
        assert!(g && k < 79, "goal {g} at step {k}");
        assert!((r - (0.5 - 0.02 / 9.0 * k as f32)).abs() < 1e-5, "{r} at step {k}");
    }

    /// Ego alone at 10 m/s on a 5.5 m road, steering hard left from the start: off-road ends
    /// its episode. Returns (return, step it ended, off-road).
    fn drive_off(reward: RewardConfig) -> (f32, usize, bool) {
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let cfg = SimConfig { reward, offroad_ends_episode: true, ..SimConfig::default() };
        let mut w = World::new(cfg, &apply(&scene, &Perturbation::ZERO).unwrap());
        let left = encode_action(0.0, 0.6);
        let mut off = false;
        while !w.is_over() {
            w.step(&[left]);
            off |= w.events[0].off_road;
        }
        (w.episode_return[0], w.step_idx, off)
    }

    #[test]
    fn an_episode_ended_off_road_pays_the_rest_of_its_time() {
        let base = RewardConfig { per_step: -0.02, timeout: -1.0, ..RewardConfig::default() };
        let (r0, k, off) = drive_off(base);
        assert!(off && k < 20, "off-road {off} at step {k}");
        // Without the option: k steps of the time cost and the off-road cost once.
        assert!((r0 - (-0.02 * k as f32 - 0.75)).abs() < 1e-5, "{r0}");
        // With it: the 80 − k steps not driven and the time-out cost on top, so the return is
        // that of driving on the road until the limit (80 steps, time-out), less 0.75.
        let (r1, k1, _) = drive_off(RewardConfig { offroad_pays_rest: true, ..base });
        assert_eq!(k1, k);
        assert!((r1 - (-0.02 * 80.0 - 1.0 - 0.75)).abs() < 1e-4, "{r1}");
        // An ego that arrives pays nothing more (it never went off-road).
        let (r2, g2, _) = run(RewardConfig { offroad_pays_rest: true, ..base }, 0.0);
        assert!(g2 && (r2 - (0.5 - 0.02 * 79.0)).abs() < 1e-5, "{r2}");
    }

    #[test]
    fn per_step_cost_is_paid_every_step_driven() {
        // Holding 10 m/s the goal ends the episode at step 79; accelerating at 1 m/s² it comes
        // sooner, and the time cost makes that pay.
        let cost = RewardConfig { per_step: -0.01, ..RewardConfig::default() };
        let (r, g, k) = run(cost, 0.0);
        assert!(g && k == 79);
        assert!((r - (0.5 - 0.01 * 79.0)).abs() < 1e-5, "{r}");
        let (r_fast, g_fast, k_fast) = run(cost, 1.0);
        assert!(g_fast && k_fast < 79, "goal {g_fast} at step {k_fast}");
        assert!((r_fast - (0.5 - 0.01 * k_fast as f32)).abs() < 1e-5 && r_fast > r, "{r_fast} vs {r}");
        // Off, the return does not depend on the pace.
        assert_eq!(run(RewardConfig::default(), 1.0).0, run(RewardConfig::default(), 0.0).0);
    }

    /// The ego brakes to a stop at 4 m/s² from 10 m/s; a follower 15 m behind logs 10 m/s.
    /// Returns (the ego was hit, the follower's final bumper gap to the ego in m).
    fn stopped_ego_with_follower(traffic: Traffic) -> (bool, f32) {
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(-15.0, 0.0, 10.0)], 5.5));
        let cfg = SimConfig { traffic, ..SimConfig::default() };
        let mut w = World::new(cfg, &apply(&scene, &Perturbation::ZERO).unwrap());
        let brake = encode_action(-4.0, 0.0);
        let mut hit = false;
        while !w.is_over() {
            w.step(&[brake]);
            hit |= w.events[0].collided_with.is_some();
        }
        (hit, w.x[0] - w.x[1] - 4.5)
    }

    /// First episode step at which object 1 is present, with the ego holding its log speed.
    fn first_present(cars: &[Car], z: &Perturbation, cfg: SimConfig) -> (Option<usize>, f32) {
        let scene = compile(&straight_road(cars, 5.5));
        let mut w = World::new(cfg, &apply(&scene, z).unwrap());
        let keep = encode_action(0.0, 0.0);
        while !w.is_over() {
            w.step(&[keep]);
            if w.present[1] {
                return (Some(w.step_idx), w.x[1]);
            }
        }
        (None, f32::NAN)
    }

    fn delayed(dt_s: f32) -> Perturbation {
        Perturbation::new(&[crate::perturb::ObjectPerturbation { obj: 1, dv: 0.0, dt_s }], Default::default()).unwrap()
    }

    #[test]
    fn spawn_gate_holds_a_delayed_lead_until_the_ego_is_clear() {
        // Ego at x = 10 m at t₀, lead at 40 m, both 10 m/s, their logs from step 0 (1 s before
        // t₀: the lead at x = 30). Delayed 3 s, past that second of history, the lead's clock
        // reaches its log's first frame at step 20, at x = 30, exactly where the ego then is.
        // Same speeds: no closing, so the margin is the 2 m clearance; the grown lead box
        // (4.5 + 2·2 m long) clears the ego's (4.5 m) once x_ego − 30 > 4.25 + 2.25 = 6.5, i.e.
        // 10 + k > 36.5: k = 27. It enters where its log starts.
        let cars = [Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 10.0)];
        let scene = compile(&straight_road(&cars, 5.5));
        let x_log0 = scene.objects.frame(1, 0).x;
        for traffic in [Traffic::Log, Traffic::Reactive] {
            // By default the margin is the 50 m observation radius: the lead waits until the
            // ego is 50 + 4.5 m past its entry point, 10 + k > 84.5: k = 75.
            let default = SimConfig { traffic, ..SimConfig::default() };
            assert_eq!(first_present(&cars, &delayed(3.0), default).0, Some(75), "{traffic:?}");
            let cfg = SimConfig { spawn_clearance_m: 2.0, ..default };
            let (k, x) = first_present(&cars, &delayed(3.0), cfg);
            assert_eq!(k, Some(27), "{traffic:?}");
            assert_eq!(x, x_log0, "{traffic:?}");
            // With no margin only an overlap holds it: 10 + k − 30 > 4.5, k = 25.
            let off = SimConfig { spawn_clearance_m: 0.0, spawn_headway_s: 0.0, ..cfg };
            assert_eq!(first_present(&cars, &delayed(3.0), off).0, Some(25), "{traffic:?}");
        }
        // Objects on their logged clocks are never held: unperturbed, the lead is there at t₀.
        assert_eq!(first_present(&cars, &Perturbation::ZERO, SimConfig::default()).0, Some(1));
    }

    #[test]
    fn an_object_moved_onto_the_ego_at_t0_waits() {
        // Ego at x = 10 m at t₀ (10 m/s); a follower at x = −5 (15 m/s). Its clock advanced by
        // 1 s puts it at log step 20, x = −20 + 30 = 10: on the ego. It is not there at t₀; it
        // waits at that entry point and enters through the spawn gate (with no clearance: once
        // the ego, at 10 + k, is a box length clear of x = 10, k = 5). Unperturbed it is there at
        // t₀. An advance of 0.5 s puts it at x = 2.5, 7.5 m behind, closing at 5 m/s: margin
        // 1 + 0.5 + 25/6 = 5.67 m against a box gap of 3 m: held; 0.2 s puts it at −2, 12 m
        // behind, a gap of 7.5 m: there.
        let cars = [Car::at(0.0, 0.0, 10.0), Car::at(-20.0, 0.0, 15.0)];
        let scene = compile(&straight_road(&cars, 5.5));
        let w = |z: &Perturbation| World::new(SimConfig::default(), &apply(&scene, z).unwrap());
        assert!(w(&Perturbation::ZERO).present[1]);
        assert!(!w(&delayed(-1.0)).present[1]);
        assert!(!w(&delayed(-0.5)).present[1]);
        assert!(w(&delayed(-0.2)).present[1]);
        let off = SimConfig { spawn_clearance_m: 0.0, spawn_headway_s: 0.0, ..SimConfig::default() };
        let (k, _) = first_present(&cars, &delayed(-1.0), off);
        assert_eq!(k, Some(5));
    }

    #[test]
    fn a_conflict_the_log_already_has_is_no_reason_to_remove_an_object() {
        // Ego at x = 10 m at t₀ (20 m/s) gaining on a slow lead at x = 25 (5 m/s): a box gap
        // of 10.5 m against a stopping margin of 1 + 1.5 + 15²/6 = 40 m, in the log itself. A
        // 1% speed change on the lead (same place at t₀) keeps it there; the feasible start
        // removes only conflicts that the changed clock creates (see the test above).
        let cars = [Car::at(-10.0, 0.0, 20.0), Car::at(20.0, 0.0, 5.0)];
        let scene = compile(&straight_road(&cars, 5.5));
        let nudged = Perturbation::new(
            &[crate::perturb::ObjectPerturbation { obj: 1, dv: 0.01, dt_s: 0.0 }],
            Default::default(),
        )
        .unwrap();
        let w = World::new(SimConfig::default(), &apply(&scene, &nudged).unwrap());
        assert!(w.present[1], "the slow lead stays");
        assert_eq!(w.x[1], World::new(SimConfig::default(), &apply(&scene, &Perturbation::ZERO).unwrap()).x[1]);
    }

    #[test]
    fn spawn_gate_margin_grows_with_the_closing_speed() {
        // Ego 20 m/s from x = 20 m at t₀; a slower lead (10 m/s) whose log starts at x = 40 m
        // (step 0, 1 s before t₀), delayed 1.5 s: its clock reaches that first frame at step 5,
        // when the ego is at 30, 10 m behind the entry point, closing at 10 m/s. With the 2 s
        // headway the margin is 2 + 2·10 = 22 m and it is held; the ego drives past, and the
        // lead enters once the ego is 6.5 m beyond it (no closing then): 20 + 2k > 46.5,
        // k = 14. Without the headway term the 2 m margin (6.5 m centre to centre) lets it in at
        // step 5.
        let cars = [Car::at(0.0, 0.0, 20.0), Car::at(40.0, 0.0, 10.0)];
        let cfg = SimConfig { spawn_clearance_m: 2.0, ..SimConfig::default() };
        assert_eq!(first_present(&cars, &delayed(1.5), cfg).0, Some(14));
        let no_headway = SimConfig { spawn_headway_s: 0.0, ..cfg };
        assert_eq!(first_present(&cars, &delayed(1.5), no_headway).0, Some(5));
    }

    #[test]
    fn log_followers_rear_end_a_stopped_ego_and_reactive_ones_do_not() {
        let (hit_log, _) = stopped_ego_with_follower(Traffic::Log);
        assert!(hit_log, "log replay drives through the stopped ego");
        let (hit_reactive, gap) = stopped_ego_with_follower(Traffic::Reactive);
        assert!(!hit_reactive, "the reactive follower brakes for the ego");
        // IDM holds it about s₀ = 2 m behind (it stops a little past s₀ from the braking).
        assert!(gap > 0.5 && gap < 4.0, "final gap {gap} m");
    }

    #[test]
    fn reactive_traffic_with_nothing_in_the_way_is_the_log() {
        // The ego keeps ahead at the log's speed: every object replays its log exactly.
        let scene = compile(&straight_road(
            &[Car::at(0.0, 0.0, 10.0), Car::at(-30.0, 0.0, 10.0), Car::at(10.0, 3.5, 12.0)],
            5.5,
        ));
        let init = apply(&scene, &Perturbation::ZERO).unwrap();
        let mut a = World::new(SimConfig::default(), &init);
        let mut b = World::new(SimConfig { traffic: Traffic::Reactive, ..SimConfig::default() }, &init);
        let keep = encode_action(0.0, 0.0);
        while !a.is_over() {
            a.step(&[keep]);
            b.step(&[keep]);
            assert_eq!((&a.x, &a.y, &a.vx, &a.present), (&b.x, &b.y, &b.vx, &b.present), "step {}", a.step_idx);
        }
    }

    #[test]
    fn reactive_objects_keep_their_perturbations() {
        // δv = +0.5 on the lone follower far behind: it tracks 15 m/s; δt = 2 s, past its log's
        // 1 s of history, keeps it absent until its clock τ = 10 + (k − 20)·1.5 reaches the
        // log's first frame (τ ≥ 0 from k = 13⅓), as in log replay.
        use crate::perturb::ObjectPerturbation;
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(-200.0, 0.0, 10.0)], 5.5));
        let z = Perturbation::new(&[ObjectPerturbation { obj: 1, dv: 0.5, dt_s: 2.0 }], Default::default()).unwrap();
        let init = apply(&scene, &z).unwrap();
        let mut w = World::new(SimConfig { traffic: Traffic::Reactive, ..SimConfig::default() }, &init);
        let keep = encode_action(0.0, 0.0);
        for k in 1..=20 {
            w.step(&[keep]);
            assert_eq!(w.present[1], k >= 14, "step {k}");
        }
        assert!((w.speed[1] - 15.0).abs() < 1e-4, "{}", w.speed[1]);
    }

    #[test]
    fn offroad_can_end_the_episode() {
        // The ego steers hard left off a narrow road: with `offroad_ends_episode` its episode
        // ends at the first off-road step, paying −0.75 once.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 3.0));
        let cfg = SimConfig { offroad_ends_episode: true, ..SimConfig::default() };
        let mut w = World::new(cfg, &apply(&scene, &Perturbation::ZERO).unwrap());
        let left = encode_action(0.0, 0.6);
        let mut off_steps = 0;
        while !w.is_over() {
            w.step(&[left]);
            off_steps += w.events[0].off_road as usize;
        }
        assert_eq!(off_steps, 1);
        assert!(w.terminated() && !w.truncated());
        assert_eq!(w.episode_return[0], -0.75);
    }

    #[test]
    fn ttc_shaping_pays_per_violating_step() {
        // Ego at 10 m/s coasting into a car at 1 m/s, 20 m apart at log step 0: at the episode's
        // start (log step 10) a 6.5 m gap closing at 9 m/s, under the 0.9 s · 9 m/s = 8.1 m at
        // which the TTC test fails. It fails on every step until the collision at step 8, that
        // step included (the metric counts it), and each such step pays −0.1; the first pays
        // −1.0 more with `ttc_first`.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(20.0, 0.0, 1.0)], 5.5));
        let shaped = RewardConfig { ttc_violation: 0.1, ..RewardConfig::default() };
        let once = RewardConfig { ttc_first: 1.0, ..shaped };
        let mut plain = World::new(SimConfig::default(), &apply(&scene, &Perturbation::ZERO).unwrap());
        let mut w = World::new(
            SimConfig { reward: shaped, ..SimConfig::default() },
            &apply(&scene, &Perturbation::ZERO).unwrap(),
        );
        let mut w1 = World::new(
            SimConfig { reward: once, ..SimConfig::default() },
            &apply(&scene, &Perturbation::ZERO).unwrap(),
        );
        let keep = encode_action(0.0, 0.0);
        let (mut violations, mut last_paid) = (0, false);
        while !w.is_over() {
            let drove = !w.done[0];
            w.step(&[keep]);
            w1.step(&[keep]);
            plain.step(&[keep]);
            if drove {
                last_paid = crate::metrics::ttc_hit(&w, 0);
                violations += last_paid as usize;
            }
        }
        assert!(w.events[0].collided_with.is_some() && last_paid, "the collision step fails TTC and pays");
        assert!((8..=11).contains(&violations), "{violations} violating steps");
        let diff = plain.episode_return[0] - w.episode_return[0];
        assert!((diff - 0.1 * violations as f32).abs() < 1e-5, "{diff} for {violations}");
        let diff1 = plain.episode_return[0] - w1.episode_return[0];
        assert!((diff1 - (1.0 + 0.1 * violations as f32)).abs() < 1e-5, "{diff1} for {violations}, once");
        // Alone on the road: nothing to pay.
        let lone = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5));
        let mut w = World::new(
            SimConfig { reward: shaped, ..SimConfig::default() },
            &apply(&lone, &Perturbation::ZERO).unwrap(),
        );
        while !w.is_over() {
            w.step(&[keep]);
        }
        assert_eq!(w.episode_return[0], 0.5, "the goal only");
    }

    #[test]
    fn ttc_margin_prices_the_approach_before_the_metric_fails() {
        // Ego at 10 m/s coasting into a car at 1 m/s (4.5 m boxes): at the episode's start (log
        // step 10) the ego is at x = 10 m and the car at 31 m, a 16.5 m gap closing at 9 m/s,
        // 16.5 − 0.9k after step k. The metric's test (0.9 s) fails once the gap is under
        // 8.1 m, from step 10 (7.5 m); stretched to 1.5 s it fails under 13.5 m, from step 4
        // (12.9 m); both until the collision at step 19 (gap −0.6 m), that step included:
        // 16 steps against 10. Each pays −0.05 on top of `ttc_violation`'s −0.1.
        let scene = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(30.0, 0.0, 1.0)], 5.5));
        let base = RewardConfig { ttc_violation: 0.1, ..RewardConfig::default() };
        let margin = RewardConfig { ttc_margin: 0.05, ttc_margin_s: 1.5, ..base };
        let world = |rw| {
            World::new(SimConfig { reward: rw, ..SimConfig::default() }, &apply(&scene, &Perturbation::ZERO).unwrap())
        };
        let (mut w0, mut w) = (world(base), world(margin));
        let keep = encode_action(0.0, 0.0);
        let (mut margin_steps, mut metric_steps, mut first_margin) = (0, 0, None);
        while !w.is_over() {
            let drove = !w.done[0];
            w0.step(&[keep]);
            w.step(&[keep]);
            if drove {
                let (m, t) = (crate::metrics::ttc_hit_within(&w, 0, 1.5), crate::metrics::ttc_hit(&w, 0));
                assert!(m || !t, "step {}: the metric's test fails where the stretched one passes", w.step_idx);
                if m && first_margin.is_none() {
                    first_margin = Some(w.step_idx);
                }
                margin_steps += m as usize;
                metric_steps += t as usize;
            }
        }
        assert!(w.events[0].collided_with.is_some() && w.step_idx == 19, "collision at step {}", w.step_idx);
        assert_eq!(first_margin, Some(4), "the stretched test first fails at step 4");
        assert_eq!((margin_steps, metric_steps), (16, 10), "steps 4..=19 and 10..=19");
        let diff = w0.episode_return[0] - w.episode_return[0];
        assert!((diff - 0.05 * 16.0).abs() < 1e-5, "{diff}");
        // Following 3.5 m behind a car at its own speed never closes: nothing to pay, the goal
        // alone.
        let follow = compile(&straight_road(&[Car::at(0.0, 0.0, 10.0), Car::at(8.0, 0.0, 10.0)], 5.5));
        let mut w = World::new(
            SimConfig { reward: margin, ..SimConfig::default() },
            &apply(&follow, &Perturbation::ZERO).unwrap(),
        );
        while !w.is_over() {
            w.step(&[keep]);
        }
        assert_eq!(w.episode_return[0], 0.5, "the goal only");
    }

    #[test]
    fn the_ttc_margin_horizon_is_checked() {
        for h in [0.5, 3.5, f32::NAN] {
            let c = SimConfig {
                reward: RewardConfig { ttc_margin_s: h, ..RewardConfig::default() },
                ..SimConfig::default()
            };
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("reward.ttc_margin_s must be in [0.9, 3]"), "{e}");
        }
    }

    /// Drive a scene's ego: hold the speed, but brake at −4 m/s² down to 2 m/s once the goal
    /// is nearer than `brake_at_m`. The episode's goal flag, and the speed at its last step.
    fn drive_to_goal(cfg: SimConfig, init: &EpisodeInit, brake_at_m: f32) -> (bool, f32) {
        let mut w = World::new(cfg, init);
        let (keep, brake) = (encode_action(0.0, 0.0), encode_action(-4.0, 0.0));
        let mut goal = false;
        while !w.is_over() {
            let j = w.ego_obj();
            let d = (w.goal[0][0] - w.x[j]).hypot(w.goal[0][1] - w.y[j]);
            w.step(&[if d < brake_at_m && w.speed[j] > 2.0 { brake } else { keep }]);
            goal |= w.events[0].goal;
        }
        (goal, w.speed[w.ego_obj()])
    }

    #[test]
    fn a_goal_where_the_log_stops_counts_only_when_arriving_slowly() {
        // The ego's log drives 10 m/s and stops dead at log step 50 (x = 50 m, its goal); the
        // episode starts at step 10, x = 10 m, 40 m from the goal.
        let mut file = straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5);
        let ego = &mut file.objects[0];
        for t in 0..crate::scene::LOG_STEPS {
            ego.position[t].x = t.min(50) as f64;
            ego.velocity[t] = [if t < 50 { 10.0 } else { 0.0 }, 0.0];
        }
        ego.goal = ego.position[crate::scene::LOG_STEPS - 1];
        let init = apply(&compile(&file), &Perturbation::ZERO).unwrap();
        let off = SimConfig::default();
        let on = SimConfig { goal_stop_speed_mps: 3.0, ..off };
        assert_eq!(World::new(on, &init).goal_speed_cap[0], 3.0);
        // Holding 10 m/s it enters the 2 m radius at step 39 (x = 49 m): a goal without the
        // rule; with it, it drives through at 10 m/s and never arrives.
        assert_eq!(drive_to_goal(off, &init, 0.0), (true, 10.0));
        assert!(!drive_to_goal(on, &init, 0.0).0, "arrived at 10 m/s behind a stop");
        // Braking at −4 m/s² from 14.5 m out, 10 → 2 m/s takes 12 m (2 s): it enters the radius
        // at 2 m/s, and the goal counts.
        let (g, v) = drive_to_goal(on, &init, 14.5);
        assert!(g && v <= 3.0, "goal {g} at {v} m/s");
        // A goal moved by the reachable-goal rule is not the log's stop: any speed counts.
        let moved = EpisodeInit { goal_moved_m: 1.0, ..init.clone() };
        assert_eq!(World::new(on, &moved).goal_speed_cap[0], f32::INFINITY);
        assert!(drive_to_goal(on, &moved, 0.0).0);
        // A log that does not stop: any speed counts.
        let moving = apply(&compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5)), &Perturbation::ZERO).unwrap();
        assert_eq!(World::new(on, &moving).goal_speed_cap[0], f32::INFINITY);
        assert!(drive_to_goal(on, &moving, 0.0).0);
        let bad = SimConfig { goal_stop_speed_mps: -1.0, ..off };
        assert!(bad.validate().unwrap_err().to_string().contains("goal_stop_speed_mps must be in [0, 50]"));
    }

    #[test]
    fn the_lowest_accel_bin_brakes_at_max_brake() {
        // 10 m/s on an empty road, one step of the lowest bin: −4 m/s² on GPUDrive's grid
        // (9.6 m/s after 0.1 s), −8 with `max_brake_mps2 = 8` (9.2 m/s); the acceleration cost
        // prices what was driven: 0.02 · (8/4)² = 0.08. The other bins keep the grid.
        let init = apply(&compile(&straight_road(&[Car::at(0.0, 0.0, 10.0)], 5.5)), &Perturbation::ZERO).unwrap();
        let hard = encode_action(-4.0, 0.0);
        let mut w4 = World::new(SimConfig::default(), &init);
        let rw = RewardConfig { accel: 0.02, ..RewardConfig::default() };
        let mut w8 = World::new(SimConfig { max_brake_mps2: 8.0, reward: rw, ..SimConfig::default() }, &init);
        w4.step(&[hard]);
        w8.step(&[hard]);
        let j = w4.ego_obj();
        assert!(
            (w4.speed[j] - 9.6).abs() < 1e-5 && (w8.speed[j] - 9.2).abs() < 1e-5,
            "{} {}",
            w4.speed[j],
            w8.speed[j]
        );
        assert!((w8.reward[0] + 0.08).abs() < 1e-6, "{}", w8.reward[0]);
        let mut g = World::new(SimConfig { max_brake_mps2: 8.0, ..SimConfig::default() }, &init);
        g.step(&[encode_action(-8.0 / 3.0, 0.0)]);
        assert!((g.speed[j] - (10.0 - 0.8 / 3.0)).abs() < 1e-5, "{}", g.speed[j]);
        assert_eq!(crate::world::dynamics::accel_of_with(0, 8.0), -8.0);
        assert_eq!(crate::world::dynamics::accel_of_with(1, 8.0), crate::world::dynamics::accel_of(1));
        for b in [3.0, 13.0, f32::NAN] {
            let e = SimConfig { max_brake_mps2: b, ..SimConfig::default() }.validate().unwrap_err().to_string();
            assert!(e.contains("max_brake_mps2 must be in [4, 12]"), "{e}");
        }
    }
}
