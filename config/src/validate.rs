//! Value checks: every rule adds one [`ConfigIssue`] naming the key and the value.

use std::collections::HashSet;
use std::net::Ipv4Addr;

use crate::{CanTransportKind, Config, ConfigIssue};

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
    v.non_negative("record.live_max_hz", r.live_max_hz);
    for (i, e) in r.live_channel_hz.iter().enumerate() {
        if let Err(why) = crate::parse_live_entry(e) {
            v.add(format!("record.live_channel_hz[{i}]"), why);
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

fn controller(c: &Config, v: &mut V) {
    let k = &c.controller;
    v.within("controller.rate_hz", k.rate_hz, 10.0, 20_000.0);
    v.within("controller.mu", k.mu, 0.01, 2.0);
    let r = &c.robot;
    if !(k.body_height_m > r.leg_length_min_m && k.body_height_m < r.leg_length_max_m) {
        v.add(
            "controller.body_height_m",
            format!(
                "= {}: outside the legs' reach (leg length {}..{} m)",
                k.body_height_m, r.leg_length_min_m, r.leg_length_max_m
            ),
        );
    }
    v.positive("controller.stand_up_time_s", k.stand_up_time_s);

    let g = &k.gait;
    v.within("controller.gait.step_time_s", g.step_time_s, 0.05, 5.0);
    v.within("controller.gait.duty", g.duty, 0.3, 0.9);
    v.within("controller.gait.swing_height_m", g.swing_height_m, 0.0, 0.2);
    v.non_negative("controller.gait.raibert_gain_s", g.raibert_gain_s);
    v.non_negative("controller.gait.roll_gain_m_per_rad", g.roll_gain_m_per_rad);
    v.within(
        "controller.gait.max_step_m",
        g.max_step_m,
        0.0,
        r.leg_length_max_m,
    );
    v.non_negative("controller.gait.stand_phase_s", g.stand_phase_s);
    v.within(
        "controller.gait.touchdown_depth_m",
        g.touchdown_depth_m,
        -0.01,
        0.05,
    );
    v.within("controller.gait.landing_share", g.landing_share, 0.0, 0.8);
    v.within(
        "controller.gait.landing_speed_m_s",
        g.landing_speed_m_s,
        0.0,
        1.0,
    );

    let e = &k.erg;
    v.positive("controller.erg.kappa", e.kappa);
    v.positive("controller.erg.eta", e.eta);
    v.non_negative("controller.erg.delta_box", e.delta_box);
    v.non_negative("controller.erg.delta_n", e.delta_n);
    if !(e.zeta.is_finite() && e.zeta > e.delta_box) {
        v.add(
            "controller.erg.zeta",
            format!("= {}: must exceed delta_box = {}", e.zeta, e.delta_box),
        );
    }
    v.within("controller.erg.horizon_s", e.horizon_s, 1.0e-3, 5.0);
    v.positive("controller.erg.prediction_step_s", e.prediction_step_s);
    if e.prediction_step_s > e.horizon_s {
        v.add(
            "controller.erg.prediction_step_s",
            format!(
                "= {}: longer than horizon_s = {}",
                e.prediction_step_s, e.horizon_s
            ),
        );
    } else if e.horizon_s / e.prediction_step_s > 1000.0 {
        v.add(
            "controller.erg.prediction_step_s",
            format!(
                "= {}: more than 1000 prediction steps over horizon_s = {}",
                e.prediction_step_s, e.horizon_s
            ),
        );
    }
    v.within(
        "controller.erg.v_max_m_s",
        e.v_max_m_s,
        0.0,
        ipc_types_max_speed(),
    );
    v.non_negative("controller.erg.min_normal_force_n", e.min_normal_force_n);
    v.within(
        "controller.erg.tracking_bandwidth_hz",
        e.tracking_bandwidth_hz,
        0.1,
        1000.0,
    );
    v.within(
        "controller.erg.tracking_damping",
        e.tracking_damping,
        0.01,
        1.0,
    );

    for (i, x) in k.attitude.kp_n_m_per_rad.iter().enumerate() {
        v.non_negative(&format!("controller.attitude.kp_n_m_per_rad[{i}]"), *x);
    }
    for (i, x) in k.attitude.kd_n_m_s_per_rad.iter().enumerate() {
        v.non_negative(&format!("controller.attitude.kd_n_m_s_per_rad[{i}]"), *x);
    }
    let b = k.allocation.bias_thrust_n;
    if r.max_thrust_n > 0.0 && !(b.is_finite() && b >= 0.0 && b <= r.max_thrust_n) {
        v.add(
            "controller.allocation.bias_thrust_n",
            format!(
                "= {b}: must be within [0, robot.max_thrust_n = {}]",
                r.max_thrust_n
            ),
        );
    }

    let ko = k.observer.gain;
    let ts = 1.0 / k.rate_hz;
    if !(ko.is_finite() && ko > 0.0) {
        v.add(
            "controller.observer.gain",
            format!("= {ko}: must be positive"),
        );
    } else if ko * ts >= 2.0 {
        v.add(
            "controller.observer.gain",
            format!(
                "= {ko}: K_O * Ts = {:.3} must be below 2 at controller.rate_hz = {} (the discrete observer diverges)",
                ko * ts,
                k.rate_hz
            ),
        );
    }
    v.non_negative(
        "controller.observer.contact_threshold_n",
        k.observer.contact_threshold_n,
    );
    let e = &k.estimator;
    v.positive(
        "controller.estimator.accel_noise_m_s2_sqrt_hz",
        e.accel_noise_m_s2_sqrt_hz,
    );
    v.positive(
        "controller.estimator.position_noise_m_s_sqrt_hz",
        e.position_noise_m_s_sqrt_hz,
    );
    v.positive(
        "controller.estimator.foot_noise_m_s_sqrt_hz",
        e.foot_noise_m_s_sqrt_hz,
    );
    v.positive(
        "controller.estimator.kinematic_position_noise_m",
        e.kinematic_position_noise_m,
    );
    v.positive(
        "controller.estimator.kinematic_velocity_noise_m_s",
        e.kinematic_velocity_noise_m_s,
    );
    v.positive(
        "controller.estimator.kinematic_vertical_velocity_noise_m_s",
        e.kinematic_vertical_velocity_noise_m_s,
    );
    v.positive(
        "controller.estimator.initial_position_std_m",
        e.initial_position_std_m,
    );
    v.positive(
        "controller.estimator.initial_velocity_std_m_s",
        e.initial_velocity_std_m_s,
    );
    v.positive(
        "controller.estimator.gyro_bias_noise_rad_s_sqrt_hz",
        e.gyro_bias_noise_rad_s_sqrt_hz,
    );
    v.positive(
        "controller.estimator.initial_gyro_bias_std_rad_s",
        e.initial_gyro_bias_std_rad_s,
    );
    v.positive("controller.safety.stale_after_ms", k.safety.stale_after_ms);
    if k.safety.stale_after_ms.is_finite() && k.safety.stale_after_ms * 1e-3 < ts {
        v.add(
            "controller.safety.stale_after_ms",
            format!(
                "= {}: shorter than one controller tick",
                k.safety.stale_after_ms
            ),
        );
    }
    v.positive(
        "controller.safety.body_stale_after_ms",
        k.safety.body_stale_after_ms,
    );
    if k.safety.body_stale_after_ms.is_finite() && k.safety.body_stale_after_ms * 1e-3 < ts {
        v.add(
            "controller.safety.body_stale_after_ms",
            format!(
                "= {}: shorter than one controller tick",
                k.safety.body_stale_after_ms
            ),
        );
    }
    if k.safety.recover_ticks == 0 {
        v.add("controller.safety.recover_ticks", "= 0: must be at least 1");
    }
    v.within(
        "controller.safety.max_tilt_rad",
        k.safety.max_tilt_rad,
        0.05,
        1.5,
    );
    v.within(
        "controller.safety.max_ref_error_m",
        k.safety.max_ref_error_m,
        0.001,
        0.5,
    );
}

/// The operator speed limit of the IPC contract (ipc-types `MAX_OPERATOR_SPEED`).
fn ipc_types_max_speed() -> f64 {
    2.0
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

fn can(c: &Config, v: &mut V) {
    let k = &c.can;
    v.within("can.load_limit_pct", k.load_limit_pct, 1.0, 100.0);
    if k.heartbeat_period_ms == 0 || k.heartbeat_period_ms > 65_535 {
        v.add(
            "can.heartbeat_period_ms",
            format!(
                "= {}: must be within [1, 65535] (0x1017 is a u16)",
                k.heartbeat_period_ms
            ),
        );
    }
    if k.sdo_timeout_ms == 0 {
        v.add("can.sdo_timeout_ms", "= 0: must be positive");
    }
    if k.master_node_id == 0 || k.master_node_id > 127 {
        let m = k.master_node_id;
        v.add(
            "can.master_node_id",
            format!("= {m}: must be within [1, 127]"),
        );
    } else if let Some(i) = k.drive.iter().position(|d| d.node_id == k.master_node_id) {
        let m = k.master_node_id;
        v.add(
            "can.master_node_id",
            format!("= {m}: can.drive[{i}] uses it"),
        );
    }
    if k.master_heartbeat_ms == 0 || k.master_heartbeat_ms > 65_535 {
        let m = k.master_heartbeat_ms;
        v.add(
            "can.master_heartbeat_ms",
            format!("= {m}: must be within [1, 65535]"),
        );
    }
    if k.heartbeat_consumer_ms <= k.master_heartbeat_ms || k.heartbeat_consumer_ms > 65_535 {
        v.add(
            "can.heartbeat_consumer_ms",
            format!(
                "= {}: must exceed master_heartbeat_ms = {} (CiA 301) and fit 0x1016 (65535)",
                k.heartbeat_consumer_ms, k.master_heartbeat_ms
            ),
        );
    }
    if k.exit_timeout_ms == 0 {
        v.add("can.exit_timeout_ms", "= 0: must be positive");
    }
    if k.boot_timeout_ms == 0 {
        v.add("can.boot_timeout_ms", "= 0: must be positive");
    }
    v.positive("can.command_hold_ms", k.command_hold_ms);
    if !(k.quick_stop_ms.is_finite() && k.quick_stop_ms > k.command_hold_ms) {
        v.add(
            "can.quick_stop_ms",
            format!(
                "= {}: must exceed command_hold_ms = {}",
                k.quick_stop_ms, k.command_hold_ms
            ),
        );
    }
    const BITRATES: [u32; 4] = [125_000, 250_000, 500_000, 1_000_000];
    let mut ifaces = HashSet::new();
    let mut udp = HashSet::new();
    for (i, b) in k.bus.iter().enumerate() {
        if b.interface.is_empty() || b.interface.len() > 15 {
            v.add(
                format!("can.bus[{i}].interface"),
                format!("= {:?}: 1..15 characters (IFNAMSIZ)", b.interface),
            );
        }
        if !ifaces.insert(b.interface.clone()) {
            v.add(
                format!("can.bus[{i}].interface"),
                format!("= {:?}: used twice", b.interface),
            );
        }
        if !BITRATES.contains(&b.bitrate) {
            v.add(
                format!("can.bus[{i}].bitrate"),
                format!("= {}: must be one of {BITRATES:?}", b.bitrate),
            );
        }
        v.within(&format!("can.bus[{i}].cycle_hz"), b.cycle_hz, 1.0, 4000.0);
        if b.transport == CanTransportKind::UdpMulticast {
            match b.udp_group.parse::<Ipv4Addr>() {
                Ok(g) if g.is_multicast() => {}
                _ => v.add(
                    format!("can.bus[{i}].udp_group"),
                    format!(
                        "= {:?}: must be an IPv4 multicast address (224.0.0.0/4)",
                        b.udp_group
                    ),
                ),
            }
            if b.udp_port == 0 {
                v.add(
                    format!("can.bus[{i}].udp_port"),
                    "= 0: must be within [1, 65535]",
                );
            }
            if !udp.insert((b.udp_group.clone(), b.udp_port)) {
                v.add(
                    format!("can.bus[{i}].udp_port"),
                    format!(
                        "= {}: group {} and port used twice (the two buses would be one)",
                        b.udp_port, b.udp_group
                    ),
                );
            }
        }
    }
    let mut joints = [false; 12];
    let mut nodes = HashSet::new();
    for (i, d) in k.drive.iter().enumerate() {
        if d.node_id == 0 || d.node_id > 127 {
            v.add(
                format!("can.drive[{i}].node_id"),
                format!("= {}: must be within [1, 127]", d.node_id),
            );
        }
        if d.bus >= k.bus.len() {
            v.add(
                format!("can.drive[{i}].bus"),
                format!(
                    "= {}: there are only {} buses (can.bus)",
                    d.bus,
                    k.bus.len()
                ),
            );
        }
        if !nodes.insert((d.bus, d.node_id)) {
            v.add(
                format!("can.drive[{i}].node_id"),
                format!("= {}: used twice on bus {}", d.node_id, d.bus),
            );
        }
        if d.joint >= 12 {
            v.add(
                format!("can.drive[{i}].joint"),
                format!("= {}: must be within [0, 11]", d.joint),
            );
        } else if joints[d.joint] {
            v.add(
                format!("can.drive[{i}].joint"),
                format!("= {}: driven twice", d.joint),
            );
        } else {
            joints[d.joint] = true;
        }
        if let Some(g) = d.gear_ratio {
            v.positive(&format!("can.drive[{i}].gear_ratio"), g);
        }
        if d.counts_per_rev == Some(0) {
            v.add(
                format!("can.drive[{i}].counts_per_rev"),
                "= 0: must be positive",
            );
        }
        if let Some(dir) = d.direction
            && dir != 1
            && dir != -1
        {
            v.add(
                format!("can.drive[{i}].direction"),
                format!("= {dir}: must be 1 or -1"),
            );
        }
    }
    let dd = &k.drive_defaults;
    if dd.counts_per_rev == 0 {
        v.add("can.drive_defaults.counts_per_rev", "= 0: must be positive");
    }
    v.positive("can.drive_defaults.gear_ratio", dd.gear_ratio);
    if dd.direction != 1 && dd.direction != -1 {
        v.add(
            "can.drive_defaults.direction",
            format!("= {}: must be 1 or -1", dd.direction),
        );
    }
    if dd.rated_torque_mnm == 0 {
        v.add(
            "can.drive_defaults.rated_torque_mnm",
            "= 0: must be positive",
        );
    }
}

fn mavlink(c: &Config, v: &mut V) {
    let m = &c.mavlink;
    // The bridge's link supports exactly these (husky-mavlink-bridge `LinkAddress`).
    let ok_url = ["udpin:", "udpout:", "serial:"]
        .iter()
        .any(|p| m.url.starts_with(p) && m.url.len() > p.len());
    if !ok_url {
        v.add(
            "mavlink.url",
            format!(
                "= {:?}: expected udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD",
                m.url
            ),
        );
    }
    if m.system_id == 0 {
        v.add("mavlink.system_id", "= 0: must be within [1, 255]");
    }
    if m.component_id == 0 {
        v.add("mavlink.component_id", "= 0: must be within [1, 255]");
    }
    v.within("mavlink.thrust_rate_hz", m.thrust_rate_hz, 1.0, 1000.0);
    v.within("mavlink.heartbeat_rate_hz", m.heartbeat_rate_hz, 0.2, 10.0);
    v.within("mavlink.attitude_rate_hz", m.attitude_rate_hz, 1.0, 1000.0);
    v.within("mavlink.imu_rate_hz", m.imu_rate_hz, 1.0, 1000.0);
    v.positive("mavlink.thrust_timeout_ms", m.thrust_timeout_ms);
    if !(m.disarm_timeout_ms.is_finite() && m.disarm_timeout_ms > m.thrust_timeout_ms) {
        v.add(
            "mavlink.disarm_timeout_ms",
            format!(
                "= {}: must exceed thrust_timeout_ms = {}",
                m.disarm_timeout_ms, m.thrust_timeout_ms
            ),
        );
    }
    v.positive("mavlink.heartbeat_timeout_ms", m.heartbeat_timeout_ms);
    v.positive("mavlink.sample_timeout_ms", m.sample_timeout_ms);
    v.positive("mavlink.ack_timeout_ms", m.ack_timeout_ms);
    if m.command_retries > 10 {
        v.add(
            "mavlink.command_retries",
            format!("= {}: must be within [0, 10]", m.command_retries),
        );
    }
    for (key, xs, hi) in [
        ("mavlink.actuator_index", &m.actuator_index, 6u8),
        ("mavlink.rc_channel", &m.rc_channel, 18u8),
    ] {
        for (i, a) in xs.iter().enumerate() {
            if !(1..=hi).contains(a) {
                v.add(
                    format!("{key}[{i}]"),
                    format!("= {a}: must be within [1, {hi}]"),
                );
            } else if xs[..i].contains(a) {
                v.add(format!("{key}[{i}]"), format!("= {a}: used by two EDFs"));
            }
        }
    }
    let n = m.calibration_thrust_n.len();
    if n > 16 {
        v.add(
            "mavlink.calibration_thrust_n",
            format!("has {n} points: at most 16"),
        );
    }
    let mono = |xs: &[f64], strict: bool| {
        xs.iter().all(|x| x.is_finite())
            && xs
                .windows(2)
                .all(|w| if strict { w[1] > w[0] } else { w[1] >= w[0] })
    };
    if n < 2 || !mono(&m.calibration_thrust_n, true) || m.calibration_thrust_n[0] < 0.0 {
        v.add(
            "mavlink.calibration_thrust_n",
            format!(
                "= {:?}: at least 2 points, non-negative and strictly increasing",
                m.calibration_thrust_n
            ),
        );
    }
    for (key, xs, lo, hi) in [
        (
            "mavlink.calibration_command",
            &m.calibration_command,
            0.0,
            1.0,
        ),
        (
            "mavlink.calibration_pwm_us",
            &m.calibration_pwm_us,
            800.0,
            2200.0,
        ),
    ] {
        if xs.len() != n {
            v.add(
                key,
                format!("has {} points but calibration_thrust_n has {n}", xs.len()),
            );
        } else if !mono(xs, false) || xs.iter().any(|x| *x < lo || *x > hi) {
            v.add(
                key,
                format!("= {xs:?}: must be increasing and within [{lo}, {hi}]"),
            );
        }
    }
    if let Some(last) = m.calibration_thrust_n.last()
        && *last < c.robot.max_thrust_n - 1e-9
    {
        v.add(
            "mavlink.calibration_thrust_n",
            format!(
                "= {:?}: must reach robot.max_thrust_n = {} (the controller may ask for it)",
                m.calibration_thrust_n, c.robot.max_thrust_n
            ),
        );
    }
    // The autopilot failsafe parameters (husky-mavlink-bridge refuses to arm without them).
    if ![6, 18].contains(&m.heartbeat_mav_type) {
        v.add(
            "mavlink.heartbeat_mav_type",
            format!(
                "= {}: 6 (GCS) or 18 (onboard controller)",
                m.heartbeat_mav_type
            ),
        );
    }
    for (key, list) in [
        ("mavlink.px4_params", &m.px4_params),
        ("mavlink.ardupilot_params", &m.ardupilot_params),
    ] {
        let active = key == m.autopilot_param_entries().0;
        if list.len() > crate::MAX_AUTOPILOT_PARAMS || (active && list.is_empty()) {
            v.add(
                key,
                format!(
                    "has {} entries: 1 to {} for the configured backend (the bridge arms only \
                     once the autopilot confirmed them)",
                    list.len(),
                    crate::MAX_AUTOPILOT_PARAMS
                ),
            );
        }
        let mut seen = HashSet::new();
        for (i, e) in list.iter().enumerate() {
            match crate::AutopilotParam::parse(e) {
                Err(why) => v.add(format!("{key}[{i}]"), why),
                Ok(p) if !seen.insert(p.id) => {
                    v.add(format!("{key}[{i}]"), format!("{e:?}: named twice"))
                }
                Ok(p) if p.name() == "SYSID_MYGCS" && p.value != f32::from(m.system_id) => v.add(
                    format!("{key}[{i}]"),
                    format!(
                        "{e:?}: must be mavlink.system_id = {} (ArduPilot takes RC overrides \
                         only from SYSID_MYGCS)",
                        m.system_id
                    ),
                ),
                Ok(_) => {}
            }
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
