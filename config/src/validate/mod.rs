//! Value checks: every rule adds one [`ConfigIssue`] naming the key and the value.

mod can;
mod controller;
mod mavlink;

use can::can;
use controller::controller;
use mavlink::mavlink;

use crate::{Config, ConfigIssue};

struct V(Vec<ConfigIssue>);

impl V {
    fn add(&mut self, key: impl Into<String>, message: impl Into<String>) {
        self.0.push(ConfigIssue {
            key: key.into(),
            message: message.into(),
        });
    }
    fn positive(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.add(key, format!("= {v}: must be a positive number"));
        }
    }
    fn non_negative(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            self.add(key, format!("= {v}: must be zero or positive"));
        }
    }
    fn within(&mut self, key: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.add(key, format!("= {v}: must be within [{lo}, {hi}]"));
        }
    }
    fn finite3(&mut self, key: &str, v: &[f64; 3]) {
        if v.iter().any(|x| !x.is_finite()) {
            self.add(key, format!("= {v:?}: must be finite"));
        }
    }
    fn range(&mut self, key: &str, r: &[f64; 2]) {
        if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
            self.add(key, format!("= {r:?}: must be [min, max] with min < max"));
        }
    }
}

pub(crate) fn validate(c: &Config) -> Vec<ConfigIssue> {
    let mut v = V(Vec::new());
    robot(c, &mut v);
    ground(c, &mut v);
    sim(c, &mut v);
    controller(c, &mut v);
    ipc(c, &mut v);
    realtime(c, &mut v);
    can(c, &mut v);
    mavlink(c, &mut v);
    logging(c, &mut v);
    record(c, &mut v);
    v.0
}

fn record(c: &Config, v: &mut V) {
    let r = &c.record;
    v.non_negative("record.quota_gb", r.quota_gb);
    v.non_negative("record.min_free_mb", r.min_free_mb);
    v.non_negative("record.split_mb", r.split_mb);
    v.non_negative("record.split_minutes", r.split_minutes);
    v.non_negative("record.live_max_hz", r.live_max_hz);
    for (key, list) in [
        ("live_channel_hz", &r.live_channel_hz),
        ("compact_channel_hz", &r.compact_channel_hz),
    ] {
        for (i, e) in list.iter().enumerate() {
            if let Err(why) = crate::parse_live_entry(e) {
                v.add(format!("record.{key}[{i}]"), why);
            }
        }
    }
    if r.runs_dir.trim().is_empty() {
        v.add(
            "record.runs_dir",
            "is empty: a folder for the runs (\"runs\")",
        );
    }
}

