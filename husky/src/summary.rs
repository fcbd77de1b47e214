//! The scenario summary: the paper's qualitative claims as numbers (issue "the paper's scenario,
//! in numbers").
//!
//! Fed one [`TickRecord`] per controller tick, from the in-process runner (`husky sim`) or from
//! what the processes published (`husky run`), so both report the same way.
//!
//! Definitions:
//! - *walk window*: from the first tick in which the controller's gait has a foot in the air
//!   (the first lift-off, the end of the gait's four-foot stand phase) to the end of the run. The
//!   stand before it (the stand-up and the gait's `stand_phase_s`) is not walking.
//! - *distance*: body x at the end minus body x at the start of the walk window.
//! - *mean forward speed*: mean body x-velocity over the last 5 s of the run.
//! - *loaded sample*: one foot at one tick, in the walk window, that carries at least
//!   [`LOADED_N`] of true normal force, whatever the controller's gait says: the ground's point
//!   of view. A foot that lands before its stance begins, or is still loaded after its lift-off,
//!   counts. Its *touchdown* is the tick its true load rises to [`LOADED_N`].
//! - *slip share*: loaded samples whose tangential speed exceeds 1 cm/s, excluding the first
//!   [`TOUCHDOWN_EXCLUSION_S`] (20 ms) after each touchdown; the start of walking, where the ERG
//!   does its work, is included.
//! - *cone share*: loaded samples with max(|f_x|, |f_y|) > mu f_z (the friction pyramid, the
//!   paper's and the ground model's per-axis law) and, beside it, with |f_t| = hypot(f_x, f_y) >
//!   mu f_z (the Euclidean cone). mu: the ground's Coulomb coefficient (`ground.mu_coulomb`, the
//!   paper's mu = 0.25), touchdowns included.
//! - *scheduled figures* (the summary's second line, its definitions before issue 18): the same
//!   slip and pyramid shares over the samples that the gait has in stance and that carry at least
//!   [`LOADED_N`]; touchdown is the rise of the stance bit.
//! - *estimation*: RMSE over the walk window of the total ground force (x, y, z) of the observer
//!   and of the constrained model against the plant's truth (tick-averaged forces).
//! - *velocity estimate*: RMSE over the walk window of the controller's estimated body velocity
//!   (x = forward, y, z; world frame) against the plant's truth. The estimator runs whatever
//!   `controller.state_source` says, so this is reported for both.
//! - *ground*: the ground that ran (`ground.mu_coulomb`, `ground.mu_static`) and the controller's
//!   belief (`controller.mu`), recorded with the figures ([`SummaryBuilder::set_ground`]).

/// Smallest true normal force for a stance foot to count, N.
pub const LOADED_N: f64 = 2.0;
/// Slip threshold, m/s.
pub const SLIP_SPEED: f64 = 0.01;
/// Window after a touchdown excluded from the slip share, s.
pub const TOUCHDOWN_EXCLUSION_S: f64 = 0.020;
/// Window of the mean forward speed, s.
pub const SPEED_WINDOW_S: f64 = 5.0;

/// What the summary needs from one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct TickRecord {
    /// Time, s.
    pub t: f64,
    /// Controller mode is Walking or Stopping.
    pub walking: bool,
    /// Body position (truth), m.
    pub position: [f64; 3],
    /// Body velocity (truth), m/s.
    pub velocity: [f64; 3],
    /// Roll, pitch (truth), rad.
    pub roll_pitch: [f64; 2],
    /// Controller's stance mask.
    pub stance_mask: u32,
    /// True foot forces (tick-averaged), N.
    pub foot_force: [[f64; 3]; 4],
    /// Tangential foot speeds, m/s.
    pub slip_speed: [f64; 4],
    /// Observer total ground force, N.
    pub observer_total: [f64; 3],
    /// Constrained-model total ground force, N.
    pub constrained_total: [f64; 3],
    /// Applied reference v_w (x), m/s.
    pub v_w: f64,
    /// The controller's estimated body velocity (world), m/s.
    pub est_velocity: [f64; 3],
}

