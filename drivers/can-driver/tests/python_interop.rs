//! Interoperability with independent peers: python-can 4.6.1 (`udp_multicast` interface) and the
//! `canopen` 2.4.1 SDO client, from the venv made by `scripts/setup-python-peers`.
//!
//! The Python peers stay on loopback: python-can joins its group on INADDR_ANY and sends on the
//! default route's interface, so each script sets IP_MULTICAST_IF to 127.0.0.1 and adds a
//! membership on 127.0.0.1 on the bus's own socket. The bytes on the wire are python-can's.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::Duration;

use husky_can_driver::runner::{MonotonicClock, run_can_sim};
use husky_can_driver::sim::{SimDrive, SimDriveParams};
use husky_can_driver::transport::CanTransport;
use husky_can_driver::transport::udp_multicast::{
    DEFAULT_GROUP, UdpMulticastConfig, UdpMulticastTransport, pack, unpack,
};
use husky_can_driver::{CanFrame, CobId, NodeId};

/// The venv's python: $HUSKY_PYTHON, else `.venv/bin/python` at the workspace root.
fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("HUSKY_PYTHON") {
        return PathBuf::from(p);
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        p.exists(),
        "no Python peers: HUSKY_PYTHON is unset and {} does not exist; run scripts/setup-python-peers",
        p.display()
    );
    p
}

const LOOPBACK: &str = r#"
import socket
def loopback(sock, group):
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                    socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
"#;

struct Peer {
    child: Child,
    out: BufReader<ChildStdout>,
}

