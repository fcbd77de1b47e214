//! `husky sim`: the closed loop in one process (controller library + plant library, lockstep,
//! no IPC), the paper's scenario by default: stand, then 10 s at r = 0.2 m/s forward, ground
//! mu = 0.25, K_O = 1000.
//!
//! Tick k: the plant's state k (from stepping with command k-1) goes to the controller, which
//! computes command k; the record of tick k pairs the plant's truth k (forces averaged over the
//! interval k-1 -> k) with the controller's estimates k (the observer's residual after that
//! interval); then the plant steps with command k.

use std::io::Write;

use husky_config::Config;
use husky_controller::{Controller, Inputs, Outputs};
use husky_plant_sim::Plant;
use ipc_types::{
    BodyState, ControllerMode, Header, JointState, Message, OperatorCommand, OperatorMode,
    SimTruth, Source,
};

use crate::summary::{Summary, SummaryBuilder, TickRecord};

/// The reference the operator gives during the walk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Profile {
    /// A step to `r` at the start of the walk (the paper's scenario).
    Step,
    /// Alternating r and 0 every `period_s` (an aggressive reference for the ERG A/B test).
    Square {
        /// Half-period, s.
        period_s: f64,
    },
}

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// Standing time before the Walk command, s (includes the stand-up ramp).
    pub stand_s: f64,
    /// Walking time, s.
    pub walk_s: f64,
    /// Desired velocity r (x, y), m/s.
    pub velocity: [f64; 2],
    /// Reference profile.
    pub profile: Profile,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            stand_s: 1.5,
            walk_s: 10.0,
            velocity: [0.2, 0.0],
            profile: Profile::Step,
        }
    }
}

impl Scenario {
    /// Total simulated time, s.
    pub fn duration_s(&self) -> f64 {
        self.stand_s + self.walk_s
    }

    /// The operator's command at time t: (velocity, mode request).
    pub fn operator_at(&self, t: f64) -> ([f64; 2], OperatorMode) {
        if t < self.stand_s {
            return ([0.0, 0.0], OperatorMode::Stand);
        }
        let v = match self.profile {
            Profile::Step => self.velocity,
            Profile::Square { period_s } => {
                if (((t - self.stand_s) / period_s) as u64).is_multiple_of(2) {
                    self.velocity
                } else {
                    [0.0, 0.0]
                }
            }
        };
        (v, OperatorMode::Walk)
    }
}

/// The operator of a lockstep run: the scenario's command at each tick, a new event (sequence
/// number) whenever the mode changes, the velocity a level.
#[derive(Debug, Clone, Copy)]
pub struct Operator {
    cmd: OperatorCommand,
    last_mode: Option<OperatorMode>,
}

impl Default for Operator {
    fn default() -> Self {
        Self {
            cmd: OperatorCommand::zeroed(),
            last_mode: None,
        }
    }
}

impl Operator {
    /// The command of `scenario` at its time `t`, stamped `now_ns`.
    pub fn at(&mut self, scenario: &Scenario, t: f64, now_ns: u64) -> &OperatorCommand {
        let (v, mode) = scenario.operator_at(t);
        let mut seq = self.cmd.header.seq;
        if Some(mode) != self.last_mode {
            seq += 1;
            self.last_mode = Some(mode);
        }
        self.cmd.header = Header::new(Source::Software, 1, seq, now_ns);
        self.cmd.velocity = v;
        self.cmd.mode = mode as u32;
        &self.cmd
    }
}

/// One tick of the run: everything the CSV and the summary need.
#[derive(Debug, Clone, Copy)]
pub struct Row {
    /// Time, s.
    pub t: f64,
    /// The plant's truth at this tick.
    pub truth: SimTruth,
    /// The controller's outputs at this tick.
    pub out: Outputs,
}

impl Row {
    /// The summary's view of this row.
    pub fn record(&self) -> TickRecord {
        let tr = &self.truth;
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            tr.orientation[0],
            tr.orientation[1],
            tr.orientation[2],
            tr.orientation[3],
        ));
        let (roll, pitch, _) = q.euler_angles();
        let g = &self.out.grf;
        let mut con = [0.0; 3];
        for f in &g.constrained_force {
            for ax in 0..3 {
                con[ax] += f[ax];
            }
        }
        let mode = self.out.telemetry.mode();
        TickRecord {
            t: self.t,
            walking: matches!(
                mode,
                Some(ControllerMode::Walking | ControllerMode::Stopping)
            ),
            position: tr.position,
            velocity: tr.velocity,
            roll_pitch: [roll, pitch],
            stance_mask: self.out.telemetry.stance_mask,
            foot_force: tr.foot_force,
            slip_speed: tr.slip_speed,
            observer_total: [
                g.observer_wrench[0],
                g.observer_wrench[1],
                g.observer_wrench[2],
            ],
            constrained_total: con,
            v_w: self.out.telemetry.v_w[0],
            est_velocity: self.out.telemetry.est_velocity,
        }
    }
}

