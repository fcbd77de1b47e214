//! The configuration of the whole Husky Carbon stack: one TOML schema, one validation.
//!
//! The defaults ship as `config/husky.toml` and are compiled into the binary ([`DEFAULT_TOML`]),
//! so every process runs with no file. A user file is laid over the defaults key by key (tables
//! merge, every other value, arrays included, replaces), then the result is deserialised with
//! `deny_unknown_fields` everywhere and validated. Every problem becomes one line that names the
//! key path and the value: `controller.observer.gain = 5000: K_O * Ts = 2.5 must be below 2`.

#![warn(missing_docs)]

pub mod fsio;
mod integrator;
mod schema;
mod validate;

use std::fmt;
use std::path::Path;

pub use integrator::Integrator;
pub use schema::*;

/// The shipped defaults, `config/husky.toml`, compiled in.
pub const DEFAULT_TOML: &str = include_str!("../husky.toml");

/// The longest configuration file read, bytes (the shipped one is about 20 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The longest message text shown per problem, characters: a value pasted by mistake (a 10 MB
/// string) is cut, with its length, instead of flooding the terminal or the journal.
pub const MAX_MESSAGE_CHARS: usize = 300;

/// `s`, cut to [`MAX_MESSAGE_CHARS`] characters with the number of bytes left out.
pub fn clip(s: &str) -> std::borrow::Cow<'_, str> {
    match s.char_indices().nth(MAX_MESSAGE_CHARS) {
        None => std::borrow::Cow::Borrowed(s),
        Some((at, _)) => {
            std::borrow::Cow::Owned(format!("{}... ({} more bytes)", &s[..at], s.len() - at))
        }
    }
}

/// One problem with a configuration: the key path and what is wrong with its value.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigIssue {
    /// Dotted key path, e.g. `robot.mass_kg` or `can.drive[3].node_id`.
    pub key: String,
    /// What is wrong, including the value.
    pub message: String,
}

impl fmt::Display for ConfigIssue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", clip(&self.key), clip(&self.message))
    }
}

