//! The CAN process tests' side of iceoryx2, standing in for the controller: a JointCommand and a
//! SafetyCommand publisher, JointState and the CAN driver's NodeStatus subscribers
//! (tests/can_process.rs, tests/can_safety.rs).

use std::time::{Duration, Instant};

use husky_config::Config;
use ipc_types::{
    Header, JOINTS, JointCommand, JointMode, JointState, Message, NodeStatus, SafetyCommand, Source,
};

use super::LoggedProc;

/// The longest a test waits for a JointState it commands towards (generous: the processes share
/// two cores with other builds and tests).
pub const WAIT: Duration = Duration::from_secs(60);
/// A JointCommand every 5 ms while waiting (the controller sends one every 0.5 ms; 200 Hz keeps
/// the driver's 20 ms command watchdog well satisfied).
pub const COMMAND_PERIOD: Duration = Duration::from_millis(5);

/// A test's controller (module docs).
pub struct Commander {
    _node: iceoryx2::node::Node<ipc_types::Ipc>,
    cmd: ipc_types::Pub<JointCommand>,
    safety: ipc_types::Pub<SafetyCommand>,
    state: ipc_types::Sub<JointState>,
    status: ipc_types::Sub<NodeStatus>,
    seq: u64,
}

impl Commander {
    /// Its ports under `config`'s prefix.
    pub fn new(config: &Config) -> Self {
        let node = husky_runtime::create_node(config, "test-controller").expect("node");
        let cmd = ipc_types::publisher(&ipc_types::joint_command(&node).expect("channel"))
            .expect("publisher");
        let safety = ipc_types::publisher(&ipc_types::safety_command(&node).expect("channel"))
            .expect("publisher");
        let state = ipc_types::subscriber(&ipc_types::joint_state(&node).expect("channel"), 1024)
            .expect("subscriber");
        let status = ipc_types::subscriber(
            &ipc_types::node_status(&node, "can-driver").expect("channel"),
            64,
        )
        .expect("subscriber");
        Self {
            _node: node,
            cmd,
            safety,
            state,
            status,
            seq: 0,
        }
    }

    /// One JointCommand: `mode`, `position`, a new seq, stamped now.
    pub fn send(&mut self, mode: JointMode, position: &[f64; JOINTS]) {
        self.seq += 1;
        let mut c = JointCommand::zeroed();
        c.header = Header::new(Source::Software, 7, self.seq, husky_runtime::monotonic_ns());
        c.position = *position;
        c.mode = mode as u32;
        ipc_types::send(&self.cmd, &c).expect("send JointCommand");
    }

    /// Publishes `msg` (stamped now when it has no stamp); the time of the publish, ns.
    pub fn safety(&mut self, msg: &SafetyCommand) -> u64 {
        let mut m = *msg;
        if m.header.stamp_ns == 0 {
            m.header = Header::new(Source::Software, 7, 1, husky_runtime::monotonic_ns());
        }
        let t = husky_runtime::monotonic_ns();
        ipc_types::send(&self.safety, &m).expect("send SafetyCommand");
        t
    }

    /// Every JointState received since the last call.
    pub fn states(&self) -> Vec<JointState> {
        let mut v = Vec::new();
        while let Ok(Some(s)) = self.state.receive() {
            v.push(*s.payload());
        }
        v
    }

    /// Every NodeStatus of the CAN driver received since the last call.
    pub fn statuses(&self) -> Vec<NodeStatus> {
        let mut v = Vec::new();
        while let Ok(Some(s)) = self.status.receive() {
            v.push(*s.payload());
        }
        v
    }

    /// Sends `mode`/`position` every [`COMMAND_PERIOD`] until a JointState satisfies `done`;
    /// returns it. Every JointState on the way must be the driver's (source Hardware) and valid.
    pub fn command_until(
        &mut self,
        mode: JointMode,
        position: &[f64; JOINTS],
        what: &str,
        driver: &LoggedProc,
        mut done: impl FnMut(&JointState) -> bool,
    ) -> JointState {
        let t0 = Instant::now();
        let mut last = None;
        loop {
            self.send(mode, position);
            for s in self.states() {
                assert_eq!(s.header.source(), Some(Source::Hardware), "{s:?}");
                assert!(s.validate().is_ok(), "{s:?}");
                if done(&s) {
                    return s;
                }
                last = Some(s);
            }
            assert!(
                t0.elapsed() < WAIT,
                "no JointState where {what}; last: {last:?}\ndriver log:\n{}",
                driver.log()
            );
            std::thread::sleep(COMMAND_PERIOD);
        }
    }

    /// Keeps commanding `mode`/`position` for `d` (the states received are dropped).
    pub fn command_for(&mut self, mode: JointMode, position: &[f64; JOINTS], d: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < d {
            self.send(mode, position);
            let _ = self.states();
            std::thread::sleep(COMMAND_PERIOD);
        }
    }
}
