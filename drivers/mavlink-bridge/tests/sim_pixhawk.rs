//! The real bridge core (`Bridge`) against the simulated Pixhawk (`SimPixhawk`), in process, on
//! virtual time: every byte goes through the crate's codec both ways, no sockets, no clock, so
//! the times below are exact. Checked against closed forms and the autopilots' documented
//! behaviour (docs/mavlink-bridge.md, docs/sim-pixhawk.md), not against the code's own numbers:
//! - the first-order fan lag: `T(t) = T* (1 - exp(-(t - t0) / tau))` after a step, and
//!   `T(t0) exp(-(t - t0) / tau)` after a disarm;
//! - the frames: a plant turned +90 deg about our z up is at yaw -90 deg in NED, a level plant at
//!   rest reads -g on the FRD z accelerometer, a left yaw rate is a negative FRD z rate;
//! - the streams at the intervals the bridge asks for (4 ms: 250 per second);
//! - the IMU average keeps the noise density: 2 kHz white noise of standard deviation s averaged
//!   over 8 ticks has s / sqrt(8);
//! - the failsafes: PX4 disarms COM_DL_LOSS_T = 5 s after the last GCS heartbeat and not before;
//!   ArduPilot keeps the last override after RC_OVERRIDE_TIME (no receiver) and zeroes the fans
//!   1 s after it in the RC failsafe.

use husky_config::{Config, MavBackend};
use husky_mavlink_bridge::codec::DecoderConfig;
use husky_mavlink_bridge::sim_pixhawk::{
    ATTITUDE_QUATERNION_ID, HIGHRES_IMU_ID, PlantImu, RC_FAILSAFE_NS, SimPixhawk, SimPixhawkConfig,
};
use husky_mavlink_bridge::{Bridge, BridgeConfig, Decoder, Encoder, MavMessage};
use ipc_types::{BodyState, Header, Message, Source, ThrustCommand, body_valid};
use mavlink::dialects::common::*;

const MS: u64 = 1_000_000;
/// The robot's tick: 2 kHz.
const TICK: u64 = MS / 2;
const T0: u64 = 1_000 * MS;

fn config(backend: MavBackend) -> Config {
    let mut c = Config::defaults();
    c.mavlink.backend = backend;
    c
}

fn cmd(thrust: [f64; 4], armed: bool) -> ThrustCommand {
    let mut c = ThrustCommand::zeroed();
    c.header = Header::new(Source::Software, 1, 0, 0);
    c.thrust_n = thrust;
    c.armed = u32::from(armed);
    c
}

/// The bridge and the simulated Pixhawk wired together through the codec.
struct Rig {
    bridge: Bridge,
    sim: SimPixhawk,
    /// The bridge's side of the wire.
    enc: Encoder,
    dec: Decoder,
    now: u64,
    plant: PlantImu,
    /// The ThrustCommand the controller sends every tick.
    command: ThrustCommand,
    /// false: the bridge is dead (nothing of it reaches the sim).
    bridge_alive: bool,
    /// Bridge messages that may pass (a test drops some kinds).
    pass: fn(&MavMessage) -> bool,
    /// Every message from the sim, with its time.
    from_sim: Vec<(u64, MavMessage)>,
    /// When a bridge message last reached the sim, by kind.
    last_heartbeat_in: u64,
    last_thrust_in: u64,
    body: Option<BodyState>,
    tau_s: f64,
}

impl Rig {
    fn new(c: &Config) -> Self {
        let m = &c.mavlink;
        let sim = SimPixhawk::new(SimPixhawkConfig::from_config(c).unwrap(), T0, 0);
        Self {
            bridge: Bridge::new(BridgeConfig::from_config(m).unwrap(), 3, T0),
            sim,
            enc: Encoder::new(m.system_id, m.component_id, None),
            dec: Decoder::new(DecoderConfig {
                expected_system: m.target_system,
                signing: None,
            }),
            now: T0,
            plant: PlantImu::LEVEL_AT_REST,
            command: cmd([0.0; 4], false),
            bridge_alive: true,
            pass: |_| true,
            from_sim: Vec::new(),
            last_heartbeat_in: 0,
            last_thrust_in: 0,
            body: None,
            tau_s: c.sim.fan_lag_ms * 1e-3,
        }
    }