/// The summary table.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    /// The plant's integrator (`sim.integrator`: `"rk4"`, `"stick-slip"`); empty if not told.
    pub integrator: &'static str,
    /// Its sub-steps per plant tick.
    pub substeps: u32,
    /// Its sub-steps in the ticks in which a foot touches down, 0 when it does not refine them
    /// (`sim.stick_slip_touchdown_substeps`).
    pub touchdown_substeps: u32,
    /// Ticks seen.
    pub ticks: u64,
    /// Ticks in the walk window.
    pub walk_ticks: u64,
    /// Distance walked along x, m.
    pub distance_m: f64,
    /// Mean forward speed over the last 5 s, m/s.
    pub mean_speed_last_5s_m_s: f64,
    /// Max |roll|, deg.
    pub max_roll_deg: f64,
    /// Max |pitch|, deg.
    pub max_pitch_deg: f64,
    /// Min body height, m.
    pub min_height_m: f64,
    /// Final v_w, m/s.
    pub final_v_w_m_s: f64,
    /// Loaded samples counted for slip (every foot carrying at least [`LOADED_N`]).
    pub slip_samples: u64,
    /// Share of loaded samples slipping, %.
    pub slip_pct: f64,
    /// Loaded samples counted for the cone.
    pub cone_samples: u64,
    /// Share of loaded samples outside the friction pyramid, %.
    pub cone_pct: f64,
    /// Share of loaded samples outside the Euclidean cone, %.
    pub cone_euclid_pct: f64,
    /// Scheduled stance samples counted for slip (the definition before issue 18).
    pub scheduled_slip_samples: u64,
    /// Share of scheduled stance samples slipping, %.
    pub scheduled_slip_pct: f64,
    /// Scheduled stance samples counted for the cone.
    pub scheduled_cone_samples: u64,
    /// Share of scheduled stance samples outside the friction pyramid, %.
    pub scheduled_cone_pct: f64,
    /// The ground's sliding (Coulomb) coefficient that ran (the cone is judged at it).
    pub ground_mu_coulomb: f64,
    /// The ground's static (Stribeck peak) coefficient that ran.
    pub ground_mu_static: f64,
    /// The controller's belief of mu (`controller.mu`).
    pub controller_mu: f64,
    /// Observer RMSE of the total ground force (x, y, z), N.
    pub observer_rmse_n: [f64; 3],
    /// Constrained-model RMSE of the total ground force (x, y, z), N.
    pub constrained_rmse_n: [f64; 3],
    /// Observer vertical RMSE as % of m g.
    pub observer_rmse_z_pct_mg: f64,
    /// Constrained-model vertical RMSE as % of m g.
    pub constrained_rmse_z_pct_mg: f64,
    /// Constrained / observer vertical RMSE.
    pub rmse_ratio_z: f64,
    /// RMSE of the estimated body velocity against truth (x, y, z), m/s.
    pub velocity_rmse_m_s: [f64; 3],
}

/// Accumulates [`TickRecord`]s into a [`Summary`]. Fixed memory (the speed window is a ring).
#[derive(Debug, Clone)]
pub struct SummaryBuilder {
    mu: f64,
    weight: f64,
    dt: f64,
    s: Summary,
    x0: Option<f64>,
    x_last: f64,
    speed_ring: Vec<f64>,
    ring_pos: usize,
    ring_len: usize,
    since_td: [f64; 4],
    prev_mask: u32,
    since_load: [f64; 4],
    prev_loaded: [bool; 4],
    walk_started: bool,
    slip_n: u64,
    cone_n: u64,
    cone_e_n: u64,
    sched_slip_n: u64,
    sched_cone_n: u64,
    se_obs: [f64; 3],
    se_con: [f64; 3],
    se_vel: [f64; 3],
}

impl SummaryBuilder {
    /// For ground mu, robot weight m g (N) and tick period dt (s).
    pub fn new(mu: f64, weight: f64, dt: f64) -> Self {
        let n = (SPEED_WINDOW_S / dt).round().max(1.0) as usize;
        Self {
            mu,
            weight,
            dt,
            s: Summary {
                min_height_m: f64::INFINITY,
                ..Summary::default()
            },
            x0: None,
            x_last: 0.0,
            speed_ring: vec![0.0; n],
            ring_pos: 0,
            ring_len: 0,
            since_td: [f64::INFINITY; 4],
            prev_mask: 0b1111,
            since_load: [f64::INFINITY; 4],
            prev_loaded: [true; 4],
            walk_started: false,
            slip_n: 0,
            cone_n: 0,
            cone_e_n: 0,
            sched_slip_n: 0,
            sched_cone_n: 0,
            se_obs: [0.0; 3],
            se_con: [0.0; 3],
            se_vel: [0.0; 3],
        }
    }

    /// Records which plant integrator ran, with its sub-steps per tick and those of its
    /// touchdown ticks (none: it does not refine them).
    pub fn set_integrator(&mut self, name: &'static str, substeps: u32, touchdown: Option<u32>) {
        self.s.integrator = name;
        self.s.substeps = substeps;
        self.s.touchdown_substeps = touchdown.unwrap_or(0);
    }

