//! The schema: one struct per TOML table, `deny_unknown_fields` on every one.
//! Field docs say the unit and where the default comes from; `config/husky.toml` has the values.

use serde::{Deserialize, Serialize};

use crate::Integrator;

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Robot geometry and inertia.
    pub robot: Robot,
    /// The simulated ground.
    pub ground: Ground,
    /// The simulated plant.
    pub sim: Sim,
    /// The controller.
    pub controller: Controller,
    /// iceoryx2.
    pub ipc: Ipc,
    /// Real-time scheduling per process.
    pub realtime: Realtime,
    /// The CAN driver.
    pub can: Can,
    /// The MAVLink bridge.
    pub mavlink: Mavlink,
    /// Logging.
    pub logging: Logging,
    /// The recorder's disk use.
    pub record: Record,
}

/// Robot parameters (docs/model.md section 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// Total mass, kg (legs massless).
    pub mass_kg: f64,
    /// Principal moments of inertia about the CoM (body x, y, z), kg m^2.
    pub inertia_kg_m2: [f64; 3],
    /// Gravitational acceleration magnitude, m/s^2.
    pub gravity_m_s2: f64,
    /// Hip positions in the body frame, FR, FL, BR, BL, m.
    pub hip_position_m: [[f64; 3]; 4],
    /// Thigh length l1, m.
    pub thigh_m: f64,
    /// Shank length l2, m.
    pub shank_m: f64,
    /// Nominal virtual leg length, m.
    pub leg_length_nominal_m: f64,
    /// Shortest virtual leg length used, m.
    pub leg_length_min_m: f64,
    /// Longest virtual leg length used, m.
    pub leg_length_max_m: f64,
    /// Hip-frontal joint range, rad.
    pub hip_frontal_range_rad: [f64; 2],
    /// Hip-sagittal joint range, rad.
    pub hip_sagittal_range_rad: [f64; 2],
    /// Knee joint range (0 = straight), rad.
    pub knee_range_rad: [f64; 2],
    /// Joint rate limit, rad/s.
    pub max_joint_rate_rad_s: f64,
    /// Thruster positions in the body frame, m.
    pub thruster_position_m: [[f64; 3]; 4],
    /// Maximum thrust per EDF, N.
    pub max_thrust_n: f64,
}

/// Ground contact (paper eq. (7), docs/model.md section 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ground {
    /// Normal spring k_gz, N/m.
    pub stiffness_n_m: f64,
    /// Normal damper k_dz, N s/m.
    pub damping_n_s_m: f64,
    /// Coulomb coefficient mu_c.
    pub mu_coulomb: f64,
    /// Static coefficient mu_s.
    pub mu_static: f64,
    /// Viscous coefficient mu_v, N s/m.
    pub mu_viscous_n_s_m: f64,
    /// Stribeck velocity v_s, m/s.
    pub stribeck_velocity_m_s: f64,
    /// Smoothing of sgn(v) as tanh(v / eps), m/s.
    pub sign_smoothing_m_s: f64,
    /// Shear spring of a stuck foot per axis and per newton of its normal load, 1/m (N/m per N;
    /// the stick-slip step; 0: rigid stick). The foot sticks until it is `mu_static / this`
    /// from where it stuck.
    pub shear_stiffness_1_m: f64,
    /// Shear damper of a stuck foot per axis and per newton of its normal load, s/m (N s/m per N;
    /// the stick-slip step).
    pub shear_damping_s_m: f64,
}