fn robot(c: &Config, v: &mut V) {
    let r = &c.robot;
    v.positive("robot.mass_kg", r.mass_kg);
    let i = r.inertia_kg_m2;
    if i.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        v.add(
            "robot.inertia_kg_m2",
            format!("= {i:?}: every moment must be positive"),
        );
    } else if i[0] + i[1] < i[2] || i[1] + i[2] < i[0] || i[0] + i[2] < i[1] {
        v.add(
            "robot.inertia_kg_m2",
            format!("= {i:?}: violates the triangle inequality (no rigid body has these moments)"),
        );
    }
    v.positive("robot.gravity_m_s2", r.gravity_m_s2);
    for (k, p) in r.hip_position_m.iter().enumerate() {
        v.finite3(&format!("robot.hip_position_m[{k}]"), p);
    }
    for (k, p) in r.thruster_position_m.iter().enumerate() {
        v.finite3(&format!("robot.thruster_position_m[{k}]"), p);
    }
    v.positive("robot.thigh_m", r.thigh_m);
    v.positive("robot.shank_m", r.shank_m);
    let reach_max = r.thigh_m + r.shank_m;
    let reach_min = (r.thigh_m - r.shank_m).abs();
    v.positive("robot.leg_length_min_m", r.leg_length_min_m);
    if r.leg_length_max_m >= reach_max || !r.leg_length_max_m.is_finite() {
        v.add(
            "robot.leg_length_max_m",
            format!(
                "= {}: outside the legs' reach (thigh + shank = {reach_max}; a straight leg is singular, stay below)",
                r.leg_length_max_m
            ),
        );
    }
    if r.leg_length_min_m <= reach_min {
        v.add(
            "robot.leg_length_min_m",
            format!(
                "= {}: outside the legs' reach (|thigh - shank| = {reach_min})",
                r.leg_length_min_m
            ),
        );
    }
    if r.leg_length_min_m >= r.leg_length_max_m {
        v.add(
            "robot.leg_length_min_m",
            format!(
                "= {}: must be below leg_length_max_m = {}",
                r.leg_length_min_m, r.leg_length_max_m
            ),
        );
    }
    if !(r.leg_length_nominal_m > r.leg_length_min_m && r.leg_length_nominal_m < r.leg_length_max_m)
    {
        v.add(
            "robot.leg_length_nominal_m",
            format!(
                "= {}: must lie within (leg_length_min_m, leg_length_max_m) = ({}, {})",
                r.leg_length_nominal_m, r.leg_length_min_m, r.leg_length_max_m
            ),
        );
    }
    v.range("robot.hip_frontal_range_rad", &r.hip_frontal_range_rad);
    v.range("robot.hip_sagittal_range_rad", &r.hip_sagittal_range_rad);
    v.range("robot.knee_range_rad", &r.knee_range_rad);
    if r.knee_range_rad[0] < 0.0 {
        v.add(
            "robot.knee_range_rad",
            format!(
                "= {:?}: the knee bends one way only (min must be >= 0)",
                r.knee_range_rad
            ),
        );
    }
    v.positive("robot.max_joint_rate_rad_s", r.max_joint_rate_rad_s);
    v.positive("robot.max_thrust_n", r.max_thrust_n);
}

fn ground(c: &Config, v: &mut V) {
    let g = &c.ground;
    v.positive("ground.stiffness_n_m", g.stiffness_n_m);
    v.non_negative("ground.damping_n_s_m", g.damping_n_s_m);
    v.non_negative("ground.mu_coulomb", g.mu_coulomb);
    v.non_negative("ground.mu_static", g.mu_static);
    if g.mu_static.is_finite() && g.mu_coulomb.is_finite() && g.mu_static < g.mu_coulomb {
        v.add(
            "ground.mu_static",
            format!(
                "= {}: below ground.mu_coulomb = {} (Stribeck friction falls from the static to the Coulomb level)",
                g.mu_static, g.mu_coulomb
            ),
        );
    }
    v.non_negative("ground.mu_viscous_n_s_m", g.mu_viscous_n_s_m);
    v.non_negative("ground.shear_stiffness_1_m", g.shear_stiffness_1_m);
    v.non_negative("ground.shear_damping_s_m", g.shear_damping_s_m);
    v.positive("ground.stribeck_velocity_m_s", g.stribeck_velocity_m_s);
    v.positive("ground.sign_smoothing_m_s", g.sign_smoothing_m_s);
    if g.sign_smoothing_m_s.is_finite()
        && g.stribeck_velocity_m_s.is_finite()
        && g.sign_smoothing_m_s >= g.stribeck_velocity_m_s
    {
        v.add(
            "ground.sign_smoothing_m_s",
            format!(
                "= {}: must be well below stribeck_velocity_m_s = {} (it would smooth the Stribeck peak away)",
                g.sign_smoothing_m_s, g.stribeck_velocity_m_s
            ),
        );
    }
}