    /// One robot tick: the sim ticks, its frames reach the bridge, the bridge takes the
    /// controller's command and polls, its frames reach the sim.
    fn step(&mut self) {
        self.now += TICK;
        let now = self.now;
        self.sim.tick(now, &self.plant);
        let mut frames: Vec<Vec<u8>> = Vec::new();
        self.sim.drain(|f| frames.push(f.to_vec()));
        for f in frames {
            self.dec.push_datagram(&f);
            while let Some((h, m)) = self.dec.next_message(0) {
                self.bridge.on_mavlink(&h, &m, now);
                self.from_sim.push((now, m));
            }
        }
        let _ = self.bridge.on_thrust_command(&self.command, now);
        let out: Vec<MavMessage> = self.bridge.poll(now).iter().cloned().collect();
        for m in out {
            if !self.bridge_alive || !(self.pass)(&m) {
                continue;
            }
            match &m {
                MavMessage::HEARTBEAT(_) => self.last_heartbeat_in = now,
                MavMessage::RC_CHANNELS_OVERRIDE(_) => self.last_thrust_in = now,
                MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_ACTUATOR => {
                    self.last_thrust_in = now
                }
                _ => {}
            }
            let bytes = self.enc.encode(&m, 0).to_vec();
            self.sim.receive(&bytes, now);
        }
        if let Some(b) = self.bridge.body_state(now) {
            self.body = Some(b);
        }
    }

    fn run_ms(&mut self, ms: u64) {
        for _ in 0..ms * MS / TICK {
            self.step();
        }
    }

    /// Steps until `cond` holds (at most `ms`); returns the time it first held.
    fn until(&mut self, ms: u64, mut cond: impl FnMut(&Self) -> bool) -> u64 {
        for _ in 0..ms * MS / TICK {
            self.step();
            if cond(self) {
                return self.now;
            }
        }
        panic!("not within {ms} ms: {:?}", self.sim);
    }

    /// Started, failsafe parameters confirmed, streams requested, disarmed.
    fn ready(c: &Config) -> Self {
        let mut r = Self::new(c);
        r.run_ms(1500);
        assert!(
            r.bridge.params().confirmed(),
            "{:?}",
            r.bridge.params().state()
        );
        r
    }

    /// Armed, thrusting `thrust` and settled (10 tau).
    fn thrusting(c: &Config, thrust: [f64; 4]) -> Self {
        let mut r = Self::ready(c);
        r.command = cmd(thrust, true);
        r.until(2000, |r| r.sim.armed());
        r.run_ms((10.0 * r.tau_s * 1e3) as u64 + 10);
        for k in 0..4 {
            assert!(
                (r.sim.fan_thrust()[k] - thrust[k]).abs() < 0.02,
                "{:?}",
                r.sim
            );
        }
        r
    }

    fn count(&self, after: u64, pred: impl Fn(&MavMessage) -> bool) -> usize {
        self.from_sim
            .iter()
            .filter(|(t, m)| *t > after && pred(m))
            .count()
    }
}

/// How far the commanded thrust may be from the ThrustCommand's: px4 carries the command as f32
/// (~1e-7 of full scale), ArduPilot as a whole microsecond of PWM (half of it, times the table's
/// steepest 4.61 N / 230 us).
fn carried(backend: MavBackend) -> f64 {
    match backend {
        MavBackend::Px4 => 1e-5,
        MavBackend::Ardupilot => 0.5 * 4.61 / 230.0 + 1e-9,
    }
}