/// The simulated plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sim {
    /// Publication rate, Hz (equal to the controller rate).
    pub rate_hz: f64,
    /// RK4 sub-steps per tick (`integrator = "rk4"`).
    pub substeps: u32,
    /// The plant's integrator: `"rk4"` (the smoothed Stribeck law, `substeps` RK4 sub-steps) or
    /// `"stick-slip"` (true stick/slip Coulomb friction, `husky_model::contact`).
    pub integrator: Integrator,
    /// Sub-steps per tick of the stick-slip contact step (`integrator = "stick-slip"`).
    pub stick_slip_substeps: u32,
    /// Sub-steps of a stick-slip tick in which a foot touches down (`integrator = "stick-slip"`):
    /// the plant refines those ticks when this is more than `stick_slip_substeps`.
    pub stick_slip_touchdown_substeps: u32,
    /// Joint drive loop bandwidth, Hz.
    pub drive_bandwidth_hz: f64,
    /// Joint drive loop damping ratio.
    pub drive_damping_ratio: f64,
    /// Command watchdog, ms.
    pub command_timeout_ms: f64,
    /// Simulated Pixhawk (`husky_mavlink_bridge::sim_pixhawk`): time constant of the first-order
    /// lag from the thrust an EDF is commanded to the thrust it gives, ms (0: no lag).
    pub fan_lag_ms: f64,
    /// Seed for everything random in the plant.
    pub seed: u64,
    /// The simulated IMU's errors on BodyState (SimTruth stays truth).
    pub imu: SimImu,
}

/// Errors the simulated plant adds to the IMU part of BodyState: orientation, body rates and
/// specific force. Seeded from `sim.seed`, so runs stay bit-reproducible.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimImu {
    /// Off: BodyState carries the exact IMU quantities.
    pub noise: bool,
    /// Accelerometer white noise density, m/s^2/sqrt(Hz).
    pub accel_noise_density_m_s2_sqrt_hz: f64,
    /// Standard deviation of the constant accelerometer bias (per axis, drawn once), m/s^2.
    pub accel_bias_m_s2: f64,
    /// Accelerometer bias random walk, m/s^3/sqrt(Hz).
    pub accel_bias_walk_m_s3_sqrt_hz: f64,
    /// Gyroscope white noise density, rad/s/sqrt(Hz).
    pub gyro_noise_density_rad_s_sqrt_hz: f64,
    /// Standard deviation of the constant gyroscope bias (per axis, drawn once), rad/s.
    pub gyro_bias_rad_s: f64,
    /// Standard deviation of the constant roll and pitch error of the attitude estimate, rad.
    pub attitude_error_rad: f64,
}

/// Where the controller takes the body's position and velocity from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StateSource {
    /// The plant's BodyState position and velocity (simulation only).
    Truth,
    /// The controller's own estimator.
    Estimate,
    /// `Truth` while the plant is the simulated one, `Estimate` on hardware: a hot swap between
    /// them needs no change of configuration.
    Auto,
}

impl StateSource {
    /// What this setting means for a BodyState from `hardware` (true) or the simulated plant:
    /// `Truth` or `Estimate`, never `Auto`.
    pub fn resolve(self, hardware: bool) -> StateSource {
        match self {
            StateSource::Auto if hardware => StateSource::Estimate,
            StateSource::Auto => StateSource::Truth,
            s => s,
        }
    }
}

/// The controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Controller {
    /// Tick rate, Hz.
    pub rate_hz: f64,
    /// Believed friction coefficient.
    pub mu: f64,
    /// Nominal CoM height, m.
    pub body_height_m: f64,
    /// Stand-up ramp duration, s.
    pub stand_up_time_s: f64,
    /// Body state source.
    pub state_source: StateSource,
    /// Gait.
    pub gait: Gait,
    /// Explicit Reference Governor.
    pub erg: Erg,
    /// Attitude PD.
    pub attitude: Attitude,
    /// Thrust allocation.
    pub allocation: Allocation,
    /// Momentum observer.
    pub observer: Observer,
    /// Body position and velocity estimator.
    pub estimator: Estimator,
    /// Input supervision.
    pub safety: Safety,
}

/// Gait (docs/model.md section 8.1-8.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gait {
    /// Duration of one swing of a diagonal pair, s.
    pub step_time_s: f64,
    /// Stance share of a leg's cycle.
    pub duty: f64,
    /// Swing apex height, m.
    pub swing_height_m: f64,
    /// Raibert velocity gain k_v, s.
    pub raibert_gain_s: f64,
    /// Lateral foot placement per rad of roll, m/rad.
    pub roll_gain_m_per_rad: f64,
    /// Largest touchdown offset from the hip projection, m.
    pub max_step_m: f64,
    /// Four-foot stance before the first step, s.
    pub stand_phase_s: f64,
    /// Depth below the stance feet's level at which swing targets end, m.
    pub touchdown_depth_m: f64,
    /// Share of the swing spent in the slow vertical landing.
    pub landing_share: f64,
    /// Vertical touchdown speed, m/s.
    pub landing_speed_m_s: f64,
    /// Duration of the vertical lift that starts each swing, s (0: none).
    pub lift_time_s: f64,
    /// Height of that lift above the stance command, m.
    pub lift_height_m: f64,
}