    /// Records the ground that ran (sliding and static mu) and the controller's belief of mu.
    pub fn set_ground(&mut self, mu_coulomb: f64, mu_static: f64, controller_mu: f64) {
        self.s.ground_mu_coulomb = mu_coulomb;
        self.s.ground_mu_static = mu_static;
        self.s.controller_mu = controller_mu;
    }

    /// Adds one tick.
    pub fn push(&mut self, r: &TickRecord) {
        let s = &mut self.s;
        s.ticks += 1;
        self.speed_ring[self.ring_pos] = r.velocity[0];
        self.ring_pos = (self.ring_pos + 1) % self.speed_ring.len();
        self.ring_len = (self.ring_len + 1).min(self.speed_ring.len());
        s.max_roll_deg = s.max_roll_deg.max(r.roll_pitch[0].abs().to_degrees());
        s.max_pitch_deg = s.max_pitch_deg.max(r.roll_pitch[1].abs().to_degrees());
        s.min_height_m = s.min_height_m.min(r.position[2]);
        s.final_v_w_m_s = r.v_w;
        for leg in 0..4 {
            let bit = 1 << leg;
            if r.stance_mask & bit != 0 && self.prev_mask & bit == 0 {
                self.since_td[leg] = 0.0;
            } else {
                self.since_td[leg] += self.dt;
            }
        }
        self.prev_mask = r.stance_mask;
        for leg in 0..4 {
            let loaded = r.foot_force[leg][2] >= LOADED_N;
            if loaded && !self.prev_loaded[leg] {
                self.since_load[leg] = 0.0;
            } else {
                self.since_load[leg] += self.dt;
            }
            self.prev_loaded[leg] = loaded;
        }
        // The walk starts at the first lift-off, not at the gait's four-foot stand phase.
        if r.walking && r.stance_mask & 0b1111 != 0b1111 {
            self.walk_started = true;
        }
        if !self.walk_started {
            return;
        }
        if self.x0.is_none() {
            self.x0 = Some(r.position[0]);
        }
        self.x_last = r.position[0];
        s.walk_ticks += 1;
        for leg in 0..4 {
            let f = r.foot_force[leg];
            if f[2] < LOADED_N {
                continue;
            }
            let pyramid = f[0].abs().max(f[1].abs()) > self.mu * f[2];
            let slipping = r.slip_speed[leg] > SLIP_SPEED;
            s.cone_samples += 1;
            self.cone_n += u64::from(pyramid);
            self.cone_e_n += u64::from(f[0].hypot(f[1]) > self.mu * f[2]);
            if self.since_load[leg] >= TOUCHDOWN_EXCLUSION_S {
                s.slip_samples += 1;
                self.slip_n += u64::from(slipping);
            }
            if r.stance_mask & (1 << leg) != 0 {
                s.scheduled_cone_samples += 1;
                self.sched_cone_n += u64::from(pyramid);
                if self.since_td[leg] >= TOUCHDOWN_EXCLUSION_S {
                    s.scheduled_slip_samples += 1;
                    self.sched_slip_n += u64::from(slipping);
                }
            }
        }
        let mut truth = [0.0; 3];
        for f in &r.foot_force {
            for ax in 0..3 {
                truth[ax] += f[ax];
            }
        }
        for ax in 0..3 {
            self.se_obs[ax] += (r.observer_total[ax] - truth[ax]).powi(2);
            self.se_con[ax] += (r.constrained_total[ax] - truth[ax]).powi(2);
            self.se_vel[ax] += (r.est_velocity[ax] - r.velocity[ax]).powi(2);
        }
    }