fn arms_sets_params_and_thrust_follows_the_first_order_lag(backend: MavBackend) {
    let c = config(backend);
    // The firmware defaults are not what the bridge needs: it has to set them.
    let fresh = SimPixhawk::new(SimPixhawkConfig::from_config(&c).unwrap(), 0, 0);
    let mut r = Rig::ready(&c);
    let entries = match backend {
        MavBackend::Px4 => &c.mavlink.px4_params,
        MavBackend::Ardupilot => &c.mavlink.ardupilot_params,
    };
    let mut changed = 0;
    for e in entries {
        let (name, value) = e.split_once('=').unwrap();
        let v: f32 = value.parse().unwrap();
        assert_eq!(r.sim.param(name), Some(v), "{name} on the sim");
        if fresh.param(name) != Some(v) {
            changed += 1;
        }
    }
    assert!(
        changed >= 3,
        "only {changed} parameters differ from the defaults"
    );
    assert!(!r.sim.armed());
    assert_eq!(r.sim.fan_thrust(), [0.0; 4]);

    let want = [2.0, 5.0, 12.0, 19.61];
    r.command = cmd(want, true);
    let t0 = r.until(100, |r| r.sim.commanded_thrust() != [0.0; 4]);
    assert!(r.sim.armed(), "thrust before the arm");
    let target = r.sim.commanded_thrust();
    for k in 0..4 {
        assert!(
            (target[k] - want[k]).abs() <= carried(backend),
            "fan {k}: {} N commanded for {} N",
            target[k],
            want[k]
        );
    }
    let tau = r.tau_s;
    assert!(tau > 0.0);
    let mut worst: f64 = 0.0;
    for _ in 0..(5.0 * tau * 2000.0) as usize {
        r.step();
        let t = (r.now - t0) as f64 * 1e-9;
        for k in 0..4 {
            let closed = target[k] * (1.0 - (-t / tau).exp());
            worst = worst.max((r.sim.fan_thrust()[k] - closed).abs());
        }
    }
    eprintln!("{backend:?}: lag vs closed form, worst {worst:e} N over 5 tau");
    assert!(worst < 1e-9, "{worst}");

    // Disarm: the bridge sends zero and the disarm; the fans decay from where they were.
    r.command = cmd(want, false);
    r.command.thrust_n = [0.0; 4];
    let before = r.sim.fan_thrust();
    let t1 = r.until(100, |r| r.sim.commanded_thrust() == [0.0; 4]);
    let at_t1 = r.sim.fan_thrust();
    for k in 0..4 {
        // One tick of rise at most between the last step and t1.
        assert!(at_t1[k] >= before[k] - 1e-9 && at_t1[k] <= target[k] + 1e-9);
    }
    r.until(2000, |r| !r.sim.armed());
    while r.now < t1 + (tau * 1e9) as u64 {
        r.step();
    }
    let t = (r.now - t1) as f64 * 1e-9;
    for k in 0..4 {
        let closed = at_t1[k] * (-t / tau).exp();
        assert!((r.sim.fan_thrust()[k] - closed).abs() < 1e-9, "fan {k}");
    }
    r.run_ms(1000);
    assert!(r.sim.fan_thrust().iter().all(|t| *t < 1e-6), "{:?}", r.sim);
    assert_eq!(r.sim.commanded_thrust(), [0.0; 4]);
}

#[test]
fn px4_arms_sets_params_and_thrust_follows_the_first_order_lag() {
    arms_sets_params_and_thrust_follows_the_first_order_lag(MavBackend::Px4);
}

#[test]
fn ardupilot_arms_sets_params_and_thrust_follows_the_first_order_lag() {
    arms_sets_params_and_thrust_follows_the_first_order_lag(MavBackend::Ardupilot);
}

/// `[w, x, y, z]` for a rotation of `angle` about the unit `axis`.
fn axis_angle(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [c, axis[0] * s, axis[1] * s, axis[2] * s]
}