/// Explicit Reference Governor (docs/model.md section 9).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Erg {
    /// Off: the raw reference is applied (for A/B comparisons).
    pub enabled: bool,
    /// Gain of the dynamic safety margin.
    pub kappa: f64,
    /// Smoothing of the attraction field, m/s.
    pub eta: f64,
    /// Influence margin of the box constraints, m/s.
    pub zeta: f64,
    /// Static safety margin of the box constraints, m/s.
    pub delta_box: f64,
    /// Safety margin on the friction constraints, N.
    pub delta_n: f64,
    /// Prediction horizon, s.
    pub horizon_s: f64,
    /// Prediction step, s.
    pub prediction_step_s: f64,
    /// Box limit on |v_w|, m/s.
    pub v_max_m_s: f64,
    /// Smallest normal force on a stance foot, N.
    pub min_normal_force_n: f64,
    /// Natural frequency of the body following its reference in the prediction model, Hz.
    pub tracking_bandwidth_hz: f64,
    /// Damping ratio of the same mode, (0, 1].
    pub tracking_damping: f64,
}

/// Attitude PD (docs/model.md section 8.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Attitude {
    /// Proportional gains, roll and pitch, N m/rad.
    pub kp_n_m_per_rad: [f64; 2],
    /// Damping gains, roll and pitch, N m s/rad.
    pub kd_n_m_s_per_rad: [f64; 2],
    /// The EDFs' first-order thrust lag the controller compensates, ms (0: none; docs/model.md
    /// section 8.5).
    pub fan_lag_ms: f64,
    /// The compensator's own filter, ms: the lead `(lag s + 1) / (filter s + 1)`.
    pub fan_lead_filter_ms: f64,
}

/// Thrust allocation (docs/model.md section 8.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Allocation {
    /// Bias thrust per EDF, N.
    pub bias_thrust_n: f64,
}

/// Momentum observer (docs/model.md section 10).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observer {
    /// K_O, 1/s (the same on all six axes).
    pub gain: f64,
    /// Estimated f_z above which a foot counts as in contact, N.
    pub contact_threshold_n: f64,
    /// A foot joins the observer's split when its normal force from the joint torques reaches
    /// this, N (`husky_controller::contact`).
    pub load_on_n: f64,
    /// A foot in the split leaves it when that force falls to this or below, N.
    pub load_off_n: f64,
}

/// Body position and velocity estimator (linear Kalman filter on body position, velocity and
/// the four feet; `husky_controller::estimator`). Noise values are standard deviations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Estimator {
    /// Process noise on the body velocity: accelerometer noise plus model error, m/s^2/sqrt(Hz).
    pub accel_noise_m_s2_sqrt_hz: f64,
    /// Process noise on the body position (a random walk), m/s/sqrt(Hz).
    pub position_noise_m_s_sqrt_hz: f64,
    /// Random walk of a stance foot (slip, ground compliance), m/s/sqrt(Hz).
    pub foot_noise_m_s_sqrt_hz: f64,
    /// Leg kinematics: foot position relative to the body, m.
    pub kinematic_position_noise_m: f64,
    /// Leg kinematics: horizontal velocity of a stance foot (assumed zero), m/s.
    pub kinematic_velocity_noise_m_s: f64,
    /// Leg kinematics: vertical velocity of a stance foot (assumed zero; the ground gives), m/s.
    pub kinematic_vertical_velocity_noise_m_s: f64,
    /// Initial standard deviation of the body position, m.
    pub initial_position_std_m: f64,
    /// Initial standard deviation of the body velocity, m/s.
    pub initial_velocity_std_m_s: f64,
    /// Random walk of the gyroscope bias (a filter state), rad/s/sqrt(Hz).
    pub gyro_bias_noise_rad_s_sqrt_hz: f64,
    /// Initial standard deviation of the gyroscope bias, rad/s.
    pub initial_gyro_bias_std_rad_s: f64,
    /// The ground's normal stiffness the filter expects under a foot, N/m (a belief, like
    /// `controller.mu`): a foot carrying `f_z` (from its joint torques) sinks towards `f_z / k`
    /// below where it touched. 0: rigid ground, no sink.
    pub ground_stiffness_n_m: f64,
    /// The ground's normal damping the filter expects, N s/m: the sink follows `f_z / k` with
    /// the time constant `d / k`, and its rate `(f_z - k sink) / d` is the foot's vertical velocity.
    pub ground_damping_n_s_m: f64,
}