fn sim(c: &Config, v: &mut V) {
    let s = &c.sim;
    v.positive("sim.rate_hz", s.rate_hz);
    if s.substeps == 0 || s.substeps > 1000 {
        v.add(
            "sim.substeps",
            format!("= {}: must be within [1, 1000]", s.substeps),
        );
    }
    if s.stick_slip_substeps == 0 || s.stick_slip_substeps > 1000 {
        v.add(
            "sim.stick_slip_substeps",
            format!("= {}: must be within [1, 1000]", s.stick_slip_substeps),
        );
    }
    if s.stick_slip_touchdown_substeps > 1000 {
        v.add(
            "sim.stick_slip_touchdown_substeps",
            format!(
                "= {}: must be within [0, 1000]",
                s.stick_slip_touchdown_substeps
            ),
        );
    }
    v.positive("sim.drive_bandwidth_hz", s.drive_bandwidth_hz);
    v.positive("sim.drive_damping_ratio", s.drive_damping_ratio);
    v.positive("sim.command_timeout_ms", s.command_timeout_ms);
    v.within("sim.fan_lag_ms", s.fan_lag_ms, 0.0, 1000.0);
    if s.rate_hz.is_finite()
        && c.controller.rate_hz.is_finite()
        && s.rate_hz != c.controller.rate_hz
    {
        v.add(
            "sim.rate_hz",
            format!(
                "= {}: must equal controller.rate_hz = {} (lockstep pairs one plant tick with one controller tick)",
                s.rate_hz, c.controller.rate_hz
            ),
        );
    }
    let i = &s.imu;
    v.non_negative(
        "sim.imu.accel_noise_density_m_s2_sqrt_hz",
        i.accel_noise_density_m_s2_sqrt_hz,
    );
    v.non_negative("sim.imu.accel_bias_m_s2", i.accel_bias_m_s2);
    v.non_negative(
        "sim.imu.accel_bias_walk_m_s3_sqrt_hz",
        i.accel_bias_walk_m_s3_sqrt_hz,
    );
    v.non_negative(
        "sim.imu.gyro_noise_density_rad_s_sqrt_hz",
        i.gyro_noise_density_rad_s_sqrt_hz,
    );
    v.non_negative("sim.imu.gyro_bias_rad_s", i.gyro_bias_rad_s);
    v.within("sim.imu.attitude_error_rad", i.attitude_error_rad, 0.0, 0.1);
}

fn ipc(c: &Config, v: &mut V) {
    let p = &c.ipc.prefix;
    if p.is_empty()
        || p.len() > 32
        || !p
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-' || ch == '.')
    {
        v.add(
            "ipc.prefix",
            format!("= {p:?}: 1..32 characters of [A-Za-z0-9_.-] (it becomes part of file names)"),
        );
    }
    v.within("ipc.status_rate_hz", c.ipc.status_rate_hz, 0.1, 100.0);
}

fn realtime(c: &Config, v: &mut V) {
    if c.realtime.required && !c.realtime.lock_memory {
        v.add(
            "realtime.required",
            "= true but realtime.lock_memory = false: required real time includes locked memory",
        );
    }
    for (name, p) in [
        ("controller", &c.realtime.controller),
        ("plant", &c.realtime.plant),
        ("can", &c.realtime.can),
        ("mavlink", &c.realtime.mavlink),
    ] {
        if c.realtime.required && p.priority == 0 {
            v.add(
                format!("realtime.{name}.priority"),
                "= 0 (no SCHED_FIFO) but realtime.required = true",
            );
        }
        if p.priority > 99 {
            v.add(
                format!("realtime.{name}.priority"),
                format!(
                    "= {}: SCHED_FIFO priorities are 1..99 (0 = off)",
                    p.priority
                ),
            );
        }
        if let Some(cpu) = p.cpus.iter().find(|&&c| c >= 1024) {
            v.add(
                format!("realtime.{name}.cpus"),
                format!("= {cpu}: not a CPU number"),
            );
        }
    }
}

fn logging(c: &Config, v: &mut V) {
    let l = c.logging.level.to_ascii_lowercase();
    if !["error", "warn", "info", "debug", "trace", "off"].contains(&l.as_str()) {
        v.add(
            "logging.level",
            format!(
                "= {:?}: one of error, warn, info, debug, trace, off",
                c.logging.level
            ),
        );
    }
}