/// Why a configuration could not be loaded.
#[derive(Debug, Clone, PartialEq)]
pub enum ConfigError {
    /// The file could not be read.
    Io {
        /// The path.
        path: String,
        /// The OS error.
        reason: String,
    },
    /// Not TOML.
    Syntax {
        /// Where it came from.
        origin: String,
        /// The parser's message (with line and column).
        reason: String,
    },
    /// Valid TOML that does not fit the schema, or values that fail validation.
    Invalid {
        /// Where it came from.
        origin: String,
        /// One entry per problem.
        issues: Vec<ConfigIssue>,
    },
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, reason } => write!(f, "cannot read {path}: {reason}"),
            Self::Syntax { origin, reason } => {
                write!(f, "{origin}: not valid TOML: {}", clip(reason.trim_end()))
            }
            Self::Invalid { origin, issues } => {
                for (i, issue) in issues.iter().enumerate() {
                    if i > 0 {
                        writeln!(f)?;
                    }
                    write!(f, "{origin}: {issue}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for ConfigError {}

impl ConfigError {
    /// The issues, for an `Invalid` error (empty otherwise).
    pub fn issues(&self) -> &[ConfigIssue] {
        match self {
            Self::Invalid { issues, .. } => issues,
            _ => &[],
        }
    }
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>()
        .map_err(|e| ConfigError::Syntax {
            origin: origin.to_string(),
            reason: e.to_string(),
        })
}

impl Config {
    /// The compiled-in defaults. They are validated by the test suite, so this cannot fail.
    pub fn defaults() -> Self {
        match Self::from_toml_str("", "defaults") {
            Ok(c) => c,
            // The shipped file is checked by `shipped_defaults_are_valid`; reaching this is a build bug.
            Err(e) => panic!("compiled-in config/husky.toml is invalid: {e}"),
        }
    }

    /// Lays `text` over the defaults, deserialises and validates. `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::from_layers(&[(text, origin)], origin)
    }

    /// Lays each `(text, origin)` over the defaults and the layers before it, in order (a later
    /// layer's key wins; a table merges key by key, any other value, an array of tables such as
    /// `[[can.bus]]` included, is replaced whole), then deserialises and validates. A syntax error
    /// names its layer's origin; a value error names `origin`.
    fn from_layers(layers: &[(&str, &str)], origin: &str) -> Result<Self, ConfigError> {
        let mut base = parse_table(DEFAULT_TOML, "compiled-in defaults")?;
        for (text, o) in layers {
            merge(&mut base, parse_table(text, o)?);
        }
        let value = toml::Value::Table(base);
        let config: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            let key = e.path().to_string();
            ConfigError::Invalid {
                origin: origin.to_string(),
                issues: vec![ConfigIssue {
                    key: if key == "." {
                        "(top level)".into()
                    } else {
                        key
                    },
                    // toml appends "in `table`" on further lines: the key path already says it.
                    message: e
                        .into_inner()
                        .to_string()
                        .lines()
                        .next()
                        .unwrap_or("")
                        .to_string(),
                }],
            }
        })?;
        let issues = config.validate();
        if issues.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid {
                origin: origin.to_string(),
                issues,
            })
        }
    }

    /// The text of the configuration file `path` (a regular file of at most
    /// [`MAX_CONFIG_BYTES`], opened without blocking: see [`fsio`]).
    fn read_text(path: &Path) -> Result<String, ConfigError> {
        let io = |reason: String| ConfigError::Io {
            path: path.display().to_string(),
            reason,
        };
        let bytes =
            fsio::read_regular(path, MAX_CONFIG_BYTES, true).map_err(|e| io(e.to_string()))?;
        String::from_utf8(bytes).map_err(|e| {
            io(format!(
                "not UTF-8 text (byte {} is invalid)",
                e.utf8_error().valid_up_to()
            ))
        })
    }

    /// Loads the files `paths` laid over the defaults in order, each over the ones before it (a
    /// later file's keys win: `--config husky.toml --config hil.toml`); none: the compiled-in
    /// defaults. Errors name the file (a syntax error) or [`Self::origin_of`] the files.
    pub fn load<P: AsRef<Path>>(paths: &[P]) -> Result<Self, ConfigError> {
        let texts = paths
            .iter()
            .map(|p| Self::read_text(p.as_ref()))
            .collect::<Result<Vec<String>, ConfigError>>()?;
        let names: Vec<String> = paths
            .iter()
            .map(|p| p.as_ref().display().to_string())
            .collect();
        let layers: Vec<(&str, &str)> = texts
            .iter()
            .zip(&names)
            .map(|(t, n)| (t.as_str(), n.as_str()))
            .collect();
        Self::from_layers(&layers, &Self::origin_of(paths))
    }

    /// How errors and summaries name the configuration of `paths`: `defaults`, the file, or the
    /// files joined by ` + ` in the order they are laid.
    pub fn origin_of<P: AsRef<Path>>(paths: &[P]) -> String {
        if paths.is_empty() {
            return "defaults".into();
        }
        paths
            .iter()
            .map(|p| p.as_ref().display().to_string())
            .collect::<Vec<_>>()
            .join(" + ")
    }

    /// Every problem with the values (empty when valid).
    pub fn validate(&self) -> Vec<ConfigIssue> {
        validate::validate(self)
    }

    /// The controller's tick period, s.
    pub fn controller_period_s(&self) -> f64 {
        1.0 / self.controller.rate_hz
    }

    /// A one-line summary for `husky check-config`.
    pub fn summary(&self) -> String {
        format!(
            "mass {} kg, controller {} Hz (K_O Ts = {:.2}), sim {} Hz x {} RK4 sub-steps, \
             ground mu_c {} (controller believes {}), ERG {}, {} CAN buses / {} drives, \
             MAVLink {} via {}, iceoryx2 prefix {:?}",
            self.robot.mass_kg,
            self.controller.rate_hz,
            self.controller.observer.gain / self.controller.rate_hz,
            self.sim.rate_hz,
            self.sim.substeps,
            self.ground.mu_coulomb,
            self.controller.mu,
            if self.controller.erg.enabled {
                "on"
            } else {
                "off"
            },
            self.can.bus.len(),
            self.can.drive.len(),
            self.mavlink.backend.name(),
            self.mavlink.url,
            self.ipc.prefix,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_defaults_are_valid() {
        let c = Config::from_toml_str("", "defaults").unwrap();
        assert_eq!(c.robot.mass_kg, 8.0);
        assert_eq!(c.can.drive.len(), 12);
        assert!(c.validate().is_empty());
    }

    fn issue_keys(text: &str) -> Vec<String> {
        match Config::from_toml_str(text, "test.toml") {
            Ok(_) => vec![],
            Err(e) => e.issues().iter().map(|i| i.key.clone()).collect(),
        }
    }

    /// Files in a folder of this test's own, removed when dropped.
    struct Files(std::path::PathBuf);

    impl Files {
        fn new(tag: &str) -> Self {
            let d = std::env::temp_dir().join(format!("husky-config-{tag}-{}", std::process::id()));
            std::fs::create_dir_all(&d).unwrap();
            Files(d)
        }
        fn write(&self, name: &str, text: &str) -> std::path::PathBuf {
            let p = self.0.join(name);
            std::fs::write(&p, text).unwrap();
            p
        }
    }

    impl Drop for Files {
        fn drop(&mut self) {
            std::fs::remove_dir_all(&self.0).ok();
        }
    }

    #[test]
    fn files_are_laid_in_order_and_a_later_key_wins() {
        let d = Files::new("layers");
        let a = d.write("a.toml", "[robot]\nmass_kg = 9.5\nthigh_m = 0.31\n");
        let buses: String = (0..4)
            .map(|i| {
                format!(
                    "[[can.bus]]\ninterface = \"vcan{i}\"\nbitrate = 500000\ncycle_hz = 250.0\n\
                     transport = \"socketcan\"\n"
                )
            })
            .collect();
        let b = d.write("b.toml", &format!("[robot]\nmass_kg = 9.0\n{buses}"));
        let c = Config::load(&[&a, &b]).unwrap();
        assert_eq!(c.robot.mass_kg, 9.0, "the later file wins");
        assert_eq!(c.robot.thigh_m, 0.31, "a key only the first sets stays");
        assert_eq!(c.robot.shank_m, Config::defaults().robot.shank_m);
        // An array of tables is replaced whole by the layer that gives it.
        let names: Vec<&str> = c.can.bus.iter().map(|b| b.interface.as_str()).collect();
        assert_eq!(names, ["vcan0", "vcan1", "vcan2", "vcan3"]);
        assert_eq!(c.can.bus[0].bitrate, 500_000);
        let c = Config::load(&[&b, &a]).unwrap();
        assert_eq!(c.robot.mass_kg, 9.5);
        assert_eq!(
            c.can.bus[3].interface, "vcan3",
            "a layer without [[can.bus]] keeps the one before"
        );
        let none: [&Path; 0] = [];
        assert_eq!(Config::load(&none).unwrap(), Config::defaults());
    }

    #[test]
    fn a_bad_layer_is_named() {
        let d = Files::new("bad");
        let good = d.write("good.toml", "[robot]\nmass_kg = 9.5\n");
        let broken = d.write("broken.toml", "[robot\nmass_kg = 1\n");
        let e = Config::load(&[&good, &broken]).unwrap_err().to_string();
        assert!(e.contains("broken.toml") && !e.contains("good.toml"), "{e}");
        let negative = d.write("negative.toml", "[robot]\nmass_kg = -1.0\n");
        let e = Config::load(&[&good, &negative]).unwrap_err().to_string();
        assert!(e.contains("robot.mass_kg"), "{e}");
        assert!(
            e.contains(&format!("{} + {}", good.display(), negative.display())),
            "a value error names the layers: {e}"
        );
        let missing = d.0.join("missing.toml");
        let e = Config::load(&[&good, &missing]).unwrap_err().to_string();
        assert!(e.contains("missing.toml"), "{e}");
        // A later layer may repair an earlier one's value: only the result is validated.
        let repair = d.write("repair.toml", "[robot]\nmass_kg = 8.5\n");
        assert_eq!(
            Config::load(&[&negative, &repair]).unwrap().robot.mass_kg,
            8.5
        );
    }

    #[test]
    fn overlay_changes_only_given_keys() {
        let c = Config::from_toml_str("[robot]\nmass_kg = 9.5\n", "t").unwrap();
        assert_eq!(c.robot.mass_kg, 9.5);
        assert_eq!(c.robot.thigh_m, 0.30);
    }

    #[test]
    fn negative_mass_names_the_key() {
        let e = Config::from_toml_str("[robot]\nmass_kg = -1.0\n", "t").unwrap_err();
        let s = e.to_string();
        assert!(s.contains("robot.mass_kg"), "{s}");
        assert!(s.contains("-1"), "{s}");
    }

    #[test]
    fn observer_gain_too_high_for_rate() {
        assert_eq!(
            issue_keys("[controller.observer]\ngain = 4000.0\n"),
            ["controller.observer.gain"]
        );
    }

    #[test]
    fn the_lift_and_the_landing_leave_the_swing_room_to_travel() {
        // 0.3 s swings, 0.45 landing: the lift may take up to (0.8 - 0.45) * 0.3 = 0.105 s.
        assert_eq!(
            issue_keys("[controller.gait]\nlift_time_s = 0.1\n"),
            Vec::<String>::new()
        );
        assert_eq!(
            issue_keys("[controller.gait]\nlift_time_s = 0.11\n"),
            ["controller.gait.lift_time_s"]
        );
        // A longer landing leaves less for the lift, and the message says why.
        let e = Config::from_toml_str(
            "[controller.gait]\nlanding_share = 0.7\nlift_time_s = 0.05\n",
            "t",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("controller.gait.lift_time_s") && e.contains("travel"),
            "{e}"
        );
        assert_eq!(
            issue_keys("[controller.gait]\nlift_height_m = -0.001\n"),
            ["controller.gait.lift_height_m"]
        );
    }

    #[test]
    fn estimator_and_imu_keys_name_themselves() {
        assert_eq!(
            issue_keys("[controller.estimator]\nkinematic_velocity_noise_m_s = 0.0\n"),
            ["controller.estimator.kinematic_velocity_noise_m_s"]
        );
        assert_eq!(
            issue_keys("[sim.imu]\naccel_bias_m_s2 = -0.1\n"),
            ["sim.imu.accel_bias_m_s2"]
        );
        assert_eq!(
            issue_keys("[controller.estimator]\nground_stiffness_n_m = -1.0\n"),
            ["controller.estimator.ground_stiffness_n_m"]
        );
        assert_eq!(
            issue_keys(
                "[controller.estimator]\nground_stiffness_n_m = 0.0\nground_damping_n_s_m = 0.0\n"
            ),
            Vec::<String>::new()
        );
        // The contact hysteresis: the release below the threshold.
        assert_eq!(
            issue_keys("[controller.observer]\nload_on_n = 3.0\nload_off_n = 3.0\n"),
            ["controller.observer.load_off_n"]
        );
        assert_eq!(
            issue_keys("[controller.observer]\nload_on_n = 0.0\nload_off_n = 0.0\n"),
            [
                "controller.observer.load_on_n",
                "controller.observer.load_off_n"
            ]
        );
        assert_eq!(
            issue_keys("[sim.imu]\nnoise = true\n"),
            Vec::<String>::new()
        );
        let c = Config::from_toml_str("[controller]\nstate_source = \"estimate\"\n", "t").unwrap();
        assert_eq!(c.controller.state_source, StateSource::Estimate);
        assert_eq!(
            Config::defaults().controller.state_source,
            StateSource::Auto
        );
        assert_eq!(StateSource::Auto.resolve(true), StateSource::Estimate);
        assert_eq!(StateSource::Auto.resolve(false), StateSource::Truth);
        assert_eq!(StateSource::Truth.resolve(true), StateSource::Truth);
        assert_eq!(
            issue_keys("[controller]\nstate_source = \"gps\"\n").len(),
            1
        );
    }

    #[test]
    fn nonpositive_max_thrust() {
        assert_eq!(
            issue_keys("[robot]\nmax_thrust_n = 0.0\n"),
            ["robot.max_thrust_n"]
        );
    }

    #[test]
    fn leg_length_outside_reach() {
        assert_eq!(
            issue_keys("[robot]\nleg_length_max_m = 0.7\n"),
            ["robot.leg_length_max_m"]
        );
        assert_eq!(
            issue_keys("[controller]\nbody_height_m = 0.65\n"),
            ["controller.body_height_m"]
        );
    }

    #[test]
    fn unknown_key_and_wrong_type() {
        let k = issue_keys("[robot]\nmas_kg = 8.0\n");
        assert_eq!(k.len(), 1);
        let e = Config::from_toml_str("[robot]\nmas_kg = 8.0\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("mas_kg"), "{e}");
        let e = Config::from_toml_str("[robot]\nmass_kg = \"heavy\"\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("robot.mass_kg"), "{e}");
        let e = Config::from_toml_str("[nonsense]\nx = 1\n", "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("nonsense"), "{e}");
    }

    #[test]
    fn syntax_error_is_reported() {
        let e = Config::from_toml_str("[robot\n", "t").unwrap_err();
        assert!(matches!(e, ConfigError::Syntax { .. }));
    }

    #[test]
    fn several_bad_values_give_one_line_each() {
        let e = Config::from_toml_str(
            "[robot]\nmass_kg = 0.0\nmax_thrust_n = -2.0\n[ground]\nstiffness_n_m = -5.0\n",
            "t",
        )
        .unwrap_err();
        assert_eq!(e.issues().len(), 3, "{e}");
        assert_eq!(e.to_string().lines().count(), 3);
    }

    #[test]
    fn can_config_checks() {
        let k =
            issue_keys("[[can.bus]]\ninterface = \"can0\"\nbitrate = 1000000\ncycle_hz = 500.0\n");
        // One bus but drives on buses 1..3, and joints covered: drives reference missing buses.
        assert!(k.iter().any(|k| k.starts_with("can.drive[")), "{k:?}");
    }

    #[test]
    fn can_udp_multicast_buses_need_a_group_and_distinct_ports() {
        let two = "[[can.bus]]\ninterface = \"a\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
                   transport = \"udp_multicast\"\nudp_group = \"10.0.0.1\"\n\
                   [[can.bus]]\ninterface = \"b\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
                   transport = \"udp_multicast\"\nudp_group = \"10.0.0.1\"\n";
        let k = issue_keys(two);
        assert!(k.contains(&"can.bus[0].udp_group".to_string()), "{k:?}");
        assert!(k.contains(&"can.bus[1].udp_port".to_string()), "{k:?}");
        let c = Config::from_toml_str("", "t").unwrap();
        assert_eq!(c.can.bus[0].transport, CanTransportKind::Socketcan);
        assert_eq!(c.can.bus[3].udp_port, 43116);
        assert_eq!(
            issue_keys("[can]\nboot_timeout_ms = 0\n"),
            ["can.boot_timeout_ms"]
        );
    }

    #[test]
    fn can_master_heartbeat_keys_are_checked_and_named() {
        for (toml, key) in [
            ("master_node_id = 3", "can.master_node_id"),
            ("master_node_id = 0", "can.master_node_id"),
            ("master_heartbeat_ms = 0", "can.master_heartbeat_ms"),
            ("heartbeat_consumer_ms = 50", "can.heartbeat_consumer_ms"),
            ("heartbeat_consumer_ms = 70000", "can.heartbeat_consumer_ms"),
            ("exit_timeout_ms = 0", "can.exit_timeout_ms"),
        ] {
            assert_eq!(issue_keys(&format!("[can]\n{toml}\n")), [key], "{toml}");
        }
        let e = Config::from_toml_str("[can]\nmaster_node_id = 3\n", "t").unwrap_err();
        assert!(e.to_string().contains("can.drive[2] uses it"), "{e}");
        // Faults are reset on request only: the old switch is gone.
        assert!(Config::from_toml_str("[can]\nauto_fault_reset = true\n", "t").is_err());
    }

    #[test]
    fn mavlink_outputs_must_be_distinct_and_urls_supported() {
        assert_eq!(
            issue_keys("[mavlink]\nactuator_index = [1, 2, 2, 4]\n"),
            ["mavlink.actuator_index[2]"]
        );
        assert_eq!(
            issue_keys("[mavlink]\nrc_channel = [5, 6, 7, 19]\n"),
            ["mavlink.rc_channel[3]"]
        );
        assert_eq!(
            issue_keys("[mavlink]\nurl = \"tcpout:127.0.0.1:5760\"\n"),
            ["mavlink.url"]
        );
        assert_eq!(
            issue_keys("[mavlink]\nack_timeout_ms = 0.0\n"),
            ["mavlink.ack_timeout_ms"]
        );
    }

    #[test]
    fn mavlink_calibration_must_be_monotone() {
        let k = issue_keys("[mavlink]\ncalibration_command = [0.0, 0.3, 0.2, 0.5, 0.8, 1.0]\n");
        assert_eq!(k, ["mavlink.calibration_command"]);
    }

    #[test]
    fn mavlink_autopilot_failsafe_params_parse_and_are_checked_with_the_key_named() {
        let p = AutopilotParam::parse("NAV_DLL_ACT=6").unwrap();
        assert_eq!((p.name(), p.value, p.integer), ("NAV_DLL_ACT", 6.0, true));
        let p = AutopilotParam::parse("RC_OVERRIDE_TIME = 0.5").unwrap();
        assert_eq!(
            (p.name(), p.value, p.integer),
            ("RC_OVERRIDE_TIME", 0.5, false)
        );
        for bad in [
            "NAV_DLL_ACT",
            "nav_dll_act=6",
            "=6",
            "A23456789012345678=1",
            "X=nan",
            "X=1e9",
        ] {
            assert!(AutopilotParam::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(
            issue_keys("[mavlink]\npx4_params = [\"NAV_DLL_ACT=6\", \"COM_DL_LOSS_T\"]\n"),
            ["mavlink.px4_params[1]"]
        );
        assert_eq!(
            issue_keys("[mavlink]\npx4_params = [\"NAV_DLL_ACT=6\", \"NAV_DLL_ACT=0\"]\n"),
            ["mavlink.px4_params[1]"]
        );
        // The configured back-end needs at least one; the other may be empty.
        assert_eq!(
            issue_keys("[mavlink]\npx4_params = []\n"),
            ["mavlink.px4_params"]
        );
        assert!(issue_keys("[mavlink]\nardupilot_params = []\n").is_empty());
        assert_eq!(
            issue_keys("[mavlink]\nardupilot_params = [\"SYSID_MYGCS=255\"]\n"),
            ["mavlink.ardupilot_params[0]"]
        );
        assert_eq!(
            issue_keys("[mavlink]\nheartbeat_mav_type = 1\n"),
            ["mavlink.heartbeat_mav_type"]
        );
        assert!(issue_keys("[mavlink]\nautopilot_params = \"check\"\n").is_empty());
    }
}