/// Input supervision (docs/architecture.md, "Safety and the hot swap").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Safety {
    /// Age after which a JointState (or any input but the BodyState) is stale, ms.
    pub stale_after_ms: f64,
    /// Age after which a BodyState is stale, ms. Apart from `stale_after_ms`: on the robot the
    /// Pixhawk streams attitude at 250 Hz over a serial link (4 ms apart, bunched by the UART),
    /// so 5 ms would hold on every late frame.
    pub body_stale_after_ms: f64,
    /// Fresh ticks required to leave Hold.
    pub recover_ticks: u32,
    /// Tilt beyond which the controller holds, rad.
    pub max_tilt_rad: f64,
    /// Largest horizontal distance of the body reference from the measured body, m.
    pub max_ref_error_m: f64,
}

/// iceoryx2 settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ipc {
    /// Resource prefix; processes with different prefixes never see each other.
    pub prefix: String,
    /// NodeStatus publication rate, Hz.
    pub status_rate_hz: f64,
}

/// Real-time settings of one process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtProcess {
    /// SCHED_FIFO priority 1..99; 0 = normal scheduling.
    pub priority: u32,
    /// CPUs to pin to; empty = no affinity.
    pub cpus: Vec<usize>,
}

/// Real-time settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Realtime {
    /// mlockall(MCL_CURRENT | MCL_FUTURE) at start.
    pub lock_memory: bool,
    /// Refuse to start (exit 1) when SCHED_FIFO or the memory lock cannot be had, instead of
    /// warning and running without them (the robot; `--realtime-required` sets it too).
    pub required: bool,
    /// The controller.
    pub controller: RtProcess,
    /// The simulated plant.
    pub plant: RtProcess,
    /// The CAN driver.
    pub can: RtProcess,
    /// The MAVLink bridge.
    pub mavlink: RtProcess,
}

/// How a CAN bus is reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CanTransportKind {
    /// Linux SocketCAN on `interface` (the robot).
    #[default]
    Socketcan,
    /// python-can's `udp_multicast` format on `udp_group`:`udp_port` (simulation, Python tools).
    UdpMulticast,
}

impl CanTransportKind {
    /// The name used in the TOML.
    pub fn name(self) -> &'static str {
        match self {
            Self::Socketcan => "socketcan",
            Self::UdpMulticast => "udp_multicast",
        }
    }
}

/// python-can's default IPv4 group of the `udp_multicast` interface.
pub const DEFAULT_UDP_GROUP: &str = "239.74.163.2";
/// python-can's default port of the `udp_multicast` interface.
pub const DEFAULT_UDP_PORT: u16 = 43113;

fn default_udp_group() -> String {
    DEFAULT_UDP_GROUP.to_string()
}

fn default_udp_port() -> u16 {
    DEFAULT_UDP_PORT
}

/// One CAN bus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanBus {
    /// SocketCAN interface, e.g. `can0` (a label in logs for `udp_multicast`).
    pub interface: String,
    /// Bit rate, bit/s (the bus-load budget uses it for every transport).
    pub bitrate: u32,
    /// SYNC cycle, Hz.
    pub cycle_hz: f64,
    /// `socketcan` (default) or `udp_multicast`.
    #[serde(default)]
    pub transport: CanTransportKind,
    /// `udp_multicast` only: IPv4 multicast group (default python-can's 239.74.163.2).
    #[serde(default = "default_udp_group")]
    pub udp_group: String,
    /// `udp_multicast` only: UDP port (default python-can's 43113); one per bus.
    #[serde(default = "default_udp_port")]
    pub udp_port: u16,
}

