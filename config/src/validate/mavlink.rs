//! `[mavlink]`: the link, the EDFs' outputs, the thrust calibration and the autopilot's
//! failsafe parameters.

use std::collections::HashSet;

use super::V;
use crate::Config;

/// Every check of `[mavlink]`.
pub(super) fn mavlink(c: &Config, v: &mut V) {
    link(c, v);
    outputs(c, v);
    calibration(c, v);
    autopilot(c, v);
}

/// The URL, the ids, the rates and the timeouts.
fn link(c: &Config, v: &mut V) {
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
}

/// The EDFs' actuator indices and RC channels.
fn outputs(c: &Config, v: &mut V) {
    let m = &c.mavlink;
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
}

/// The thrust calibration table.
fn calibration(c: &Config, v: &mut V) {
    let m = &c.mavlink;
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
}

/// The autopilot failsafe parameters (husky-mavlink-bridge refuses to arm without them).
fn autopilot(c: &Config, v: &mut V) {
    let m = &c.mavlink;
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
