//! `[controller]`: rates, the stand, the gait, the ERG, attitude and allocation, the observer,
//! the estimator and the safety limits.

use super::V;
use crate::Config;

/// Every check of `[controller]`, in the order of its tables.
pub(super) fn controller(c: &Config, v: &mut V) {
    stand(c, v);
    gait(c, v);
    erg(c, v);
    attitude(c, v);
    observer(c, v);
    estimator(c, v);
    safety(c, v);
}

/// The rate, the friction coefficient, the body height and the stand-up.
fn stand(c: &Config, v: &mut V) {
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
}

/// `[controller.gait]`.
fn gait(c: &Config, v: &mut V) {
    let k = &c.controller;
    let r = &c.robot;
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
    // The lift and the landing share the swing; at least a fifth of it travels.
    let lift_max = (0.8 - g.landing_share).max(0.0) * g.step_time_s;
    if !(g.lift_time_s.is_finite() && g.lift_time_s >= 0.0 && g.lift_time_s <= lift_max) {
        v.add(
            "controller.gait.lift_time_s",
            format!(
                "= {}: must be within [0, {lift_max}] s (with the landing's share of the swing, \
                 {} of step_time_s = {} s, it leaves at least 0.2 of the swing to travel)",
                g.lift_time_s, g.landing_share, g.step_time_s
            ),
        );
    }
    v.within("controller.gait.lift_height_m", g.lift_height_m, 0.0, 0.05);
}

/// `[controller.erg]`.
fn erg(c: &Config, v: &mut V) {
    let k = &c.controller;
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
}

/// `[controller.attitude]` and `[controller.allocation]`.
fn attitude(c: &Config, v: &mut V) {
    let k = &c.controller;
    let r = &c.robot;
    for (i, x) in k.attitude.kp_n_m_per_rad.iter().enumerate() {
        v.non_negative(&format!("controller.attitude.kp_n_m_per_rad[{i}]"), *x);
    }
    for (i, x) in k.attitude.kd_n_m_s_per_rad.iter().enumerate() {
        v.non_negative(&format!("controller.attitude.kd_n_m_s_per_rad[{i}]"), *x);
    }
    let a = &k.attitude;
    v.within("controller.attitude.fan_lag_ms", a.fan_lag_ms, 0.0, 1000.0);
    v.within(
        "controller.attitude.fan_lead_filter_ms",
        a.fan_lead_filter_ms,
        0.1,
        1000.0,
    );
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
}

/// `[controller.observer]`.
fn observer(c: &Config, v: &mut V) {
    let k = &c.controller;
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
    v.positive("controller.observer.load_on_n", k.observer.load_on_n);
    v.non_negative("controller.observer.load_off_n", k.observer.load_off_n);
    if k.observer.load_off_n >= k.observer.load_on_n {
        v.add(
            "controller.observer.load_off_n",
            format!(
                "= {}: must be below controller.observer.load_on_n = {} (the hysteresis)",
                k.observer.load_off_n, k.observer.load_on_n
            ),
        );
    }
}

/// `[controller.estimator]`.
fn estimator(c: &Config, v: &mut V) {
    let k = &c.controller;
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
    v.non_negative(
        "controller.estimator.ground_stiffness_n_m",
        e.ground_stiffness_n_m,
    );
    v.non_negative(
        "controller.estimator.ground_damping_n_s_m",
        e.ground_damping_n_s_m,
    );
}

/// `[controller.safety]`.
fn safety(c: &Config, v: &mut V) {
    let k = &c.controller;
    let ts = 1.0 / k.rate_hz;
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