impl Peer {
    fn spawn(script: &str, args: &[&str]) -> Self {
        let mut child = Command::new(python())
            .arg("-c")
            .arg(format!("{LOOPBACK}\n{script}"))
            .args(args)
            .stdout(Stdio::piped())
            .stdin(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the Python peer");
        let out = BufReader::new(child.stdout.take().expect("stdout"));
        Self { child, out }
    }
    fn line(&mut self) -> String {
        let mut s = String::new();
        let n = self.out.read_line(&mut s).expect("read the peer");
        assert!(n > 0, "the Python peer exited early");
        s.trim_end().to_string()
    }
    fn say(&mut self, s: &str) {
        let stdin = self.child.stdin.as_mut().expect("stdin");
        writeln!(stdin, "{s}").expect("write the peer");
        stdin.flush().expect("flush");
    }
    fn finish(mut self) {
        drop(self.child.stdin.take());
        let st = self.child.wait().expect("wait for the peer");
        assert!(st.success(), "the Python peer failed: {st}");
    }
}

fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new(CobId::new(id).unwrap(), data).unwrap()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn our_msgpack_is_byte_for_byte_python_cans_pack_message() {
    let frames = [
        (frame(0x080, &[]), 0.0),
        (frame(0x000, &[0x82, 0x05]), 1.25),
        (
            frame(0x605, &[0x2B, 0x17, 0x10, 0x00, 0x64, 0x00, 0x00, 0x00]),
            1_765_000_000.123_456,
        ),
        (frame(0x7FF, &[0xFF; 8]), -3.5),
        (frame(0x17F, &[0x37, 0x02, 0x56, 0x34, 0x12, 0x00]), 42.0),
    ];
    let mut p = Peer::spawn(
        r#"
import sys, can
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
for line in sys.stdin:
    ts, ident, data = line.split()
    m = can.Message(timestamp=float(ts), arbitration_id=int(ident, 16), is_extended_id=False,
                    data=bytes.fromhex(data if data != "-" else ""))
    packed = pack_message(m)
    back = unpack_message(packed)
    assert back.arbitration_id == m.arbitration_id and back.data == m.data
    print(packed.hex(), flush=True)
"#,
        &[],
    );
    for (f, ts) in frames {
        let d = hex(f.data());
        p.say(&format!(
            "{ts:?} {:x} {}",
            f.id().raw(),
            if d.is_empty() { "-" } else { &d }
        ));
        let theirs = p.line();
        let mut buf = [0u8; 256];
        let n = pack(&f, ts, &mut buf);
        assert_eq!(hex(&buf[..n]), theirs, "frame {f}");
        let bytes: Vec<u8> = (0..theirs.len() / 2)
            .map(|i| u8::from_str_radix(&theirs[2 * i..2 * i + 2], 16).unwrap())
            .collect();
        assert_eq!(unpack(&bytes), Ok(f));
    }
    p.finish();
}

#[test]
fn python_can_bus_receives_our_frames_and_we_receive_its_frames() {
    const PORT: u16 = 47411;
    let ours = [
        frame(0x080, &[]),
        frame(0x000, &[0x01, 0x00]),
        frame(0x601, &[0x23, 0x00, 0x14, 0x01, 0x01, 0x02, 0x00, 0x80]),
        frame(0x201, &[0x0F, 0x00, 0x78, 0x56, 0x34, 0x12]),
    ];
    let theirs = [
        frame(0x181, &[0x37, 0x12, 0x78, 0x56, 0x34, 0x12]),
        frame(0x701, &[0x05]),
        frame(0x581, &[0x60, 0x00, 0x14, 0x01, 0, 0, 0, 0]),
    ];
    let mut t =
        UdpMulticastTransport::open("py0", UdpMulticastConfig::loopback(DEFAULT_GROUP, PORT))
            .unwrap();
    let mut p = Peer::spawn(
        r#"
import sys, can
group, port, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
bus = can.Bus(interface="udp_multicast", channel=group, port=port)
loopback(bus._multicast._socket, group)
print("ready", flush=True)
for _ in range(n):
    m = bus.recv(timeout=30)
    assert m is not None, "timeout"
    print("rx %03x %d %d %d %d %s" % (m.arbitration_id, m.is_extended_id, m.is_remote_frame,
          m.is_error_frame, m.dlc, m.data.hex() or "-"), flush=True)
for line in sys.stdin:
    ident, data = line.split()
    if ident == "ext":
        # An extended frame: not CAN 2.0A, the receiver must drop it.
        bus.send(can.Message(arbitration_id=0x18FF50E5, is_extended_id=True, data=b"\x01"))
        continue
    bus.send(can.Message(arbitration_id=int(ident, 16), is_extended_id=False,
                         data=bytes.fromhex(data if data != "-" else "")))
    print("sent", flush=True)
bus.shutdown()
"#,
        &[
            &DEFAULT_GROUP.to_string(),
            &PORT.to_string(),
            &ours.len().to_string(),
        ],
    );
    assert_eq!(p.line(), "ready");
    for f in &ours {
        t.send(f).unwrap();
    }
    for f in &ours {
        let d = hex(f.data());
        let want = format!(
            "rx {:03x} 0 0 0 {} {}",
            f.id().raw(),
            f.dlc(),
            if d.is_empty() { "-" } else { &d }
        );
        assert_eq!(p.line(), want);
    }
    p.say("ext -");
    for f in &theirs {
        p.say(&format!("{:x} {}", f.id().raw(), hex(f.data())));
        assert_eq!(p.line(), "sent");
    }
    for f in &theirs {
        assert_eq!(t.recv_timeout(Duration::from_secs(30)).unwrap(), Some(*f));
    }
    p.finish();
    assert_eq!(t.dropped(), 1, "the extended frame is dropped and counted");
    assert_eq!(
        t.try_recv().unwrap(),
        None,
        "nothing else, and none of our own frames"
    );
}

#[test]
fn canopen_sdo_client_talks_to_our_simulated_drive() {
    const PORT: u16 = 47412;
    let stop = Arc::new(AtomicBool::new(false));
    let mut t =
        UdpMulticastTransport::open("py1", UdpMulticastConfig::loopback(DEFAULT_GROUP, PORT))
            .unwrap();
    let s2 = Arc::clone(&stop);
    let sim = thread::spawn(move || {
        let mut drives = [SimDrive::new(
            NodeId::new(5).unwrap(),
            SimDriveParams::default(),
        )];
        run_can_sim(
            &mut t,
            &mut drives,
            &MonotonicClock,
            &s2,
            Duration::from_millis(1),
        )
    });
    let mut p = Peer::spawn(
        r#"
import sys, time, canopen
group, port = sys.argv[1], int(sys.argv[2])
net = canopen.Network()
net.connect(interface="udp_multicast", channel=group, port=port)
loopback(net.bus._multicast._socket, group)
node = canopen.RemoteNode(5, canopen.ObjectDictionary())
net.add_node(node)
states = []
node.nmt.add_heartbeat_callback(lambda s: states.append(s))
end = time.time() + 30
while 0 not in states and time.time() < end:
    node.nmt.send_command(0x82)          # reset communication
    time.sleep(0.2)
print("bootup", 0 in states, flush=True)
print("device_type", node.sdo.upload(0x1000, 0).hex(), flush=True)
print("vendor", node.sdo.upload(0x1018, 1).hex(), flush=True)
node.sdo.download(0x1017, 0, (100).to_bytes(2, "little"))
print("heartbeat_ms", int.from_bytes(node.sdo.upload(0x1017, 0), "little"), flush=True)
for index, sub, data in ((0x2000, 0, None), (0x6041, 0, b"\x00\x00"), (0x6060, 0, b"\x07"), (0x1017, 0, b"\x01")):
    try:
        if data is None:
            node.sdo.upload(index, sub)
        else:
            node.sdo.download(index, sub, data)
        print("no abort", flush=True)
    except canopen.SdoAbortedError as e:
        print("abort 0x%08X" % e.code, flush=True)
node.sdo.download(0x6060, 0, b"\x08")
print("mode", node.sdo.upload(0x6061, 0).hex(), flush=True)
node.nmt.state = "OPERATIONAL"
print("nmt", node.nmt.wait_for_heartbeat(5), flush=True)
net.disconnect()
"#,
        &[&DEFAULT_GROUP.to_string(), &PORT.to_string()],
    );
    let lines: Vec<String> = (0..10).map(|_| p.line()).collect();
    p.finish();
    stop.store(true, Ordering::Release);
    sim.join().unwrap().unwrap();
    assert_eq!(
        lines,
        [
            "bootup True",
            "device_type 92010200",
            "vendor 9a000000",
            "heartbeat_ms 100",
            "abort 0x06020000",
            "abort 0x06010002",
            "abort 0x06090030",
            "abort 0x06070010",
            "mode 08",
            "nmt OPERATIONAL",
        ]
    );
}

#[test]
fn canopen_master_sees_our_simulated_drive_fault_when_its_heartbeat_stops() {
    // The `canopen` stack plays the master: it sets the drive's heartbeat consumer 0x1016:01 on
    // its own heartbeat (node 127, 100 ms), enables the drive by SDO, produces heartbeats, then
    // falls silent. CiA 301/402: EMCY 0x8130 and the fault reaction (0x6007 = 1: Fault).
    const PORT: u16 = 47413;
    let stop = Arc::new(AtomicBool::new(false));
    let mut t =
        UdpMulticastTransport::open("py2", UdpMulticastConfig::loopback(DEFAULT_GROUP, PORT))
            .unwrap();
    let s2 = Arc::clone(&stop);
    let sim = thread::spawn(move || {
        let mut drives = [SimDrive::new(
            NodeId::new(6).unwrap(),
            SimDriveParams::default(),
        )];
        run_can_sim(
            &mut t,
            &mut drives,
            &MonotonicClock,
            &s2,
            Duration::from_millis(1),
        )
    });
    let mut p = Peer::spawn(
        r#"
import sys, time, canopen
group, port = sys.argv[1], int(sys.argv[2])
net = canopen.Network()
net.connect(interface="udp_multicast", channel=group, port=port)
loopback(net.bus._multicast._socket, group)
node = canopen.RemoteNode(6, canopen.ObjectDictionary())
net.add_node(node)
states = []
node.nmt.add_heartbeat_callback(lambda s: states.append(s))
end = time.time() + 30
while 0 not in states and time.time() < end:
    node.nmt.send_command(0x82)
    time.sleep(0.2)
node.sdo.download(0x1016, 1, ((127 << 16) | 100).to_bytes(4, "little"))
node.sdo.download(0x6007, 0, (1).to_bytes(2, "little"))
hb = net.send_periodic(0x77F, b"\x05", 0.02)
for cw in (0x06, 0x07, 0x0F):
    node.sdo.download(0x6040, 0, cw.to_bytes(2, "little"))
sw = int.from_bytes(node.sdo.upload(0x6041, 0), "little")
print("enabled 0x%02X" % (sw & 0x6F), flush=True)
time.sleep(0.5)
print("emcy before", len(node.emcy.log), flush=True)
hb.stop()
t0 = time.time()
e = node.emcy.wait(0x8130, timeout=5)
dt = time.time() - t0
print("emcy 0x%04X register 0x%02X" % (e.code, e.register), flush=True)
print("in time", 0.07 <= dt < 0.3, flush=True)
sw = int.from_bytes(node.sdo.upload(0x6041, 0), "little")
print("fault 0x%02X" % (sw & 0x4F), flush=True)
net.disconnect()
"#,
        &[&DEFAULT_GROUP.to_string(), &PORT.to_string()],
    );
    let lines: Vec<String> = (0..5).map(|_| p.line()).collect();
    p.finish();
    stop.store(true, Ordering::Release);
    sim.join().unwrap().unwrap();
    assert_eq!(
        lines,
        [
            "enabled 0x27",
            "emcy before 0",
            "emcy 0x8130 register 0x11",
            "in time True",
            "fault 0x08",
        ]
    );
}

#[test]
fn canopen_reads_our_rpdo_mapping_and_decodes_the_velocity_offset_we_send() {
    // Our master boots our simulated drive (node 5) and streams a command (0.1 rad, 1.5 rad/s
    // on joint 0). The `canopen` SDO client then reads the PDO configuration the master wrote
    // into the drive (0x1400/0x1401 COB-IDs, 0x1600/0x1601 mappings: CiA 301 section 7.4.8)
    // and python decodes the next RPDO frames by that mapping, with the CiA 402 data types
    // (0x6040 UNSIGNED16, 0x607A and 0x60B1 INTEGER32). The shipped drive scaling:
    // 131072 * 9 / (2 pi) counts per joint rad.
    use husky_can_driver::runner::{BusShared, BusWorker};
    use ipc_types::{Header, JointCommand, JointMode, Message, Source};
    const PORT: u16 = 47414;
    let overlay = format!(
        "[[can.bus]]\ninterface = \"py3\"\nbitrate = 1000000\ncycle_hz = 500.0\n\
         transport = \"udp_multicast\"\nudp_port = {PORT}\n\
         [[can.drive]]\nnode_id = 5\nbus = 0\njoint = 0\n"
    );
    let config = husky_config::Config::from_toml_str(&overlay, "test").unwrap();
    let cfg = husky_can_driver::bus_configs(&config).unwrap().remove(0);
    let stop = Arc::new(AtomicBool::new(false));
    let cfg_s = cfg.clone();
    let s2 = Arc::clone(&stop);
    let sim = thread::spawn(move || {
        let mut t =
            UdpMulticastTransport::open("py3s", UdpMulticastConfig::loopback(DEFAULT_GROUP, PORT))
                .unwrap();
        let mut drives = husky_can_driver::runner::sim_drives(&cfg_s);
        run_can_sim(
            &mut t,
            &mut drives,
            &MonotonicClock,
            &s2,
            Duration::from_millis(1),
        )
    });
    let shared = BusShared::new();
    let sh = Arc::clone(&shared);
    let master_t =
        UdpMulticastTransport::open("py3m", UdpMulticastConfig::loopback(DEFAULT_GROUP, PORT))
            .unwrap();
    let mut worker = BusWorker::new(&cfg, master_t).unwrap();
    let master = thread::spawn(move || worker.run(&MonotonicClock, &sh));
    let s3 = Arc::clone(&stop);
    let sh = Arc::clone(&shared);
    let commander = thread::spawn(move || {
        let mut c = JointCommand::zeroed();
        c.header = Header::new(Source::Software, 1, 0, 0);
        c.mode = JointMode::Track as u32;
        c.position[0] = 0.1;
        c.velocity[0] = 1.5;
        while !s3.load(Ordering::Acquire) {
            sh.put_command(&c);
            thread::sleep(Duration::from_millis(2));
        }
    });
    let mut p = Peer::spawn(
        r#"
import sys, time, threading, canopen
group, port = sys.argv[1], int(sys.argv[2])
net = canopen.Network()
net.connect(interface="udp_multicast", channel=group, port=port)
loopback(net.bus._multicast._socket, group)
node = canopen.RemoteNode(5, canopen.ObjectDictionary())
net.add_node(node)
TYPES = {0x6040: (2, False), 0x607A: (4, True), 0x60B1: (4, True)}
seen = {}
got = threading.Event()
def on_rpdo(can_id, data, timestamp):
    seen[can_id] = bytes(data)
    if 0x205 in seen and 0x305 in seen and seen[0x205][:2] == b"\x0f\x00":
        got.set()
net.subscribe(0x205, on_rpdo)
net.subscribe(0x305, on_rpdo)
# The master has booted the drive once it is enabled and tracking.
got.wait(30)
mappings = {}
for comm, mapping in ((0x1400, 0x1600), (0x1401, 0x1601)):
    cob = int.from_bytes(node.sdo.upload(comm, 1), "little")
    ttype = int.from_bytes(node.sdo.upload(comm, 2), "little")
    n = int.from_bytes(node.sdo.upload(mapping, 0), "little")
    entries = [int.from_bytes(node.sdo.upload(mapping, s), "little") for s in range(1, n + 1)]
    print("pdo 0x%X valid %s type %d map %s" % (cob & 0x7FF, cob >> 31 == 0, ttype,
          ",".join("0x%08X" % e for e in entries)), flush=True)
    mappings[cob & 0x7FF] = entries
got.clear()
seen.clear()
got.wait(10)
for cob in sorted(mappings):
    data, at = seen[cob], 0
    for e in mappings[cob]:
        index, bits = e >> 16, e & 0xFF
        size, signed = TYPES[index]
        assert bits == 8 * size
        print("0x%04X = %d" % (index, int.from_bytes(data[at:at + size], "little", signed=signed)), flush=True)
        at += size
net.disconnect()
"#,
        &[&DEFAULT_GROUP.to_string(), &PORT.to_string()],
    );
    let lines: Vec<String> = (0..5).map(|_| p.line()).collect();
    p.finish();
    stop.store(true, Ordering::Release);
    shared.request_stop();
    commander.join().unwrap();
    master.join().unwrap().unwrap();
    sim.join().unwrap().unwrap();
    // 0.1 rad = 18,774.7 -> 18,775 counts; 1.5 rad/s = 281,620.2 -> 281,620 counts/s.
    assert_eq!(
        lines,
        [
            "pdo 0x205 valid True type 1 map 0x60400010,0x607A0020",
            "pdo 0x305 valid True type 1 map 0x60B10020",
            "0x6040 = 15",
            "0x607A = 18775",
            "0x60B1 = 281620",
        ]
    );
}