/// One drive. Fields left out take [`DriveDefaults`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanDrive {
    /// CANopen node id, 1..127.
    pub node_id: u8,
    /// Index into `can.bus`.
    pub bus: usize,
    /// Joint index 0..11 (3 * leg + {HF, HS, K}).
    pub joint: usize,
    /// Encoder counts per motor revolution.
    pub counts_per_rev: Option<u32>,
    /// Motor revolutions per joint revolution.
    pub gear_ratio: Option<f64>,
    /// +1 or -1.
    pub direction: Option<i32>,
    /// Encoder count at joint angle 0.
    pub zero_offset_counts: Option<i64>,
    /// Rated torque 0x6076, mN m.
    pub rated_torque_mnm: Option<u32>,
}

/// Defaults for the optional fields of [`CanDrive`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveDefaults {
    /// Encoder counts per motor revolution.
    pub counts_per_rev: u32,
    /// Motor revolutions per joint revolution.
    pub gear_ratio: f64,
    /// +1 or -1.
    pub direction: i32,
    /// Encoder count at joint angle 0.
    pub zero_offset_counts: i64,
    /// Rated torque, mN m.
    pub rated_torque_mnm: u32,
}

/// The CAN driver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Can {
    /// Worst-case bus load limit, percent.
    pub load_limit_pct: f64,
    /// Drive heartbeat producer time (0x1017), ms.
    pub heartbeat_period_ms: u32,
    /// The master's node id: its heartbeat is 0x700 + this id (no drive may use it).
    pub master_node_id: u8,
    /// The master's heartbeat producer period, ms.
    pub master_heartbeat_ms: u32,
    /// Each drive's heartbeat consumer time on the master (0x1016:01), ms: silent that long,
    /// the drive goes to its fault reaction on its own.
    pub heartbeat_consumer_ms: u32,
    /// Exit (SIGTERM, SIGINT, error, panic): quick stop, disable, NMT pre-operational within, ms.
    pub exit_timeout_ms: u32,
    /// SDO response timeout, ms.
    pub sdo_timeout_ms: u32,
    /// Boot: longest wait for the boot-up message, and for the walk to Operation Enabled, ms.
    pub boot_timeout_ms: u32,
    /// Boot attempts per drive.
    pub boot_retries: u32,
    /// Command watchdog: hold the last target after, ms.
    pub command_hold_ms: f64,
    /// Command watchdog: quick stop after, ms.
    pub quick_stop_ms: f64,
    /// Send the JointCommand's velocity as the CSP velocity offset 0x60B1 (RPDO2) when the bus
    /// budget allows it (docs/can-driver.md, "Bus load"); false: position only.
    pub velocity_offset: bool,
    /// Buses.
    pub bus: Vec<CanBus>,
    /// Drives.
    pub drive: Vec<CanDrive>,
    /// Defaults for drive fields.
    pub drive_defaults: DriveDefaults,
}

/// Which autopilot firmware the bridge talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MavBackend {
    /// PX4 v1.15+: COMMAND_LONG MAV_CMD_DO_SET_ACTUATOR.
    Px4,
    /// ArduPilot: RC_CHANNELS_OVERRIDE.
    Ardupilot,
}

impl MavBackend {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Px4 => "px4",
            Self::Ardupilot => "ardupilot",
        }
    }
}