    /// The summary so far.
    pub fn summary(&self) -> Summary {
        let mut s = self.s;
        s.distance_m = self.x0.map(|x0| self.x_last - x0).unwrap_or(0.0);
        let n = self.ring_len.max(1);
        s.mean_speed_last_5s_m_s = if self.ring_len == self.speed_ring.len() {
            self.speed_ring.iter().sum::<f64>() / n as f64
        } else {
            // Shorter run than the window: the ring holds the run from its start.
            self.speed_ring[..self.ring_len].iter().sum::<f64>() / n as f64
        };
        let pct = |a: u64, b: u64| {
            if b == 0 {
                0.0
            } else {
                100.0 * a as f64 / b as f64
            }
        };
        s.slip_pct = pct(self.slip_n, s.slip_samples);
        s.cone_pct = pct(self.cone_n, s.cone_samples);
        s.cone_euclid_pct = pct(self.cone_e_n, s.cone_samples);
        s.scheduled_slip_pct = pct(self.sched_slip_n, s.scheduled_slip_samples);
        s.scheduled_cone_pct = pct(self.sched_cone_n, s.scheduled_cone_samples);
        let w = s.walk_ticks.max(1) as f64;
        for ax in 0..3 {
            s.observer_rmse_n[ax] = (self.se_obs[ax] / w).sqrt();
            s.constrained_rmse_n[ax] = (self.se_con[ax] / w).sqrt();
            s.velocity_rmse_m_s[ax] = (self.se_vel[ax] / w).sqrt();
        }
        s.observer_rmse_z_pct_mg = 100.0 * s.observer_rmse_n[2] / self.weight;
        s.constrained_rmse_z_pct_mg = 100.0 * s.constrained_rmse_n[2] / self.weight;
        s.rmse_ratio_z = if s.observer_rmse_n[2] > 0.0 {
            s.constrained_rmse_n[2] / s.observer_rmse_n[2]
        } else {
            f64::INFINITY
        };
        if !s.min_height_m.is_finite() {
            s.min_height_m = 0.0;
        }
        s
    }
}

impl Summary {
    /// The summary table as text.
    pub fn table(&self) -> String {
        let mut o = String::new();
        let mut row = |k: &str, v: String| {
            o.push_str(&format!("  {k:<44} {v}\n"));
        };
        if !self.integrator.is_empty() {
            let per_tick = match (self.substeps, self.touchdown_substeps) {
                (1, 0) => "1 sub-step per tick".to_string(),
                (n, 0) => format!("{n} sub-steps per tick"),
                (1, t) => format!("1 sub-step per tick, {t} in touchdown ticks"),
                (n, t) => format!("{n} sub-steps per tick, {t} in touchdown ticks"),
            };
            row(
                "plant integrator",
                format!("{}, {per_tick}", self.integrator),
            );
        }
        row("distance walked (x)", format!("{:.3} m", self.distance_m));
        row(
            "mean forward speed, last 5 s",
            format!("{:.3} m/s", self.mean_speed_last_5s_m_s),
        );
        row(
            "final applied reference v_w",
            format!("{:.3} m/s", self.final_v_w_m_s),
        );
        row(
            "max |roll|, max |pitch|",
            format!(
                "{:.2} deg, {:.2} deg",
                self.max_roll_deg, self.max_pitch_deg
            ),
        );
        row("min body height", format!("{:.3} m", self.min_height_m));
        if self.ground_mu_coulomb > 0.0 {
            row(
                "ground mu sliding / static; controller's mu",
                format!(
                    "{} / {}; {}",
                    self.ground_mu_coulomb, self.ground_mu_static, self.controller_mu
                ),
            );
        }
        row(
            "slip: loaded feet > 1 cm/s (20 ms after td excl.)",
            format!("{:.3} % of {}", self.slip_pct, self.slip_samples),
        );
        row(
            "cone: loaded feet, pyramid | Euclidean",
            format!(
                "{:.3} % | {:.3} % of {}",
                self.cone_pct, self.cone_euclid_pct, self.cone_samples
            ),
        );
        row(
            "scheduled stance feet only: slip | pyramid",
            format!(
                "{:.3} % of {} | {:.3} % of {}",
                self.scheduled_slip_pct,
                self.scheduled_slip_samples,
                self.scheduled_cone_pct,
                self.scheduled_cone_samples
            ),
        );
        row(
            "observer RMSE total force x, y, z",
            format!(
                "{:.2}, {:.2}, {:.2} N ({:.2} % of m g in z)",
                self.observer_rmse_n[0],
                self.observer_rmse_n[1],
                self.observer_rmse_n[2],
                self.observer_rmse_z_pct_mg
            ),
        );
        row(
            "constrained-model RMSE total force x, y, z",
            format!(
                "{:.2}, {:.2}, {:.2} N ({:.2} % of m g in z)",
                self.constrained_rmse_n[0],
                self.constrained_rmse_n[1],
                self.constrained_rmse_n[2],
                self.constrained_rmse_z_pct_mg
            ),
        );
        row(
            "constrained / observer RMSE (z)",
            format!("{:.2}", self.rmse_ratio_z),
        );
        row(
            "estimated velocity RMSE x (fwd), y, z",
            format!(
                "{:.4}, {:.4}, {:.4} m/s",
                self.velocity_rmse_m_s[0], self.velocity_rmse_m_s[1], self.velocity_rmse_m_s[2]
            ),
        );
        o
    }
}