fn body_state_is_the_plant_state(backend: MavBackend) {
    let mut r = Rig::ready(&config(backend));
    let n = (0.2f64 * 0.2 + 0.5 * 0.5 + 0.8 * 0.8).sqrt();
    r.plant = PlantImu {
        orientation: axis_angle([0.2 / n, -0.5 / n, 0.8 / n], 2.1),
        angular_velocity: [0.4, -0.7, 1.3],
        specific_force: [1.5, -2.5, 9.2],
    };
    r.run_ms(100);
    let b = r.body.expect("a BodyState from the bridge");
    assert_eq!(b.header.source(), Some(Source::Hardware));
    let need = body_valid::ORIENTATION | body_valid::ANGULAR_VELOCITY | body_valid::SPECIFIC_FORCE;
    assert_eq!(b.valid & need, need);
    // float32 on the wire: ~6e-8 relative.
    for i in 0..4 {
        assert!(
            (b.orientation[i] - r.plant.orientation[i]).abs() < 1e-6,
            "q{i}"
        );
    }
    for i in 0..3 {
        assert!((b.angular_velocity[i] - r.plant.angular_velocity[i]).abs() < 1e-6);
        assert!((b.specific_force[i] - r.plant.specific_force[i]).abs() < 1e-5);
    }
}

#[test]
fn px4_body_state_through_the_bridge_is_the_plant_state() {
    body_state_is_the_plant_state(MavBackend::Px4);
}

#[test]
fn ardupilot_body_state_through_the_bridge_is_the_plant_state() {
    body_state_is_the_plant_state(MavBackend::Ardupilot);
}

