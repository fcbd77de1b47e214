//! The gait stage: the trot's clock, each leg's phase, the stance anchors and the swing records
//! ([`crate::gait`] for the timing, the placement and the swing paths). A swing starts with a
//! lift: for `lift_time_s` the foot keeps its stance command, raised by up to `lift_height_m`,
//! so it unloads where it stands; its path then starts at the measured foot (not at the last
//! command, which the drives' tracking error puts off it). A foot's anchor at touchdown is taken
//! in the reference frame from the swing command, so the command is continuous through
//! touchdown.

use husky_config::Config;
use ipc_types::LEGS;
use nalgebra::Vector3;

use super::Meas;
use super::reference::Reference;
use crate::erg::PredFoot;
use crate::gait::{self, GaitTiming, Landing, LegPhase, Placement};

/// Stance anchors settle to the stance level after touchdown (time constant, s).
const ANCHOR_SETTLE_S: f64 = 0.05;

/// `controller.gait`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GaitParams {
    pub timing: GaitTiming,
    placement: Placement,
    swing_height: f64,
    touchdown_depth: f64,
    landing: Landing,
    /// The vertical lift at the start of each swing: its duration, s, and height, m.
    lift_s: f64,
    lift_h: f64,
}

impl GaitParams {
    pub fn from_config(config: &Config) -> Self {
        let g = &config.controller.gait;
        let timing = GaitTiming {
            swing_s: g.step_time_s,
            duty: g.duty,
            stand_phase_s: g.stand_phase_s,
        };
        Self {
            placement: Placement {
                k_v: g.raibert_gain_s,
                k_roll: g.roll_gain_m_per_rad,
                max_step: g.max_step_m,
                stance_s: timing.stance_s(),
            },
            timing,
            swing_height: g.swing_height_m,
            touchdown_depth: g.touchdown_depth_m,
            landing: Landing {
                share: g.landing_share,
                speed: g.landing_speed_m_s,
            },
            lift_s: g.lift_time_s,
            lift_h: g.lift_height_m,
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct SwingLeg {
    /// Where the swing path starts (world): the measured foot at the end of the lift.
    start: Vector3<f64>,
    pub target: Vector3<f64>,
    /// Still in the lift: the foot follows its stance command, raised.
    lifting: bool,
}

/// A swing foot's world position and velocity this tick.
pub(crate) type SwingFoot = Option<(Vector3<f64>, Vector3<f64>)>;

/// The gait stage (module docs).
#[derive(Debug, Clone)]
pub(crate) struct GaitStage {
    pub p: GaitParams,
    /// Stance feet's anchors (world), m.
    pub anchor: [Vector3<f64>; LEGS],
    /// The swing of each leg in the air.
    pub swing: [Option<SwingLeg>; LEGS],
    t_walk: f64,
    phase_prev: [LegPhase; LEGS],
    /// The feet taken to be on the ground this tick (the gait's stance; all four when not
    /// stepping).
    pub stance_mask: u32,
}

impl GaitStage {
    pub fn new(p: GaitParams) -> Self {
        Self {
            p,
            anchor: [Vector3::zeros(); LEGS],
            swing: [None; LEGS],
            t_walk: 0.0,
            phase_prev: [LegPhase::Stance(0.0); LEGS],
            // Idle and Hold: the feet are taken to be on the ground (the estimator's contacts).
            stance_mask: 0b1111,
        }
    }

    /// Stand up: the feet where they are become the anchors (returned), no swing, the clock at 0.
    pub fn stand(&mut self, m: &Meas) -> [Vector3<f64>; LEGS] {
        for leg in 0..LEGS {
            self.anchor[leg] = m.p + m.q * m.r_body[leg];
        }
        self.swing = [None; LEGS];
        self.start();
        self.anchor
    }

    /// Start the gait clock.
    pub fn start(&mut self) {
        self.t_walk = 0.0;
        self.phase_prev = [LegPhase::Stance(0.0); LEGS];
    }

    /// End the gait: the swinging feet stay where their swing started.
    pub fn end(&mut self) {
        for leg in 0..LEGS {
            if let Some(sw) = self.swing[leg].take() {
                self.anchor[leg] = sw.start;
            }
        }
    }

    /// Within the four-foot stand phase at the start of the gait.
    pub fn in_stand_phase(&self) -> bool {
        self.t_walk < self.p.timing.stand_phase_s
    }

    /// Gait phase in [0, 1) for telemetry.
    pub fn phase(&self) -> f64 {
        self.p.timing.phase(self.t_walk)
    }

    /// The feet without a swing.
    pub fn stance(&self) -> u32 {
        let mut mask = 0;
        for leg in 0..LEGS {
            if self.swing[leg].is_none() {
                mask |= 1 << leg;
            }
        }
        mask
    }

    /// One tick `ts` of the clock: lift-offs start swings at the measured feet, touchdowns
    /// anchor the feet at their last command `r_cmd` under the reference, stance anchors settle
    /// to the ground level. True when a foot touched down.
    pub fn advance(
        &mut self,
        ts: f64,
        m: &Meas,
        reference: &Reference,
        r_cmd: &[Vector3<f64>; LEGS],
    ) -> bool {
        self.t_walk += ts;
        let mut landed = false;
        for leg in 0..LEGS {
            let ph = self.p.timing.leg_phase(leg, self.t_walk);
            match (self.phase_prev[leg], ph) {
                (LegPhase::Stance(_), LegPhase::Swing(_)) => {
                    // The swing is planned in the world with the measured pose, from where
                    // the foot is (the measured leg) at the end of its lift, not from where
                    // the stance command put it. The command leads the measured leg by the
                    // drives' tracking error (~0.2 mrad per joint); a swing from the command
                    // makes the joint loops close that gap while the foot still carries
                    // ~mg/4, which drags it over the ground and squeezes the landing pair
                    // (husky's test `lift_off_starts_the_swing_at_the_measured_foot`). Until
                    // then `start` is the measured foot at lift-off.
                    let start = m.p + m.q * m.r_body[leg];
                    self.swing[leg] = Some(SwingLeg {
                        start,
                        target: start,
                        lifting: true,
                    });
                }
                (LegPhase::Swing(_), LegPhase::Stance(_)) => {
                    // Anchor in the reference frame from the last swing command: continuous.
                    self.anchor[leg] = reference.p_ref + reference.q_ref * r_cmd[leg];
                    self.swing[leg] = None;
                    landed = true;
                }
                (LegPhase::Stance(_), LegPhase::Stance(_)) => {
                    let a = &mut self.anchor[leg];
                    a.z += (reference.ground_z - a.z) * (ts / ANCHOR_SETTLE_S).min(1.0);
                }
                _ => {}
            }
            self.phase_prev[leg] = ph;
        }
        landed
    }

    /// The swing feet of this tick (world position and velocity; `None` for a stance foot or
    /// when not `walking`). Until the target freezes, a swing's touchdown target follows the
    /// Raibert placement from the hip's predicted position at touchdown (`hip`: body frame).
    pub fn swing_feet(
        &mut self,
        walking: bool,
        v_w: [f64; 2],
        m: &Meas,
        reference: &Reference,
        hip: &[Vector3<f64>; LEGS],
    ) -> [SwingFoot; LEGS] {
        let p = &self.p;
        let mut feet = [None; LEGS];
        for leg in 0..LEGS {
            let Some(mut sw) = self.swing[leg].filter(|_| walking) else {
                continue;
            };
            // A swing record exists only during the swing phase of the same schedule.
            let s = match p.timing.leg_phase(leg, self.t_walk) {
                LegPhase::Swing(s) => s,
                LegPhase::Stance(_) => 1.0,
            };
            // The lift takes the first `ls` of the swing; the path below runs over the rest.
            let ls = p.lift_s / p.timing.swing_s;
            let sp = ((s - ls) / (1.0 - ls)).max(0.0);
            let landing = Landing {
                share: p.landing.share / (1.0 - ls),
                speed: p.landing.speed,
            };
            if sp < gait::TARGET_FREEZE * (1.0 - landing.share) {
                let ttd = p.timing.time_to_touchdown(leg, self.t_walk);
                let hip = reference.p_ref
                    + Vector3::new(v_w[0], v_w[1], 0.0) * ttd
                    + reference.q_ref * hip[leg];
                let off = p.placement.offset([m.v.x, m.v.y], v_w, m.roll);
                sw.target = Vector3::new(
                    hip.x + off[0],
                    hip.y + off[1],
                    reference.ground_z - p.touchdown_depth,
                );
            }
            if sw.lifting && s < ls {
                feet[leg] = Some(self.lift_point(leg, s / ls, v_w, m, reference));
            } else {
                if sw.lifting {
                    // Off the ground now: the path starts where the foot is.
                    sw.lifting = false;
                    sw.start = m.p + m.q * m.r_body[leg];
                }
                feet[leg] = Some(gait::swing_point(
                    &sw.start,
                    &sw.target,
                    sp,
                    p.swing_height,
                    p.timing.swing_s - p.lift_s,
                    &landing,
                ));
            }
            self.swing[leg] = Some(sw);
        }
        feet
    }

    /// A lifting foot at progress `u` through its lift: the stance command (its anchor under
    /// the reference, which moves at `v_w`) raised by `lift_h b(u)`, as a world position and
    /// velocity through the measured pose, which [`super::legs::Legs::command`] maps back to
    /// the same body-frame command.
    fn lift_point(
        &self,
        leg: usize,
        u: f64,
        v_w: [f64; 2],
        m: &Meas,
        reference: &Reference,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (b, db) = gait::blend(u);
        let q_ref_inv = reference.q_ref.inverse();
        let up = Vector3::new(0.0, 0.0, self.p.lift_h * b);
        let r = q_ref_inv * (self.anchor[leg] + up - reference.p_ref);
        let rdot = q_ref_inv * Vector3::new(-v_w[0], -v_w[1], self.p.lift_h * db / self.p.lift_s);
        (m.p + m.q * r, m.v + m.q * (rdot + m.w.cross(&r)))
    }

    /// Each foot in the ERG's prediction: where it bears load and from when until when.
    pub fn pred_feet(&self) -> [PredFoot; LEGS] {
        core::array::from_fn(|leg| self.pred_foot(leg))
    }

    /// Time from now until `leg` lifts off, or from its touchdown until its next lift-off.
    fn pred_foot(&self, leg: usize) -> PredFoot {
        let timing = &self.p.timing;
        let t = self.t_walk;
        match timing.leg_phase(leg, t) {
            LegPhase::Stance(prog) => {
                let until = if t < timing.stand_phase_s {
                    let off = if gait::PAIR_A & (1 << leg) != 0 {
                        0.0
                    } else {
                        timing.stance_s()
                    };
                    timing.stand_phase_s - t + off
                } else {
                    (1.0 - prog) * timing.stance_s()
                };
                PredFoot {
                    pos: self.anchor[leg],
                    from_s: 0.0,
                    until_s: until,
                }
            }
            LegPhase::Swing(_) => {
                let from = timing.time_to_touchdown(leg, t);
                let pos = self.swing[leg]
                    .map(|s| s.target)
                    .unwrap_or(self.anchor[leg]);
                PredFoot {
                    pos,
                    from_s: from,
                    until_s: from + timing.stance_s(),
                }
            }
        }
    }
}