/// CSV columns, in order, with units. `husky sim --columns` prints this.
pub const COLUMNS: &[(&str, &str)] = &[
    ("t", "time since start, s"),
    (
        "mode",
        "controller mode (Idle, Standing, Walking, Stopping, Hold, EStop)",
    ),
    ("px,py,pz", "body CoM position (world, truth), m"),
    ("roll,pitch,yaw", "body attitude Z-Y-X (truth), rad"),
    ("vx,vy,vz", "body CoM velocity (world, truth), m/s"),
    ("wx,wy,wz", "body angular velocity (body, truth), rad/s"),
    (
        "foot{i}_x,_y,_z",
        "foot i position (world), m; i = 0 FR, 1 FL, 2 BR, 3 BL",
    ),
    (
        "foot{i}_fx,_fy,_fz",
        "true ground force on foot i, averaged over the tick (world), N",
    ),
    (
        "foot{i}_contact",
        "1 when foot i is below the surface at the end of the tick",
    ),
    (
        "foot{i}_stance",
        "1 when the controller's gait has foot i in stance",
    ),
    ("foot{i}_slip", "tangential speed of foot i, m/s"),
    ("v_w_x,v_w_y", "ERG applied velocity reference, m/s"),
    ("r_x,r_y", "desired velocity reference, m/s"),
    (
        "erg_margin",
        "smallest predicted constraint margin over the horizon, N (inf: none)",
    ),
    (
        "obs_fx,obs_fy,obs_fz",
        "momentum-observer total ground force (world), N",
    ),
    (
        "obs{i}_fx,_fy,_fz",
        "observer per-foot force (pseudo-inverse over stance feet), N",
    ),
    ("con{i}_fx,_fy,_fz", "constrained-model per-foot force, N"),
    (
        "thrust{j}",
        "commanded thrust of EDF j (same order as the legs), N",
    ),
    (
        "est_px,_py,_pz",
        "controller's estimated body position (world), m",
    ),
    (
        "est_vx,_vy,_vz",
        "controller's estimated body velocity (world), m/s",
    ),
];

/// Writes the CSV header line.
pub fn write_csv_header(w: &mut impl Write) -> std::io::Result<()> {
    let mut cols: Vec<String> = vec!["t".into(), "mode".into()];
    for c in [
        "px", "py", "pz", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz",
    ] {
        cols.push(c.into());
    }
    for i in 0..4 {
        for c in ["x", "y", "z", "fx", "fy", "fz", "contact", "stance", "slip"] {
            cols.push(format!("foot{i}_{c}"));
        }
    }
    for c in [
        "v_w_x",
        "v_w_y",
        "r_x",
        "r_y",
        "erg_margin",
        "obs_fx",
        "obs_fy",
        "obs_fz",
    ] {
        cols.push(c.into());
    }
    for i in 0..4 {
        for c in ["fx", "fy", "fz"] {
            cols.push(format!("obs{i}_{c}"));
        }
    }
    for i in 0..4 {
        for c in ["fx", "fy", "fz"] {
            cols.push(format!("con{i}_{c}"));
        }
    }
    for j in 0..4 {
        cols.push(format!("thrust{j}"));
    }
    for c in ["px", "py", "pz", "vx", "vy", "vz"] {
        cols.push(format!("est_{c}"));
    }
    writeln!(w, "{}", cols.join(","))
}

