//! `husky plot RUN_DIR`: the paper's figures 5-10 from a run's recording, as PNG.
//!
//! Input: `RUN_DIR/recording.mcap` (one channel per iceoryx2 service, topic = service name,
//! message encoding `json`, data = the serde JSON of the ipc-types struct) and, when present,
//! `RUN_DIR/summary.json`, whose `config` (the run's effective configuration) gives mu
//! (`ground.mu_coulomb`, the ground the run stood on) and the leg geometry; without it the
//! compiled-in defaults.
//!
//! Output (default `RUN_DIR/plots/`), each [`draw::FIGURE_SIZE`] px, time since the first message
//! on every x axis:
//!
//! | file | paper | what |
//! |---|---|---|
//! | `fig5_body.png` | fig. 5 | body CoM x, y, z (truth, controller estimate, reference) and roll, pitch, yaw (truth, BodyState) |
//! | `fig6_feet.png` | fig. 6 | foot positions x, y, z in the world frame per leg (truth; without truth: leg kinematics from JointState placed with the body estimate and BodyState attitude) |
//! | `fig7_cone.png` | fig. 7 | per leg, friction-cone ratio \|f_t\| / f_n of the stance foot (truth and observer) against mu |
//! | `fig8_legs.png` | fig. 8 | virtual-leg angles gamma (frontal), phi (sagittal) and length l per leg, from JointState |
//! | `fig9_grf.png` | fig. 9 | total ground force x, y, z and per-foot z force: truth, momentum observer, constrained model |
//! | `fig10_erg.png` | fig. 10 | ERG: desired r and applied v_w (x, y), the predicted constraint margin min h against the measured one (truth: min over the loaded feet of mu f_z - max(\|f_x\|, \|f_y\|)), and Delta |
//!
//! A stance sample for fig. 7 is what the summary counts (`summary.rs`): the controller's gait
//! has the foot in stance and its normal force is at least [`crate::summary::LOADED_N`]; other
//! samples are gaps. Without SimTruth (a hardware run) every truth line is left out and the
//! figure's title says so; a figure whose channels are all absent is skipped with the reason.

pub mod data;
pub mod draw;

use std::path::{Path, PathBuf};

use husky_config::Config;
use husky_model::Params;
use husky_model::kinematics::{leg_offset, motor_to_virtual};
use ipc_types::{BodyState, ControllerMode, Message, body_valid};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use data::at_or_before;
pub use data::{LoadError, RunData};
use draw::{LEG, LIMIT, Line, MODEL, OBSERVER, Panel, TRUTH};
use plotters::style::RGBColor;

use crate::summary::LOADED_N;

const LEG_NAMES: [&str; 4] = ["FR", "FL", "BR", "BL"];
const AXES: [&str; 3] = ["x", "y", "z"];
/// Fig. 5's attitude: roll, pitch, yaw truth (dark) and BodyState (light), six distinct colours.
const ANGLE_TRUTH: [RGBColor; 3] = [
    RGBColor(8, 69, 148),
    RGBColor(166, 54, 3),
    RGBColor(0, 109, 44),
];
const ANGLE_MEASURED: [RGBColor; 3] = [
    RGBColor(107, 174, 214),
    RGBColor(253, 174, 107),
    RGBColor(116, 196, 118),
];

/// What `husky plot` may override.
#[derive(Debug, Clone, Default)]
pub struct PlotOptions {
    /// Friction coefficient of the cone plot (else the run's `ground.mu_coulomb`).
    pub mu: Option<f64>,
}

/// What [`plot_run`] did.
#[derive(Debug, Clone, Default)]
pub struct PlotReport {
    /// The PNGs written.
    pub figures: Vec<PathBuf>,
    /// Figures not drawn: (file name, why).
    pub skipped: Vec<(String, String)>,
    /// Remarks: where mu came from, recording warnings, missing truth.
    pub notes: Vec<String>,
}