#[test]
fn the_wire_carries_ned_and_frd() {
    let mut r = Rig::ready(&config(MavBackend::Px4));
    // Nose turned +90 deg about our z up (from north to west), yawing left at 0.3 rad/s, level.
    r.plant = PlantImu {
        orientation: axis_angle([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2),
        angular_velocity: [0.0, 0.0, 0.3],
        specific_force: [0.0, 0.0, 9.81],
    };
    let from = r.now;
    r.run_ms(20);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let att = r
        .from_sim
        .iter()
        .rev()
        .find_map(|(t, m)| match m {
            MavMessage::ATTITUDE_QUATERNION(a) if *t > from => Some(a.clone()),
            _ => None,
        })
        .expect("an ATTITUDE_QUATERNION");
    // West is yaw -90 deg about down in NED: q = (cos -45, 0, 0, sin -45).
    for (got, want) in [att.q1, att.q2, att.q3, att.q4]
        .iter()
        .zip([h, 0.0, 0.0, -h])
    {
        assert!((got - want).abs() < 1e-6, "{att:?}");
    }
    assert!(
        (att.yawspeed + 0.3).abs() < 1e-6,
        "left yaw is negative about down"
    );
    let imu = r
        .from_sim
        .iter()
        .rev()
        .find_map(|(_, m)| match m {
            MavMessage::HIGHRES_IMU(i) => Some(i.clone()),
            _ => None,
        })
        .expect("a HIGHRES_IMU");
    assert!(
        (imu.zacc + 9.81).abs() < 1e-5,
        "at rest FRD z reads -g: {imu:?}"
    );
    assert!((imu.zgyro + 0.3).abs() < 1e-6);
}

#[test]
fn streams_run_at_the_intervals_the_bridge_asked_for() {
    let c = config(MavBackend::Px4);
    let mut r = Rig::ready(&c);
    let us = |hz: f64| (1e6 / hz) as u64;
    assert_eq!(
        r.sim.stream_interval_us(ATTITUDE_QUATERNION_ID),
        Some(us(c.mavlink.attitude_rate_hz))
    );
    assert_eq!(
        r.sim.stream_interval_us(HIGHRES_IMU_ID),
        Some(us(c.mavlink.imu_rate_hz))
    );
    let from = r.now;
    r.run_ms(2000);
    let att = r.count(from, |m| matches!(m, MavMessage::ATTITUDE_QUATERNION(_)));
    let imu = r.count(from, |m| matches!(m, MavMessage::HIGHRES_IMU(_)));
    let hb = r.count(from, |m| matches!(m, MavMessage::HEARTBEAT(_)));
    let want = |hz: f64| (2.0 * hz) as usize;
    assert!(att.abs_diff(want(c.mavlink.attitude_rate_hz)) <= 1, "{att}");
    assert!(imu.abs_diff(want(c.mavlink.imu_rate_hz)) <= 1, "{imu}");
    assert!(hb.abs_diff(2) <= 1, "{hb}");
}

#[test]
fn imu_average_keeps_the_noise_density() {
    let mut r = Rig::ready(&config(MavBackend::Px4));
    // 2 kHz white noise of standard deviation s on x (a small LCG + Box-Muller, independent of
    // the plant's generator); the 250 Hz HIGHRES_IMU averages 8 ticks: s / sqrt(8).
    let s = 0.5;
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut uniform = move || {
        x = x
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((x >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    };
    let from = r.now;
    for _ in 0..40_000 {
        let (u1, u2) = (uniform(), uniform());
        let n = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
        r.plant.specific_force = [s * n, 0.0, 9.81];
        r.step();
    }
    let xs: Vec<f64> = r
        .from_sim
        .iter()
        .filter(|(t, _)| *t > from + 10 * MS)
        .filter_map(|(_, m)| match m {
            MavMessage::HIGHRES_IMU(i) => Some(f64::from(i.xacc)),
            _ => None,
        })
        .collect();
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    let sd = (xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
    let want = s / 8f64.sqrt();
    eprintln!("{} samples, sd {sd:.4} (want {want:.4})", xs.len());
    assert!(xs.len() > 4000);
    assert!((sd / want - 1.0).abs() < 0.05, "sd {sd}, want {want}");
}

#[test]
fn px4_disarms_com_dl_loss_t_after_the_last_gcs_heartbeat() {
    let c = config(MavBackend::Px4);
    let mut r = Rig::thrusting(&c, [3.0, 6.0, 9.0, 12.0]);
    assert_eq!(r.sim.param("COM_DL_LOSS_T"), Some(5.0));
    assert_eq!(r.sim.param("COM_FAIL_ACT_T"), Some(0.0));
    r.bridge_alive = false;
    let last = r.last_heartbeat_in;
    let limit = last + 5_000 * MS;
    while r.now + TICK <= limit {
        r.step();
        assert!(r.sim.armed(), "disarmed {} ms early", (limit - r.now) / MS);
        assert_ne!(r.sim.commanded_thrust(), [0.0; 4]);
    }
    r.step();
    r.step();
    assert!(
        !r.sim.armed(),
        "still armed {} ms after",
        (r.now - limit) / MS
    );
    assert_eq!(r.sim.commanded_thrust(), [0.0; 4]);
    assert_eq!(r.sim.counters().failsafe_disarms, 1);
    r.run_ms(600);
    assert!(r.sim.fan_thrust().iter().all(|t| *t < 1e-3), "{:?}", r.sim);
}

#[test]
fn px4_keeps_the_last_actuator_value_with_no_timeout() {
    let c = config(MavBackend::Px4);
    let mut r = Rig::thrusting(&c, [3.0, 6.0, 9.0, 12.0]);
    let held = r.sim.commanded_thrust();
    // The setpoints stop, the heartbeats go on: the outputs hold.
    r.pass = |m| !matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_ACTUATOR);
    r.run_ms(20_000);
    assert!(r.sim.armed());
    assert_eq!(r.sim.commanded_thrust(), held);
}

#[test]
fn px4_counts_only_gcs_heartbeats_for_the_data_link() {
    // A bridge beating as an onboard controller (18) is no GCS to PX4: the data-link-loss
    // failsafe never sees a link, so a dead bridge leaves the fans running. That is why the
    // bridge beats as MAV_TYPE_GCS (docs/mavlink-bridge.md).
    let mut c = config(MavBackend::Px4);
    c.mavlink.heartbeat_mav_type = 18;
    let mut r = Rig::thrusting(&c, [3.0, 6.0, 9.0, 12.0]);
    r.bridge_alive = false;
    r.run_ms(8_000);
    assert!(r.sim.armed());
    assert_ne!(r.sim.commanded_thrust(), [0.0; 4]);
}

#[test]
fn ardupilot_holds_the_override_then_the_rc_failsafe_zeroes_the_fans() {
    let c = config(MavBackend::Ardupilot);
    let mut r = Rig::thrusting(&c, [3.0, 6.0, 9.0, 12.0]);
    let held = r.sim.commanded_thrust();
    r.bridge_alive = false;
    let last = r.last_thrust_in;
    // Past RC_OVERRIDE_TIME (0.5 s) the channels keep the override: there is no receiver.
    let fs = last + RC_FAILSAFE_NS;
    while r.now + TICK < fs {
        r.step();
        assert_eq!(
            r.sim.commanded_thrust(),
            held,
            "{} ms after",
            (r.now - last) / MS
        );
        assert!(r.sim.armed());
    }
    r.step();
    assert!(r.sim.rc_failsafe(), "{} ms after", (r.now - last) / MS);
    assert!(!r.sim.armed());
    assert_eq!(r.sim.commanded_thrust(), [0.0; 4]);
    r.run_ms(600);
    assert!(r.sim.fan_thrust().iter().all(|t| *t < 1e-3), "{:?}", r.sim);
}

#[test]
fn ardupilot_without_the_throttle_failsafe_keeps_the_fans_running() {
    let mut c = config(MavBackend::Ardupilot);
    c.mavlink.ardupilot_params = [
        "SYSID_MYGCS=1",
        "RC_OVERRIDE_TIME=0.5",
        "SERVO_RC_FS_MSK=15",
    ]
    .map(String::from)
    .to_vec();
    let mut r = Rig::new(&c);
    assert!(r.sim.set_param("FS_THR_ENABLE", 0.0));
    r.run_ms(1500);
    r.command = cmd([3.0, 6.0, 9.0, 12.0], true);
    r.until(2000, |r| r.sim.armed());
    r.run_ms(100);
    let held = r.sim.commanded_thrust();
    r.bridge_alive = false;
    r.run_ms(5_000);
    assert_eq!(r.sim.commanded_thrust(), held);
    assert!(!r.sim.rc_failsafe());
}

#[test]
fn ardupilot_takes_overrides_only_from_sysid_mygcs() {
    let c = config(MavBackend::Ardupilot);
    let mut sim = SimPixhawk::new(SimPixhawkConfig::from_config(&c).unwrap(), T0, 0);
    let mut enc = Encoder::new(1, 191, None);
    let mut ch = [u16::MAX; 18];
    ch[..4].copy_from_slice(&[1500, 1500, 1500, 1500]);
    let o = MavMessage::RC_CHANNELS_OVERRIDE(RC_CHANNELS_OVERRIDE_DATA {
        chan1_raw: ch[0],
        chan2_raw: ch[1],
        chan3_raw: ch[2],
        chan4_raw: ch[3],
        chan5_raw: ch[4],
        chan6_raw: ch[5],
        chan7_raw: ch[6],
        chan8_raw: ch[7],
        target_system: 1,
        target_component: 1,
        chan9_raw: ch[8],
        chan10_raw: ch[9],
        chan11_raw: ch[10],
        chan12_raw: ch[11],
        chan13_raw: ch[12],
        chan14_raw: ch[13],
        chan15_raw: ch[14],
        chan16_raw: ch[15],
        chan17_raw: ch[16],
        chan18_raw: ch[17],
    });
    // SYSID_MYGCS is 255 at boot: our system 1 is not the GCS yet.
    sim.receive(enc.encode(&o, 0), T0 + MS);
    assert_eq!(sim.counters().overrides_refused, 1);
    assert_eq!(sim.commanded_thrust(), [0.0; 4]);
    assert!(sim.set_param("SYSID_MYGCS", 1.0));
    sim.receive(enc.encode(&o, 0), T0 + 2 * MS);
    let cal = SimPixhawkConfig::from_config(&c).unwrap().calibration;
    assert_eq!(sim.commanded_thrust(), [cal.thrust(1500.0); 4]);
    // 1500 us is between 1350 (5 N) and 1550 (10 N): 5 + 150 / 200 * 5.
    assert!((cal.thrust(1500.0) - 8.75).abs() < 1e-12);
}