/// Writes one CSV row.
pub fn write_csv_row(w: &mut impl Write, row: &Row) -> std::io::Result<()> {
    let tr = &row.truth;
    let o = &row.out;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        tr.orientation[0],
        tr.orientation[1],
        tr.orientation[2],
        tr.orientation[3],
    ));
    let (roll, pitch, yaw) = q.euler_angles();
    let mode = o.telemetry.mode().map(|m| m.name()).unwrap_or("?");
    write!(w, "{:.4},{mode}", row.t)?;
    for x in tr
        .position
        .iter()
        .chain(&[roll, pitch, yaw])
        .chain(&tr.velocity)
    {
        write!(w, ",{x:.6}")?;
    }
    for x in &tr.angular_velocity {
        write!(w, ",{x:.6}")?;
    }
    for i in 0..4 {
        let p = tr.foot_position[i];
        let f = tr.foot_force[i];
        write!(
            w,
            ",{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{},{},{:.6}",
            p[0],
            p[1],
            p[2],
            f[0],
            f[1],
            f[2],
            (tr.contact_mask >> i) & 1,
            (o.telemetry.stance_mask >> i) & 1,
            tr.slip_speed[i]
        )?;
    }
    let t = &o.telemetry;
    write!(
        w,
        ",{:.6},{:.6},{:.6},{:.6},{:.4}",
        t.v_w[0], t.v_w[1], t.r[0], t.r[1], t.erg_margin
    )?;
    for x in &o.grf.observer_wrench[..3] {
        write!(w, ",{x:.4}")?;
    }
    for f in o.grf.observer_force.iter().chain(&o.grf.constrained_force) {
        write!(w, ",{:.4},{:.4},{:.4}", f[0], f[1], f[2])?;
    }
    for x in &o.thrust.thrust_n {
        write!(w, ",{x:.4}")?;
    }
    for x in t.est_position.iter().chain(&t.est_velocity) {
        write!(w, ",{x:.6}")?;
    }
    writeln!(w)
}

/// Why a run could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The plant refused the configuration.
    #[error("plant: {0}")]
    Plant(String),
    /// The controller refused the configuration.
    #[error("controller: {0}")]
    Controller(String),
}

/// The plant, the controller and the summary of a lockstep run of `config` (the summary scored
/// at the plant's ground, recording its integrator and the controller's mu).
pub fn lockstep_parts(config: &Config) -> Result<(Plant, Controller, SummaryBuilder), RunError> {
    let plant = Plant::new(config).map_err(|e| RunError::Plant(e.to_string()))?;
    let ctrl = Controller::new(config).map_err(|e| RunError::Controller(e.to_string()))?;
    let dt = 1.0 / config.controller.rate_hz;
    let mut summary = SummaryBuilder::new(config.ground.mu_coulomb, plant.params().weight(), dt);
    summary.set_integrator(
        plant.integrator().name(),
        plant.substeps(),
        plant.touchdown_substeps(),
    );
    summary.set_ground(
        config.ground.mu_coulomb,
        config.ground.mu_static,
        config.controller.mu,
    );
    Ok((plant, ctrl, summary))
}

/// Runs `scenario` in lockstep; `sink` sees every row (for the CSV, progress). Returns the summary.
pub fn run(
    config: &Config,
    scenario: &Scenario,
    mut sink: impl FnMut(&Row),
) -> Result<Summary, RunError> {
    run_with_plant_samples(config, scenario, |row, _, _| sink(row))
}

/// [`run`], with the sink also given the plant's JointState and BodyState of each tick (what the
/// controller read at that tick), e.g. to write every channel of the run into a recording.
pub fn run_with_plant_samples(
    config: &Config,
    scenario: &Scenario,
    mut sink: impl FnMut(&Row, &JointState, &BodyState),
) -> Result<Summary, RunError> {
    let (mut plant, mut ctrl, mut summary) = lockstep_parts(config)?;
    let dt = 1.0 / config.controller.rate_hz;
    let (mut js, mut bs, mut truth) = plant.sample();
    let ticks = (scenario.duration_s() / dt).round() as u64;
    let mut operator = Operator::default();
    for k in 0..ticks {
        let t = k as f64 * dt;
        let now_ns = (t * 1e9).round() as u64;
        // Stamps: the plant's data is "now" in lockstep.
        js.header.stamp_ns = now_ns;
        bs.header.stamp_ns = now_ns;
        let op = operator.at(scenario, t, now_ns);
        let out = ctrl.step(&Inputs {
            now_ns,
            joint_state: Some(&js),
            body_state: Some(&bs),
            operator: Some(op),
            rejected: 0,
            estop: false,
        });
        let row = Row { t, truth, out };
        summary.push(&row.record());
        sink(&row, &js, &bs);
        (js, bs, truth) = plant.step(&out.joints, &out.thrust);
    }
    Ok(summary.summary())
}
