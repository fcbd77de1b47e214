//! What the processes refuse at start, as configuration issues: one function that
//! `husky check-config`, every process subcommand (`controller`, `plant-sim`, `can-driver`,
//! `can-sim`, `mavlink-bridge`, `sim`) and `husky run` call ([`load`]) before they start
//! anything, so that "ok" from check-config means the services start. The operator commands
//! (`status`, `top`, `cmd`, `swap`) check the values only: they start nothing, and an operator
//! may not be allowed to read, say, the signing key file.
//!
//! [`husky_config::Config::validate`] holds the rules that need nothing but the values. This
//! module adds the ones whose code lives in the process crates, by calling that code itself
//! (nothing is re-implemented here, so the two cannot drift apart):
//! - `sim.substeps`, `sim.stick_slip_substeps`: the plant's bounds on its sub-step, RK4's
//!   stability on the smoothed friction and the stick-slip step's on the ground springs
//!   ([`husky_plant_sim::Plant::new`]), for the integrator that runs.
//! - `mavlink.url`: the bridge's parser ([`husky_mavlink_bridge::LinkAddress::parse`]): a serial
//!   URL without its baud rate, a port that is not a number.
//! - `mavlink.signing_key_file`: the bridge's key loader
//!   ([`husky_mavlink_bridge::SigningKey::from_file`]): missing, not a regular file, readable by
//!   group or others, not 32 bytes.
//! - `can.bus[i]`: the CAN driver's bus plan ([`husky_can_driver::BusMaster::new`]): the
//!   worst-case bus load over `can.load_limit_pct`, a cycle 0x60C2 cannot express.
//! - `can.bus[i].cycle_hz`: a bus whose JointState comes no faster than the controller's
//!   staleness limit (`controller.safety.stale_after_ms`) would keep the controller in Hold.
//! - `can.drive`: in a configuration for the robot's drives (a bus on `socketcan`), every one of
//!   the 12 joints has a drive. An overlay's `[[can.drive]]` replaces the whole array of the
//!   defaults (docs/configuration.md), so one table there leaves eleven joints undriven.
//!
//! What depends on the machine rather than the file stays a start-time refusal of the process
//! alone: a missing CAN interface, another process already publishing JointState or
//! BodyState, SCHED_FIFO refused under `realtime.required`.

use std::path::Path;

use husky_config::{CanTransportKind, Config, ConfigError, ConfigIssue};

/// The start-time issues of `c` (a configuration that already passed `validate()`).
pub fn start_issues(c: &Config) -> Vec<ConfigIssue> {
    let mut out = Vec::new();
    let mut add = |key: String, message: String| out.push(ConfigIssue { key, message });

    let substeps = match husky_plant_sim::Plant::new(c) {
        Err(e @ husky_plant_sim::PlantError::SubstepTooLong { .. }) => {
            Some(("sim.substeps", c.sim.substeps, e))
        }
        Err(e @ husky_plant_sim::PlantError::ContactSubstepTooLong { .. }) => {
            Some(("sim.stick_slip_substeps", c.sim.stick_slip_substeps, e))
        }
        _ => None,
    };
    if let Some((key, n, e)) = substeps {
        let text = e.to_string();
        let message = text
            .strip_prefix(&format!("{key} = {n}: "))
            .map(|rest| format!("= {n}: {rest}"))
            .unwrap_or(text);
        add(key.into(), message);
    }

    if let Err(e) = husky_mavlink_bridge::LinkAddress::parse(&c.mavlink.url) {
        add("mavlink.url".into(), e.to_string());
    }
    if !c.mavlink.signing_key_file.is_empty()
        && let Err(e) =
            husky_mavlink_bridge::SigningKey::from_file(Path::new(&c.mavlink.signing_key_file))
    {
        let text = e.to_string();
        let message = text
            .strip_prefix("mavlink.signing_key_file ")
            .map(str::to_string)
            .unwrap_or(text);
        add("mavlink.signing_key_file".into(), message);
    }

    match husky_can_driver::bus_configs(c) {
        Err(e) => add(e.key.clone(), format!("= {}: {}", e.value, e.why)),
        Ok(buses) => {
            for b in &buses {
                if let Err(e) = husky_can_driver::BusMaster::new(b) {
                    add(format!("can.bus[{}].cycle_hz", b.bus), e.to_string());
                }
            }
        }
    }
    let stale_ms = c.controller.safety.stale_after_ms;
    for (i, b) in c.can.bus.iter().enumerate() {
        let driven = c.can.drive.iter().any(|d| d.bus == i);
        let period_ms = 1e3 / b.cycle_hz;
        if driven && period_ms >= stale_ms {
            add(
                format!("can.bus[{i}].cycle_hz"),
                format!(
                    "= {}: a JointState every {period_ms:.2} ms is not fresher than \
                     controller.safety.stale_after_ms = {stale_ms} ms: the controller would never \
                     leave Hold; raise cycle_hz above {:.1} or the staleness limit",
                    b.cycle_hz,
                    1e3 / stale_ms
                ),
            );
        }
    }
    let hardware = c
        .can
        .bus
        .iter()
        .any(|b| b.transport == CanTransportKind::Socketcan);
    if hardware {
        let undriven: Vec<String> = (0..12)
            .filter(|j| !c.can.drive.iter().any(|d| d.joint == *j))
            .map(|j| j.to_string())
            .collect();
        if !undriven.is_empty() {
            add(
                "can.drive".into(),
                format!(
                    "{} drive(s) leave joint(s) {} undriven on the robot's buses (socketcan); an \
                     overlay's [[can.drive]] replaces the whole array of the defaults, so list \
                     all twelve (docs/configuration.md)",
                    c.can.drive.len(),
                    undriven.join(", ")
                ),
            );
        }
    }
    out
}

/// [`Config::load`] followed by [`start_issues`]: the configuration every `husky` subcommand
/// runs on, or every reason a process would refuse it.
pub fn load<P: AsRef<Path>>(paths: &[P]) -> Result<Config, ConfigError> {
    let c = Config::load(paths)?;
    let issues = start_issues(&c);
    if issues.is_empty() {
        Ok(c)
    } else {
        Err(ConfigError::Invalid {
            origin: Config::origin_of(paths),
            issues,
        })
    }
}