/// Why nothing could be plotted.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The run directory does not exist or is not a directory.
    #[error("run directory {0} does not exist or is not a directory")]
    NoRunDir(String),
    /// No recording in the run directory.
    #[error("{0} not found: not a run directory written by the recorder")]
    NoRecording(String),
    /// The recording could not be read.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The output directory could not be created.
    #[error("cannot create the output directory {path}: {source}")]
    Out {
        /// The directory.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// The run's configuration and where it came from.
struct RunConfig {
    config: Config,
    origin: String,
}

fn run_config(run_dir: &Path, notes: &mut Vec<String>) -> RunConfig {
    let path = run_dir.join("summary.json");
    let defaults = |why: String, notes: &mut Vec<String>| {
        notes.push(format!(
            "{why}: using the compiled-in default configuration"
        ));
        RunConfig {
            config: Config::defaults(),
            origin: "compiled-in defaults".into(),
        }
    };
    let text =
        match husky_config::fsio::read_regular(&path, husky_config::MAX_CONFIG_BYTES * 4, true) {
            Ok(t) => t,
            Err(e) => return defaults(format!("{}: {e}", path.display()), notes),
        };
    let value: serde_json::Value = match serde_json::from_slice(&text) {
        Ok(v) => v,
        Err(e) => return defaults(format!("{}: not JSON ({e})", path.display()), notes),
    };
    let Some(cfg) = value.get("config") else {
        return defaults(format!("{}: no `config` key", path.display()), notes);
    };
    match serde_json::from_value::<Config>(cfg.clone()) {
        Ok(config) => RunConfig {
            config,
            origin: "summary.json".into(),
        },
        Err(e) => defaults(
            format!("{}: `config` unreadable ({e})", path.display()),
            notes,
        ),
    }
}

/// Draws the figures of the run in `run_dir` into `out` (created if needed). Errors only when
/// nothing can be read; a figure without its data is listed in [`PlotReport::skipped`].
pub fn plot_run(run_dir: &Path, out: &Path, opts: &PlotOptions) -> Result<PlotReport, PlotError> {
    if !run_dir.is_dir() {
        return Err(PlotError::NoRunDir(run_dir.display().to_string()));
    }
    let parts = crate::record::parts::run_parts(run_dir);
    if parts.is_empty() {
        let rec = run_dir.join(crate::record::MCAP_FILE);
        return Err(PlotError::NoRecording(rec.display().to_string()));
    }
    let data = RunData::from_parts(&parts)?;
    let mut report = PlotReport::default();
    report.notes.extend(data.warnings.iter().cloned());
    let rc = run_config(run_dir, &mut report.notes);
    std::fs::create_dir_all(out).map_err(|source| PlotError::Out {
        path: out.display().to_string(),
        source,
    })?;
    plot_data(&data, &rc.config, &rc.origin, out, opts, &mut report);
    Ok(report)
}

/// Draws the figures of `data` into `out` (which must exist); `config` gives mu and the leg
/// geometry, `origin` says where it came from (for the cone figure's title).
pub fn plot_data(
    data: &RunData,
    config: &Config,
    origin: &str,
    out: &Path,
    opts: &PlotOptions,
    report: &mut PlotReport,
) {
    let mu = match opts.mu {
        Some(m) => (m, "--mu".to_string()),
        None => (
            config.ground.mu_coulomb,
            format!("ground.mu_coulomb, {origin}"),
        ),
    };
    let (t0, t1) = data.stamp_range().unwrap_or((0, 0));
    let ctx = Ctx {
        data,
        params: Params::from_config(config),
        t0,
        t_end: t1.saturating_sub(t0) as f64 * 1e-9,
        mu,
        controller_mu: config.controller.mu,
    };
    if !data.has_truth() {
        report.notes.push(format!(
            "no messages on {}: figures without the truth lines",
            ipc_types::SimTruth::SERVICE
        ));
    }
    type Build = fn(&Ctx) -> Result<Fig, String>;
    let figures: [(&str, Build); 6] = [
        ("fig5_body.png", fig5_body),
        ("fig6_feet.png", fig6_feet),
        ("fig7_cone.png", fig7_cone),
        ("fig8_legs.png", fig8_legs),
        ("fig9_grf.png", fig9_grf),
        ("fig10_erg.png", fig10_erg),
    ];
    for (name, build) in figures {
        let path = out.join(name);
        let r = build(&ctx).and_then(|fig| {
            let title = if data.has_truth() || !fig.uses_truth {
                fig.title
            } else {
                format!("{}  (no SimTruth in this run: truth not shown)", fig.title)
            };
            draw::figure(&path, &title, ctx.t_end, &fig.rows)
        });
        match r {
            Ok(()) => report.figures.push(path),
            Err(why) => report.skipped.push((name.to_string(), why)),
        }
    }
}

struct Fig {
    title: String,
    rows: Vec<Vec<Panel>>,
    uses_truth: bool,
}

struct Ctx<'a> {
    data: &'a RunData,
    params: Params,
    t0: u64,
    t_end: f64,
    mu: (f64, String),
    controller_mu: f64,
}