/// The MAVLink bridge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mavlink {
    /// `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub url: String,
    /// Autopilot back-end.
    pub backend: MavBackend,
    /// Our system id.
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id.
    pub target_component: u8,
    /// Thrust setpoint rate, Hz.
    pub thrust_rate_hz: f64,
    /// Our heartbeat rate, Hz.
    pub heartbeat_rate_hz: f64,
    /// ATTITUDE_QUATERNION rate requested, Hz.
    pub attitude_rate_hz: f64,
    /// HIGHRES_IMU rate requested, Hz.
    pub imu_rate_hz: f64,
    /// No ThrustCommand for this long: zero thrust, ms.
    pub thrust_timeout_ms: f64,
    /// No ThrustCommand for this long: disarm, ms.
    pub disarm_timeout_ms: f64,
    /// No autopilot heartbeat for this long: fault, ms.
    pub heartbeat_timeout_ms: f64,
    /// ATTITUDE_QUATERNION / HIGHRES_IMU older than this: their BodyState fields are invalid
    /// (no fresh attitude: no BodyState at all), ms.
    pub sample_timeout_ms: f64,
    /// Wait this long for a COMMAND_ACK before sending a command again, ms.
    pub ack_timeout_ms: f64,
    /// Retransmissions of an unacknowledged command before it counts as failed.
    pub command_retries: u8,
    /// Signing key file (32 bytes); empty = signing off.
    pub signing_key_file: String,
    /// MAVLink 2 signing link id of our outgoing frames.
    pub signing_link_id: u8,
    /// PX4 actuator index (1..6) per EDF.
    pub actuator_index: [u8; 4],
    /// ArduPilot RC channel (1..18) per EDF.
    pub rc_channel: [u8; 4],
    /// Calibration: thrust points, N (strictly increasing).
    pub calibration_thrust_n: Vec<f64>,
    /// Calibration: normalised actuator command at each point (px4), increasing.
    pub calibration_command: Vec<f64>,
    /// Calibration: PWM at each point (ardupilot), us, increasing.
    pub calibration_pwm_us: Vec<f64>,
    // --- The autopilot's own failsafe for a dead bridge (docs/mavlink-bridge.md, issue 14) ---
    /// MAV_TYPE of our HEARTBEAT: 6 (GCS: PX4's data-link-loss failsafe watches GCS heartbeats)
    /// or 18 (onboard controller: no PX4 failsafe action watches it).
    pub heartbeat_mav_type: u8,
    /// `set`: PARAM_SET each failsafe parameter and check the PARAM_VALUE echo; `check`: only
    /// PARAM_REQUEST_READ and compare. Either way the bridge refuses to arm until all are confirmed.
    pub autopilot_params: MavParamsMode,
    /// PX4 failsafe parameters, `NAME=VALUE` (a value with a `.` is REAL32, else INT32).
    pub px4_params: Vec<String>,
    /// ArduPilot failsafe parameters, `NAME=VALUE` (same rule).
    pub ardupilot_params: Vec<String>,
}

/// Most autopilot failsafe parameters per back-end (the bridge keeps them in a fixed array).
pub const MAX_AUTOPILOT_PARAMS: usize = 16;

/// How the bridge treats the autopilot's failsafe parameters at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MavParamsMode {
    /// PARAM_SET, then the PARAM_VALUE echo must carry the value.
    Set,
    /// PARAM_REQUEST_READ only; the operator sets them (QGroundControl, Mission Planner).
    Check,
}

/// One autopilot parameter the bridge sets or checks, parsed from `NAME=VALUE`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotParam {
    /// The id, NUL-padded as in PARAM_SET/PARAM_VALUE (at most 16 characters, `A-Z 0-9 _`).
    pub id: [u8; 16],
    /// The value.
    pub value: f32,
    /// INT32 (no `.` in the value) or REAL32.
    pub integer: bool,
}

impl AutopilotParam {
    /// Parses `NAME=VALUE`; the error says what is wrong.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (name, value) = s
            .split_once('=')
            .ok_or_else(|| format!("{s:?}: expected NAME=VALUE"))?;
        let (name, value) = (name.trim(), value.trim());
        let name_ok = (1..=16).contains(&name.len())
            && name
                .bytes()
                .all(|b| b.is_ascii_uppercase() || b.is_ascii_digit() || b == b'_');
        if !name_ok {
            return Err(format!(
                "{s:?}: the name must be 1 to 16 characters of A-Z, 0-9 and _"
            ));
        }
        let integer = !value.contains('.');
        let v: f32 = if integer {
            // Exact in f32 (ArduPilot sends integers as floats): |v| <= 2^24.
            value
                .parse::<i32>()
                .ok()
                .filter(|i| i.unsigned_abs() <= 1 << 24)
                .ok_or_else(|| format!("{s:?}: {value:?} is not an integer within +-2^24"))?
                as f32
        } else {
            value
                .parse::<f32>()
                .ok()
                .filter(|f| f.is_finite())
                .ok_or_else(|| format!("{s:?}: {value:?} is not a finite number"))?
        };
        let mut id = [0u8; 16];
        id[..name.len()].copy_from_slice(name.as_bytes());
        Ok(Self {
            id,
            value: v,
            integer,
        })
    }
    /// The name.
    pub fn name(&self) -> &str {
        let n = self.id.iter().position(|b| *b == 0).unwrap_or(16);
        core::str::from_utf8(&self.id[..n]).unwrap_or("?")
    }
}

