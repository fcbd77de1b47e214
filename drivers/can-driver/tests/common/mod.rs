//! A deterministic test rig: bus masters and simulated drives on in-process buses, stepped in
//! simulated time from one thread (no clock, no threads: the same run every time).

#![allow(dead_code)]

use husky_can_driver::sim::{SimDrive, SimDriveParams};
use husky_can_driver::transport::CanTransport;
use husky_can_driver::transport::inproc::{InProcBus, InProcEndpoint};
use husky_can_driver::{BusConfig, BusMaster, CanFrame, Outbox, bus_configs};
use husky_config::Config;
use ipc_types::{Header, JOINTS, JointCommand, JointMode, JointState, Message, Source};

/// Simulated time per step: 100 us (each hop over the bus costs one step).
pub const STEP_NS: u64 = 100_000;

pub struct Rig {
    pub masters: Vec<BusMaster>,
    pub sims: Vec<Vec<SimDrive>>,
    master_ep: Vec<InProcEndpoint>,
    sim_ep: Vec<InProcEndpoint>,
    spy_ep: Vec<InProcEndpoint>,
    /// Every frame on each bus, with the time it was seen.
    pub log: Vec<Vec<(u64, CanFrame)>>,
    pub now_ns: u64,
    out: Outbox,
    /// When set, `step` hands this command to every master before polling.
    pub streaming: Option<JointCommand>,
    /// When set, the masters are not stepped: a dead master (SIGKILL, a cut cable).
    pub masters_silent: bool,
}

pub fn config(overlay: &str) -> Config {
    match Config::from_toml_str(overlay, "test") {
        Ok(c) => c,
        Err(e) => panic!("test config: {e}"),
    }
}

impl Rig {
    pub fn new(overlay: &str) -> Self {
        Self::new_with(overlay, |_, _| SimDriveParams::default())
    }

    pub fn new_with(overlay: &str, params: impl Fn(usize, usize) -> SimDriveParams) -> Self {
        let buses = bus_configs(&config(overlay)).expect("bus configs");
        Self::with_sims(&buses, params)
    }

    /// Buses and one simulated drive per configured drive, with parameters from `params(bus, i)`.
    pub fn with_sims(buses: &[BusConfig], params: impl Fn(usize, usize) -> SimDriveParams) -> Self {
        let mut r = Self {
            masters: Vec::new(),
            sims: Vec::new(),
            master_ep: Vec::new(),
            sim_ep: Vec::new(),
            spy_ep: Vec::new(),
            log: Vec::new(),
            now_ns: 0,
            out: Outbox::new(),
            streaming: None,
            masters_silent: false,
        };
        for (b, cfg) in buses.iter().enumerate() {
            let bus = InProcBus::new(&cfg.interface);
            r.masters.push(BusMaster::new(cfg).expect("bus master"));
            r.master_ep.push(bus.endpoint());
            r.sim_ep.push(bus.endpoint());
            r.spy_ep.push(bus.endpoint());
            r.log.push(Vec::new());
            r.sims.push(
                cfg.drives
                    .iter()
                    .enumerate()
                    .map(|(i, d)| {
                        let mut p = params(b, i);
                        p.rated_torque_mnm = d.rated_torque_mnm;
                        SimDrive::new(d.node, p)
                    })
                    .collect(),
            );
        }
        r
    }

    pub fn step(&mut self) {
        let now = self.now_ns;
        for b in 0..self.masters.len() {
            if self.masters_silent {
                while self.master_ep[b].try_recv().expect("recv").is_some() {}
            } else {
                self.step_master(b, now);
            }
            self.step_sims(b, now);
        }
        self.now_ns += STEP_NS;
    }

    fn step_master(&mut self, b: usize, now: u64) {
        {
            if let Some(cmd) = &self.streaming {
                self.masters[b]
                    .set_command(cmd, now)
                    .expect("command accepted");
            }
            while let Some(f) = self.master_ep[b].try_recv().expect("recv") {
                self.masters[b].handle_frame(&f, now, &mut self.out);
            }
            self.masters[b].poll(now, &mut self.out);
            for f in self.out.frames() {
                self.master_ep[b].send(f).expect("send");
            }
            self.out.clear();
        }
    }