impl Ctx<'_> {
    fn t(&self, stamp_ns: u64) -> f64 {
        stamp_ns.saturating_sub(self.t0) as f64 * 1e-9
    }
}

/// Motor angles `[HF, HS, K]` of `leg`.
fn leg_q(js: &ipc_types::JointState, leg: usize) -> [f64; 3] {
    [
        js.position[3 * leg],
        js.position[3 * leg + 1],
        js.position[3 * leg + 2],
    ]
}

fn absent(service: &str) -> String {
    format!("no messages on {service}")
}

fn quat(q: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn euler_deg(q: &[f64; 4]) -> [f64; 3] {
    let (r, p, y) = quat(q).euler_angles();
    [r.to_degrees(), p.to_degrees(), y.to_degrees()]
}

/// Fig. 5: body position and attitude.
fn fig5_body(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    if d.truth.is_empty() && d.body_state.is_empty() && d.telemetry.is_empty() {
        return Err(format!(
            "{}, {} or {}",
            absent(ipc_types::SimTruth::SERVICE),
            BodyState::SERVICE,
            ipc_types::ControllerTelemetry::SERVICE
        ));
    }
    let mut pos: Vec<Panel> = (0..3)
        .map(|ax| {
            let mut truth = Line::new("truth", TRUTH);
            for m in &d.truth {
                truth.push(c.t(m.header.stamp_ns), m.position[ax]);
            }
            let mut est = Line::new("controller estimate", OBSERVER).dashed();
            let mut reference = Line::new("controller reference", MODEL);
            for m in &d.telemetry {
                // Idle: no plant data yet, estimate and reference are zeros.
                if m.mode() == Some(ControllerMode::Idle) {
                    est.gap();
                    reference.gap();
                    continue;
                }
                reference.push(c.t(m.header.stamp_ns), m.body_ref[ax]);
                // No estimate (the estimator is not initialised, e.g. after the plant stopped
                // at shutdown): the controller sends zeros, with a zero covariance, which an
                // initialised filter never has. A gap, not a drop to 0.
                if m.est_covariance.iter().all(|v| *v == 0.0) {
                    est.gap();
                } else {
                    est.push(c.t(m.header.stamp_ns), m.est_position[ax]);
                }
            }
            Panel::new(
                format!("Body CoM position {} (world)", AXES[ax]),
                format!("{} [m]", AXES[ax]),
                vec![truth, est, reference],
            )
        })
        .collect();
    let mut att = Vec::new();
    for (i, name) in ["roll", "pitch", "yaw"].iter().enumerate() {
        // Truth in the dark shade of the angle's colour, BodyState in the light one: the
        // legend shows colours, not dashes.
        let mut truth = Line::new(format!("{name} (truth)"), ANGLE_TRUTH[i]);
        for m in &d.truth {
            truth.push(c.t(m.header.stamp_ns), euler_deg(&m.orientation)[i]);
        }
        let mut meas = Line::new(format!("{name} (BodyState)"), ANGLE_MEASURED[i]).dashed();
        for m in &d.body_state {
            if m.valid & body_valid::ORIENTATION != 0 {
                meas.push(c.t(m.header.stamp_ns), euler_deg(&m.orientation)[i]);
            } else {
                meas.gap();
            }
        }
        att.push(truth);
        att.push(meas);
    }
    let attitude = Panel::new("Body attitude (Z-Y-X Euler)", "angle [deg]", att);
    let z = pos.pop();
    let bottom: Vec<Panel> = z.into_iter().chain([attitude]).collect();
    Ok(Fig {
        title: "Fig. 5  Body position and attitude".into(),
        rows: vec![pos, bottom],
        uses_truth: true,
    })
}

/// World-frame feet from JointState, BodyState attitude and the controller's position estimate,
/// at each JointState stamp: `p_F = p_B + R (p_hip + d(q))`.
/// Time, s, and the four feet's world positions, m.
type FeetSample = (f64, [[f64; 3]; 4]);

fn feet_from_kinematics(c: &Ctx) -> Result<Vec<FeetSample>, String> {
    let d = c.data;
    for (empty, service) in [
        (d.joint_state.is_empty(), ipc_types::JointState::SERVICE),
        (d.body_state.is_empty(), BodyState::SERVICE),
        (
            d.telemetry.is_empty(),
            ipc_types::ControllerTelemetry::SERVICE,
        ),
    ] {
        if empty {
            return Err(format!(
                "{} (needed without {})",
                absent(service),
                ipc_types::SimTruth::SERVICE
            ));
        }
    }
    let mut out = Vec::with_capacity(d.joint_state.len());
    for js in &d.joint_state {
        let s = js.header.stamp_ns;
        let (Some(bs), Some(tel)) = (
            at_or_before(&d.body_state, s),
            at_or_before(&d.telemetry, s),
        ) else {
            continue;
        };
        if tel.mode() == Some(ControllerMode::Idle) {
            continue;
        }
        let r = quat(&bs.orientation);
        let pb = Vector3::from(tel.est_position);
        let mut feet = [[0.0; 3]; 4];
        for (leg, foot) in feet.iter_mut().enumerate() {
            let q = leg_q(js, leg);
            let p = pb + r * (c.params.hip[leg] + leg_offset(c.params.l1, c.params.l2, q));
            *foot = [p.x, p.y, p.z];
        }
        out.push((c.t(s), feet));
    }
    Ok(out)
}

/// Fig. 6: foot positions in the world frame.
fn fig6_feet(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    let (samples, source) = if d.has_truth() {
        let s = d
            .truth
            .iter()
            .map(|m| (c.t(m.header.stamp_ns), m.foot_position))
            .collect::<Vec<_>>();
        (s, "truth")
    } else {
        (feet_from_kinematics(c)?, "leg kinematics + body estimate")
    };
    let rows = (0..3)
        .map(|ax| {
            let lines = (0..4)
                .map(|leg| {
                    let mut l = Line::new(LEG_NAMES[leg], LEG[leg]);
                    for (t, feet) in &samples {
                        l.push(*t, feet[leg][ax]);
                    }
                    l
                })
                .collect();
            vec![Panel::new(
                format!("Foot position {} (world, {source})", AXES[ax]),
                format!("{} [m]", AXES[ax]),
                lines,
            )]
        })
        .collect();
    Ok(Fig {
        title: "Fig. 6  Foot positions".into(),
        rows,
        uses_truth: false,
    })
}

/// |f_t| / f_n, or NaN (a gap) when `stance` is false or f_n is below [`LOADED_N`].
fn cone_ratio(f: &[f64; 3], stance: bool) -> f64 {
    if stance && f[2] >= LOADED_N {
        f[0].hypot(f[1]) / f[2]
    } else {
        f64::NAN
    }
}

/// Fig. 7: friction-cone ratio of each stance foot against mu.
fn fig7_cone(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    if d.truth.is_empty() && d.grf.is_empty() {
        return Err(format!(
            "{} and {}",
            absent(ipc_types::SimTruth::SERVICE),
            ipc_types::GrfEstimate::SERVICE
        ));
    }
    let (mu, mu_origin) = (&c.mu.0, &c.mu.1);
    let top = (2.0 * mu).max(c.controller_mu * 1.2).max(0.1);
    let mut panels = Vec::new();
    for leg in 0..4 {
        let mut truth = Line::new("truth", TRUTH);
        for m in &d.truth {
            let s = m.header.stamp_ns;
            let stance = match at_or_before(&d.telemetry, s) {
                Some(tel) => (tel.stance_mask >> leg) & 1 == 1,
                None => (m.contact_mask >> leg) & 1 == 1,
            };
            truth.push(c.t(s), cone_ratio(&m.foot_force[leg], stance));
        }
        let mut obs = Line::new("observer", OBSERVER);
        for m in &d.grf {
            let stance = (m.contact_mask >> leg) & 1 == 1;
            obs.push(
                c.t(m.header.stamp_ns),
                cone_ratio(&m.observer_force[leg], stance),
            );
        }
        let mut lines = vec![
            obs,
            truth,
            Line::new(format!("mu = {mu}"), LIMIT)
                .dashed()
                .horizontal(*mu, 0.0, c.t_end),
        ];
        if (c.controller_mu - mu).abs() > 1e-12 {
            lines.push(
                Line::new(format!("controller.mu = {}", c.controller_mu), MODEL)
                    .dashed()
                    .horizontal(c.controller_mu, 0.0, c.t_end),
            );
        }
        panels.push(
            Panel::new(
                format!("{}: stance foot |f_t| / f_n", LEG_NAMES[leg]),
                "|f_t| / f_n [-]",
                lines,
            )
            .y_range(0.0, top),
        );
    }
    let bottom = panels.split_off(2);
    Ok(Fig {
        title: format!(
            "Fig. 7  Friction cone: stance feet (f_n >= {LOADED_N} N) against mu ({mu_origin}); \
             clipped at {top:.2}"
        ),
        rows: vec![panels, bottom],
        uses_truth: true,
    })
}

/// Fig. 8: virtual-leg angles and lengths.
fn fig8_legs(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    if d.joint_state.is_empty() {
        return Err(absent(ipc_types::JointState::SERVICE));
    }
    let what = [
        ("Hip frontal angle gamma", "gamma [deg]", true),
        ("Sagittal leg angle phi", "phi [deg]", true),
        ("Virtual leg length l", "l [m]", false),
    ];
    let rows = what
        .iter()
        .enumerate()
        .map(|(k, (title, unit, deg))| {
            let lines = (0..4)
                .map(|leg| {
                    let mut l = Line::new(LEG_NAMES[leg], LEG[leg]);
                    for js in &d.joint_state {
                        let v = motor_to_virtual(c.params.l1, c.params.l2, leg_q(js, leg))[k];
                        l.push(
                            c.t(js.header.stamp_ns),
                            if *deg { v.to_degrees() } else { v },
                        );
                    }
                    l
                })
                .collect();
            vec![Panel::new(
                format!("{title} (from JointState)"),
                *unit,
                lines,
            )]
        })
        .collect();
    Ok(Fig {
        title: "Fig. 8  Leg angles and lengths (virtual leg)".into(),
        rows,
        uses_truth: false,
    })
}

/// Fig. 9: total and per-foot ground force: truth, observer, constrained model.
fn fig9_grf(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    if d.grf.is_empty() && d.truth.is_empty() {
        return Err(format!(
            "{} and {}",
            absent(ipc_types::GrfEstimate::SERVICE),
            ipc_types::SimTruth::SERVICE
        ));
    }
    let lines = |pick: &dyn Fn(&[[f64; 3]; 4]) -> f64, wrench: Option<usize>| {
        let mut truth = Line::new("truth", TRUTH);
        for m in &d.truth {
            truth.push(c.t(m.header.stamp_ns), pick(&m.foot_force));
        }
        let mut obs = Line::new("momentum observer", OBSERVER);
        let mut con = Line::new("constrained model", MODEL).dashed();
        for m in &d.grf {
            let t = c.t(m.header.stamp_ns);
            obs.push(
                t,
                wrench.map_or_else(|| pick(&m.observer_force), |ax| m.observer_wrench[ax]),
            );
            con.push(t, pick(&m.constrained_force));
        }
        vec![obs, con, truth]
    };
    let total = (0..3)
        .map(|ax| {
            Panel::new(
                format!("Total ground force {} (world)", AXES[ax]),
                format!("F_{} [N]", AXES[ax]),
                lines(&|f| f.iter().map(|v| v[ax]).sum::<f64>(), Some(ax)),
            )
        })
        .collect();
    let feet = (0..4)
        .map(|leg| {
            Panel::new(
                format!("{} normal force", LEG_NAMES[leg]),
                "f_z [N]",
                lines(&|f| f[leg][2], None),
            )
        })
        .collect();
    Ok(Fig {
        title: "Fig. 9  Ground reaction force: truth, momentum observer, constrained model".into(),
        rows: vec![total, feet],
        uses_truth: true,
    })
}

/// Fig. 10: the ERG's r and v_w with the constraint margin.
fn fig10_erg(c: &Ctx) -> Result<Fig, String> {
    let d = c.data;
    if d.telemetry.is_empty() {
        return Err(absent(ipc_types::ControllerTelemetry::SERVICE));
    }
    let vel = (0..2)
        .map(|ax| {
            let mut r = Line::new("desired r", TRUTH).dashed();
            let mut v = Line::new("applied v_w", OBSERVER);
            for m in &d.telemetry {
                let t = c.t(m.header.stamp_ns);
                r.push(t, m.r[ax]);
                v.push(t, m.v_w[ax]);
            }
            Panel::new(
                format!("Velocity reference {}", AXES[ax]),
                format!("v_{} [m/s]", AXES[ax]),
                vec![r, v],
            )
        })
        .collect();
    let mut margin = Line::new("predicted: min h over the horizon (inf: none)", OBSERVER);
    let mut delta = Line::new("Delta", MODEL);
    for m in &d.telemetry {
        let t = c.t(m.header.stamp_ns);
        margin.push(t, m.erg_margin);
        delta.push(t, m.erg_delta);
    }
    // What the ground measured: min over the loaded feet of mu f_z - max(|f_x|, |f_y|) (the ERG's
    // friction rows, at the ground's mu; truth, so only in simulation).
    let mu = c.mu.0;
    let mut measured = Line::new(
        format!("measured: loaded feet (f_n >= {LOADED_N} N), mu = {mu}"),
        TRUTH,
    );
    for m in &d.truth {
        let h = m
            .foot_force
            .iter()
            .filter(|f| f[2] >= LOADED_N)
            .map(|f| mu * f[2] - f[0].abs().max(f[1].abs()))
            .fold(f64::NAN, f64::min);
        measured.push(c.t(m.header.stamp_ns), h);
    }
    let h = Panel::new(
        "Constraint margin: the ERG's prediction and the ground's",
        "h [N]",
        vec![
            measured,
            margin,
            Line::new("h = 0 (constraint boundary)", LIMIT)
                .dashed()
                .horizontal(0.0, 0.0, c.t_end),
        ],
    );
    let delta = Panel::new("Dynamic safety margin", "Delta [m/s^2]", vec![delta]);
    Ok(Fig {
        title: "Fig. 10  Explicit Reference Governor".into(),
        rows: vec![vel, vec![h, delta]],
        uses_truth: true,
    })
}

/// `husky plot` arguments.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// The run directory (holds recording.mcap and, when written, summary.json).
    pub run_dir: PathBuf,
    /// Where the PNGs go (default: RUN_DIR/plots).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Friction coefficient of the cone figure (default: the run's ground.mu_coulomb).
    #[arg(long)]
    pub mu: Option<f64>,
}