impl Mavlink {
    /// The failsafe parameter entries of the configured back-end, with their key.
    pub fn autopilot_param_entries(&self) -> (&'static str, &[String]) {
        match self.backend {
            MavBackend::Px4 => ("mavlink.px4_params", &self.px4_params),
            MavBackend::Ardupilot => ("mavlink.ardupilot_params", &self.ardupilot_params),
        }
    }
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// journald when run by systemd, terminal otherwise.
    Auto,
    /// Human-readable text on stderr.
    Terminal,
    /// The systemd journal.
    Journald,
}

/// The recorder's disk use (`husky record`; docs/recording.md, "Disk guard").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    /// The runs folder: a run without `--out` goes to `<runs_dir>/<UTC time>`; the quota
    /// covers the runs in it. Relative to the working directory.
    pub runs_dir: String,
    /// Total size of the runs in `runs_dir`, GB (1e9 bytes): the oldest runs are removed
    /// first, never the current one. 0: no quota.
    pub quota_gb: f64,
    /// Free space of the recording's file system below this, MB (1e6 bytes): the recording
    /// stops, its file finished and readable. 0: no limit.
    pub min_free_mb: f64,
    /// A recording file larger than this, MB (1e6 bytes), is finished and the run goes on in
    /// the next file (`recording-002.mcap`, ...). 0: no split by size.
    pub split_mb: f64,
    /// A recording file older than this, minutes, is finished and the run goes on in the next
    /// file. 0: no split by time.
    pub split_minutes: f64,
    /// The live view (`--live`) sends each channel at most this often, Hz (the file keeps every
    /// message). 0: every message.
    pub live_max_hz: f64,
    /// Per-channel exceptions to `live_max_hz`: `"topic=Hz"` (0: every message).
    pub live_channel_hz: Vec<String>,
    /// A compact recording (`husky record --encoding compact`, the service's) keeps these
    /// channels at most at their rate, `"topic=Hz"`; every other channel keeps every message.
    pub compact_channel_hz: Vec<String>,
}

impl Record {
    /// The live view's limit of `topic`, Hz (0: none); `Err` names a malformed entry of
    /// `live_channel_hz`.
    pub fn live_hz(&self, topic: &str) -> Result<f64, String> {
        for e in &self.live_channel_hz {
            let (t, hz) = parse_live_entry(e)?;
            if t == topic {
                return Ok(hz);
            }
        }
        Ok(self.live_max_hz)
    }

    /// A compact recording's limit of `topic`, Hz (0: every message); `Err` names a malformed
    /// entry of `compact_channel_hz`.
    pub fn compact_hz(&self, topic: &str) -> Result<f64, String> {
        for e in &self.compact_channel_hz {
            let (t, hz) = parse_live_entry(e)?;
            if t == topic {
                return Ok(hz);
            }
        }
        Ok(0.0)
    }
}

/// One `live_channel_hz` (or `compact_channel_hz`) entry: `"topic=Hz"`.
pub fn parse_live_entry(e: &str) -> Result<(&str, f64), String> {
    let (t, hz) = e
        .split_once('=')
        .ok_or_else(|| format!("{e:?}: expected \"topic=Hz\""))?;
    let hz: f64 = hz
        .trim()
        .parse()
        .map_err(|_| format!("{e:?}: {hz:?} is not a number of Hz"))?;
    if !(hz.is_finite() && hz >= 0.0) || t.trim().is_empty() {
        return Err(format!("{e:?}: a topic and a rate >= 0 Hz"));
    }
    Ok((t.trim(), hz))
}

/// Logging.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Logging {
    /// Default level filter (RUST_LOG overrides).
    pub level: String,
    /// Output format.
    pub format: LogFormat,
}