    fn step_sims(&mut self, b: usize, now: u64) {
        {
            while let Some(f) = self.sim_ep[b].try_recv().expect("recv") {
                for s in &mut self.sims[b] {
                    s.handle_frame(&f, now, &mut self.out);
                }
            }
            for s in &mut self.sims[b] {
                s.poll(now, &mut self.out);
            }
            for f in self.out.frames() {
                self.sim_ep[b].send(f).expect("send");
            }
            self.out.clear();
            while let Some(f) = self.spy_ep[b].try_recv().expect("recv") {
                self.log[b].push((now, f));
            }
        }
    }

    pub fn run_ms(&mut self, ms: f64) {
        let end = self.now_ns + (ms * 1e6) as u64;
        while self.now_ns < end {
            self.step();
        }
    }

    /// Steps until `cond` holds or `max_ms` of simulated time passed; true when it held.
    pub fn run_until(&mut self, max_ms: f64, cond: impl Fn(&Rig) -> bool) -> bool {
        let end = self.now_ns + (max_ms * 1e6) as u64;
        while self.now_ns < end {
            if cond(self) {
                return true;
            }
            self.step();
        }
        cond(self)
    }

    pub fn all_enabled(&self) -> bool {
        self.masters.iter().all(BusMaster::all_enabled)
    }

    pub fn boot(&mut self) {
        assert!(
            self.run_until(5_000.0, Rig::all_enabled),
            "drives did not boot: {:?}",
            self.problems()
        );
    }

    pub fn problems(&self) -> Vec<String> {
        self.masters
            .iter()
            .filter_map(|m| m.problem().map(|p| p.to_string()))
            .collect()
    }

    pub fn joint_state(&self) -> JointState {
        let mut s = JointState::zeroed();
        s.header = Header::new(Source::Hardware, 1, 0, self.now_ns);
        for m in &self.masters {
            m.write_joint_state(&mut s);
        }
        s
    }

    /// (bus, index) of the drive of `joint`.
    pub fn locate(&self, joint: usize) -> (usize, usize) {
        for (b, m) in self.masters.iter().enumerate() {
            for i in 0..m.drive_count() {
                if m.drive(i).map(|d| d.config.joint.get()) == Some(joint) {
                    return (b, i);
                }
            }
        }
        panic!("no drive for joint {joint}");
    }

    pub fn sim(&mut self, joint: usize) -> &mut SimDrive {
        let (b, i) = self.locate(joint);
        &mut self.sims[b][i]
    }

    pub fn drive(&self, joint: usize) -> husky_can_driver::DriveStatus {
        let (b, i) = self.locate(joint);
        self.masters[b].drive(i).expect("drive")
    }

    /// Frames on the bus of `joint` with identifier `id`, after `since_ns`.
    pub fn frames(&self, joint: usize, id: u16, since_ns: u64) -> Vec<CanFrame> {
        let (b, _) = self.locate(joint);
        self.log[b]
            .iter()
            .filter(|(t, f)| *t >= since_ns && f.id().raw() == id)
            .map(|(_, f)| *f)
            .collect()
    }
}

impl Rig {
    /// The newest TPDO1, TPDO2 and heartbeat of every drive on `bus`: what the master receives
    /// in one steady-state cycle (plus a heartbeat).
    pub fn steady_frames(&self, bus: usize) -> Vec<CanFrame> {
        let mut v = Vec::new();
        for i in 0..self.masters[bus].drive_count() {
            let n = u16::from(self.masters[bus].drive(i).expect("drive").config.node.get());
            for id in [0x180 + n, 0x280 + n, 0x700 + n] {
                let f = self.log[bus].iter().rev().find(|(_, f)| f.id().raw() == id);
                v.push(f.expect("frame seen").1);
            }
        }
        v
    }
}

/// A Track command with `position` (rad).
pub fn track(position: [f64; JOINTS]) -> JointCommand {
    let mut c = JointCommand::zeroed();
    c.header = Header::new(Source::Software, 1, 0, 0);
    c.position = position;
    c.mode = JointMode::Track as u32;
    c
}

/// Controlwords of RPDO1 frames, consecutive repeats removed.
pub fn controlword_sequence(frames: &[CanFrame]) -> Vec<u16> {
    let mut v: Vec<u16> = Vec::new();
    for f in frames {
        let d = f.data();
        let cw = u16::from_le_bytes([d[0], d[1]]);
        if v.last() != Some(&cw) {
            v.push(cw);
        }
    }
    v
}