/// `husky plot`: prints each figure written, each figure skipped with the reason, and the
/// notes; exit 0 when at least one figure was written.
pub fn cli(a: &PlotArgs) -> std::process::ExitCode {
    use std::process::ExitCode;
    if let Some(mu) = a.mu.filter(|m| !(m.is_finite() && *m > 0.0)) {
        crate::errln!("husky plot: --mu must be positive, got {mu}");
        return ExitCode::FAILURE;
    }
    let out = a.out.clone().unwrap_or_else(|| a.run_dir.join("plots"));
    let started = std::time::Instant::now();
    let report = match plot_run(&a.run_dir, &out, &PlotOptions { mu: a.mu }) {
        Ok(r) => r,
        Err(e) => {
            crate::errln!("husky plot: {e}");
            return ExitCode::FAILURE;
        }
    };
    for n in &report.notes {
        crate::errln!("note: {n}");
    }
    for (name, why) in &report.skipped {
        crate::errln!("skipped {name}: {why}");
    }
    for f in &report.figures {
        crate::outln!("{}", f.display());
    }
    crate::errln!(
        "{} figure(s) in {:.2} s",
        report.figures.len(),
        started.elapsed().as_secs_f64()
    );
    if report.figures.is_empty() {
        crate::errln!("husky plot: no figure could be drawn");
        return ExitCode::FAILURE;
    }
    ExitCode::SUCCESS
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{ControllerTelemetry, Message};

    fn ctx(data: &RunData) -> Ctx<'_> {
        let config = Config::defaults();
        Ctx {
            data,
            params: Params::from_config(&config),
            t0: 0,
            t_end: 1.0,
            mu: (0.25, "test".into()),
            controller_mu: 0.25,
        }
    }

    #[test]
    fn fig5_estimate_has_a_gap_where_the_controller_has_no_estimate() {
        let mut data = RunData::default();
        for k in 0..20u64 {
            let mut t = ControllerTelemetry::zeroed();
            t.header.stamp_ns = k * 1_000_000;
            t.mode = ControllerMode::Standing as u32;
            // The last five: after the plant stopped, no estimate (zeros, zero covariance).
            if k < 15 {
                t.est_position = [0.0, 0.0, 0.48];
                t.est_covariance = [1e-6; 6];
            } else {
                t.mode = ControllerMode::Hold as u32;
            }
            t.body_ref = [0.0, 0.0, 0.478];
            data.telemetry.push(t);
        }
        let fig = fig5_body(&ctx(&data)).unwrap();
        let z = &fig.rows[1][0];
        let est = z
            .lines
            .iter()
            .find(|l| l.label == "controller estimate")
            .unwrap();
        let ys: Vec<f64> = est.points().map(|p| p.1).collect();
        assert_eq!(ys.len(), 15);
        assert!(ys.iter().all(|y| *y == 0.48), "{ys:?}");
    }

    #[test]
    fn fig5_attitude_lines_have_distinct_colours() {
        let mut data = RunData::default();
        let mut b = ipc_types::BodyState::zeroed();
        b.valid = ipc_types::body_valid::ORIENTATION;
        data.body_state.push(b);
        data.truth.push(ipc_types::SimTruth::zeroed());
        let fig = fig5_body(&ctx(&data)).unwrap();
        let att = &fig.rows[1][1];
        assert_eq!(att.lines.len(), 6);
        let mut colours: Vec<_> = att.lines.iter().map(|l| l.color).collect();
        colours.sort_by_key(|c| (c.0, c.1, c.2));
        colours.dedup();
        assert_eq!(
            colours.len(),
            6,
            "{:?}",
            att.lines
                .iter()
                .map(|l| (&l.label, l.color))
                .collect::<Vec<_>>()
        );
    }
}
