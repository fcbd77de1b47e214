//! Exact bytes against the standards. Each golden frame names its source: CiA 301 v4.2
//! (application layer and communication profile) or CiA 402 (drive profile, IEC 61800-7-201).

mod common;

use common::{Rig, controlword_sequence};
use husky_can_driver::cia301::{AbortCode, NmtCommand, Sdo, nmt_frame, sync_frame};
use husky_can_driver::sim::SimDriveParams;
use husky_can_driver::{CanFrame, CobId, NodeId, ObjectIndex, bus_configs};

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

fn bytes(f: &CanFrame) -> (u16, Vec<u8>) {
    (f.id().raw(), f.data().to_vec())
}

#[test]
fn nmt_node_control_frames() {
    // CiA 301 section 7.2.8.3.1: COB-ID 0x000, byte 0 command specifier, byte 1 node id (0 = all).
    assert_eq!(
        bytes(&nmt_frame(NmtCommand::Start, Some(node(5)))),
        (0x000, vec![0x01, 0x05])
    );
    assert_eq!(
        bytes(&nmt_frame(NmtCommand::Stop, Some(node(5)))),
        (0x000, vec![0x02, 0x05])
    );
    assert_eq!(
        bytes(&nmt_frame(NmtCommand::EnterPreOperational, None)),
        (0x000, vec![0x80, 0x00])
    );
    assert_eq!(
        bytes(&nmt_frame(NmtCommand::ResetNode, Some(node(127)))),
        (0x000, vec![0x81, 0x7F])
    );
    assert_eq!(
        bytes(&nmt_frame(NmtCommand::ResetCommunication, Some(node(1)))),
        (0x000, vec![0x82, 0x01])
    );
}

#[test]
fn sync_frame_is_cob_0x080_without_data() {
    // CiA 301 section 7.2.5.3.1: SYNC, COB-ID 0x080, no counter: DLC 0.
    assert_eq!(bytes(&sync_frame()), (0x080, vec![]));
}

#[test]
fn sdo_expedited_download_upload_and_abort() {
    // CiA 301 section 7.2.4.3.3 (initiate download): ccs = 1, n = 4 - size, e = 1, s = 1.
    let req = CobId::new(0x605).unwrap();
    let resp = CobId::new(0x585).unwrap();
    let dl = |o: ObjectIndex, v: u32, len: u8| {
        bytes(
            &Sdo::DownloadRequest {
                object: o,
                data: v.to_le_bytes(),
                len,
            }
            .encode(req),
        )
    };
    assert_eq!(
        dl(ObjectIndex::new(0x1400, 1), 0x8000_0205, 4),
        (0x605, vec![0x23, 0x00, 0x14, 0x01, 0x05, 0x02, 0x00, 0x80])
    );
    assert_eq!(
        dl(ObjectIndex::new(0x60C2, 1), 0x02, 1),
        (0x605, vec![0x2F, 0xC2, 0x60, 0x01, 0x02, 0x00, 0x00, 0x00])
    );
    assert_eq!(
        dl(ObjectIndex::new(0x1017, 0), 100, 2),
        (0x605, vec![0x2B, 0x17, 0x10, 0x00, 0x64, 0x00, 0x00, 0x00])
    );
    assert_eq!(
        dl(ObjectIndex::new(0x1234, 5), 0x00AB_CDEF, 3),
        (0x605, vec![0x27, 0x34, 0x12, 0x05, 0xEF, 0xCD, 0xAB, 0x00])
    );
    // Download response: scs = 3 -> 0x60, index and sub-index echoed, reserved bytes 0.
    assert_eq!(
        Sdo::decode_response(&[0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0]),
        Some(Sdo::DownloadResponse {
            object: ObjectIndex::new(0x1017, 0)
        })
    );
    // CiA 301 section 7.2.4.3.5 (initiate upload): request ccs = 2 -> 0x40.
    let up = Sdo::UploadRequest {
        object: ObjectIndex::new(0x6061, 0),
    }
    .encode(req);
    assert_eq!(
        bytes(&up),
        (0x605, vec![0x40, 0x61, 0x60, 0x00, 0x00, 0x00, 0x00, 0x00])
    );
    // Expedited upload response with 1 byte: scs = 2, n = 3, e = 1, s = 1 -> 0x4F.
    let r = Sdo::UploadResponse {
        object: ObjectIndex::new(0x6061, 0),
        data: [8, 0, 0, 0],
        len: 1,
    }
    .encode(resp);
    assert_eq!(
        bytes(&r),
        (0x585, vec![0x4F, 0x61, 0x60, 0x00, 0x08, 0x00, 0x00, 0x00])
    );
    assert_eq!(
        Sdo::decode_response(&[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]),
        Some(Sdo::UploadResponse {
            object: ObjectIndex::new(0x1000, 0),
            data: [0x92, 0x01, 0x02, 0x00],
            len: 4
        })
    );
    // CiA 301 section 7.2.4.3.17 (abort): cs = 4 -> 0x80, u32 abort code LE (Table 22).
    let a = Sdo::Abort {
        object: ObjectIndex::new(0x2000, 0),
        code: AbortCode(0x0602_0000),
    }
    .encode(resp);
    assert_eq!(
        bytes(&a),
        (0x585, vec![0x80, 0x00, 0x20, 0x00, 0x00, 0x00, 0x02, 0x06])
    );
}

/// The SDO requests the master sent to node 1 during boot, as (index, sub, data bytes 0..8).
fn sdo_requests(rig: &Rig) -> Vec<[u8; 8]> {
    rig.frames(0, 0x601, 0)
        .iter()
        .map(|f| f.data().try_into().unwrap())
        .collect()
}

#[test]
fn pdo_mapping_writes_follow_the_bit_31_sequence_byte_for_byte() {
    let mut rig = Rig::new("");
    rig.boot();
    let sent = sdo_requests(&rig);
    // CiA 301 section 7.4.8 (PDO mapping procedure, steps 1-5) with the record layout of
    // Tables 71-74: comm sub 1 COB-ID (bit 31 = invalid), sub 2 transmission type (1 = every
    // SYNC); mapping sub 0 count, subs 1.. = index << 16 | sub << 8 | bits. Node 1.
    let rpdo1: [[u8; 8]; 7] = [
        [0x23, 0x00, 0x14, 0x01, 0x01, 0x02, 0x00, 0x80], // 0x1400:01 = 0x80000201 (invalid)
        [0x2F, 0x00, 0x14, 0x02, 0x01, 0x00, 0x00, 0x00], // 0x1400:02 = 1 (synchronous)
        [0x2F, 0x00, 0x16, 0x00, 0x00, 0x00, 0x00, 0x00], // 0x1600:00 = 0
        [0x23, 0x00, 0x16, 0x01, 0x10, 0x00, 0x40, 0x60], // 0x1600:01 = 0x60400010 controlword
        [0x23, 0x00, 0x16, 0x02, 0x20, 0x00, 0x7A, 0x60], // 0x1600:02 = 0x607A0020 target position
        [0x2F, 0x00, 0x16, 0x00, 0x02, 0x00, 0x00, 0x00], // 0x1600:00 = 2
        [0x23, 0x00, 0x14, 0x01, 0x01, 0x02, 0x00, 0x00], // 0x1400:01 = 0x201 (valid)
    ];
    let tpdo1: [[u8; 8]; 7] = [
        [0x23, 0x00, 0x18, 0x01, 0x81, 0x01, 0x00, 0x80], // 0x1800:01 = 0x80000181
        [0x2F, 0x00, 0x18, 0x02, 0x01, 0x00, 0x00, 0x00], // 0x1800:02 = 1
        [0x2F, 0x00, 0x1A, 0x00, 0x00, 0x00, 0x00, 0x00], // 0x1A00:00 = 0
        [0x23, 0x00, 0x1A, 0x01, 0x10, 0x00, 0x41, 0x60], // 0x1A00:01 = 0x60410010 statusword
        [0x23, 0x00, 0x1A, 0x02, 0x20, 0x00, 0x64, 0x60], // 0x1A00:02 = 0x60640020 position actual
        [0x2F, 0x00, 0x1A, 0x00, 0x02, 0x00, 0x00, 0x00], // 0x1A00:00 = 2
        [0x23, 0x00, 0x18, 0x01, 0x81, 0x01, 0x00, 0x00], // 0x1800:01 = 0x181
    ];
    // RPDO2: the velocity offset 0x60B1 (CiA 402 section 9.3, INTEGER32), COB-ID 0x300 + node.
    let rpdo2: [[u8; 8]; 6] = [
        [0x23, 0x01, 0x14, 0x01, 0x01, 0x03, 0x00, 0x80], // 0x1401:01 = 0x80000301 (invalid)
        [0x2F, 0x01, 0x14, 0x02, 0x01, 0x00, 0x00, 0x00], // 0x1401:02 = 1 (synchronous)
        [0x2F, 0x01, 0x16, 0x00, 0x00, 0x00, 0x00, 0x00], // 0x1601:00 = 0
        [0x23, 0x01, 0x16, 0x01, 0x20, 0x00, 0xB1, 0x60], // 0x1601:01 = 0x60B10020 velocity offset
        [0x2F, 0x01, 0x16, 0x00, 0x01, 0x00, 0x00, 0x00], // 0x1601:00 = 1
        [0x23, 0x01, 0x14, 0x01, 0x01, 0x03, 0x00, 0x00], // 0x1401:01 = 0x301 (valid)
    ];
    for golden in [&rpdo1[..], &rpdo2[..], &tpdo1[..]] {
        let start = sent
            .iter()
            .position(|f| *f == golden[0])
            .expect("sequence start");
        assert_eq!(&sent[start..start + golden.len()], golden);
    }
    // CiA 402 section 6.3 (0x6060 = 8, CSP) and 9.3.2 (0x60C2 = 2 * 10^-3 s); CiA 301 7.4.8.11
    // (0x1017 = 100 ms).
    for f in [
        [0x2F, 0x60, 0x60, 0x00, 0x08, 0x00, 0x00, 0x00],
        [0x40, 0x61, 0x60, 0x00, 0x00, 0x00, 0x00, 0x00],
        [0x2F, 0xC2, 0x60, 0x01, 0x02, 0x00, 0x00, 0x00],
        [0x2F, 0xC2, 0x60, 0x02, 0xFD, 0x00, 0x00, 0x00],
        [0x2B, 0x17, 0x10, 0x00, 0x64, 0x00, 0x00, 0x00],
    ] {
        assert!(sent.contains(&f), "{f:02X?} not sent");
    }
    // NMT: reset communication first, start after the configuration (CiA 301 7.2.8.3.1).
    let nmt: Vec<_> = rig
        .frames(0, 0x000, 0)
        .iter()
        .filter(|f| f.data()[1] == 1)
        .map(|f| f.data().to_vec())
        .collect();
    assert_eq!(nmt, [vec![0x82, 0x01], vec![0x01, 0x01]]);
}

#[test]
fn controlword_walk_to_operation_enabled() {
    // CiA 402 section 6.2.1, Table 28 and Figure 13: from Switch On Disabled, shutdown 0x06
    // (transition 2), switch on 0x07 (3), enable operation 0x0F (4). RPDO1 = controlword u16 LE
    // then target position i32 LE, the target being the actual position (no jump on enable).
    let buses = bus_configs(&common::config("")).unwrap();
    let mut rig = Rig::with_sims(&buses, |_, _| SimDriveParams {
        initial_position_counts: 0x0012_3456,
        ..Default::default()
    });
    rig.boot();
    let rpdo = rig.frames(0, 0x201, 0);
    assert_eq!(controlword_sequence(&rpdo), [0x0006, 0x0007, 0x000F]);
    for cw in [0x06u8, 0x07, 0x0F] {
        let f = rpdo.iter().find(|f| f.data()[0] == cw).unwrap();
        assert_eq!(f.data(), &[cw, 0x00, 0x56, 0x34, 0x12, 0x00]);
    }
}

#[test]
fn rpdo2_carries_the_commanded_velocity_as_the_velocity_offset() {
    // 0x60B1 INTEGER32 little-endian in velocity units (counts/s): the shipped drives count
    // 131072 per motor revolution through a 9:1 gear, 131072 * 9 / (2 pi) = 187,745.33 counts
    // per joint rad, so 1.5 rad/s is 281,620.2 -> 281,620 counts/s = 0x00044C14, and -0.25 rad/s
    // is -46,936.7 -> -46,937.
    let mut rig = Rig::new("");
    rig.boot();
    // Until a command: 0 with every RPDO1.
    let before = rig.frames(0, 0x301, 0);
    assert!(!before.is_empty());
    assert!(
        before.iter().all(|f| f.data() == [0, 0, 0, 0]),
        "{before:?}"
    );
    let mut cmd = common::track([0.1; ipc_types::JOINTS]);
    cmd.velocity[0] = 1.5;
    cmd.velocity[1] = -0.25;
    rig.streaming = Some(cmd);
    let t0 = rig.now_ns;
    rig.run_ms(10.0);
    let f = *rig.frames(0, 0x301, t0).last().unwrap();
    assert_eq!(f.data(), 281_620i32.to_le_bytes());
    assert_eq!(f.data(), [0x14, 0x4C, 0x04, 0x00]);
    let f = *rig.frames(1, 0x302, t0).last().unwrap();
    assert_eq!(f.data(), (-46_937i32).to_le_bytes());
    // The simulated drive took it.
    assert_eq!(rig.sim(0).velocity_offset_counts_s(), 281_620);
    // A Hold: the offset is 0 again.
    let mut hold = cmd;
    hold.mode = ipc_types::JointMode::Hold as u32;
    rig.streaming = Some(hold);
    let t1 = rig.now_ns;
    rig.run_ms(10.0);
    assert_eq!(
        rig.frames(0, 0x301, t1).last().unwrap().data(),
        [0, 0, 0, 0]
    );
    // Position only (`can.velocity_offset = false`): no RPDO2, and RPDO2 configured invalid.
    let mut rig = Rig::new("[can]\nvelocity_offset = false\n");
    rig.boot();
    rig.streaming = Some(cmd);
    rig.run_ms(10.0);
    assert!(rig.frames(0, 0x301, 0).is_empty());
    let sent = sdo_requests(&rig);
    assert!(sent.contains(&[0x23, 0x01, 0x14, 0x01, 0x01, 0x03, 0x00, 0x80]));
    assert!(!sent.iter().any(|f| f[1] == 0x01 && f[2] == 0x16));
}

#[test]
fn controlword_fault_reset_edge_then_walk() {
    // CiA 402 Table 28: fault reset acts on the 0 -> 1 edge of bit 7 (0x00 then 0x80),
    // transition 15 to Switch On Disabled, then 2, 3, 4.
    let mut rig = Rig::new("");
    rig.boot();
    let t0 = rig.now_ns;
    rig.sim(0).inject_fault(0x2310);
    rig.run_ms(10.0);
    // On request only (the operator's SafetyAction::ResetFaults).
    rig.masters[0].request_fault_reset();
    assert!(rig.run_until(1000.0, |r| r.now_ns > t0 + 10_000_000 && r.all_enabled()));
    let rpdo = rig.frames(0, 0x201, t0);
    assert_eq!(
        controlword_sequence(&rpdo),
        [0x000F, 0x0000, 0x0080, 0x0006, 0x0007, 0x000F]
    );
}

#[test]
fn emcy_and_heartbeat_frames_of_the_simulated_drive() {
    // CiA 301 section 7.2.7.3.1: EMCY 0x080 + node, code LE, error register, 5 vendor bytes;
    // section 7.2.8.3.2: heartbeat 0x700 + node, state 0x05 Operational; boot-up 0x00.
    let mut rig = Rig::new("");
    rig.boot();
    let t0 = rig.now_ns;
    rig.sim(1).inject_emcy(0x2310, 0x02, [1, 2, 3, 4, 5]);
    rig.run_ms(250.0);
    let emcy = rig.frames(1, 0x082, t0);
    assert_eq!(
        emcy.iter().map(|f| f.data().to_vec()).collect::<Vec<_>>(),
        [vec![0x10, 0x23, 0x02, 1, 2, 3, 4, 5]]
    );
    let hb = rig.frames(1, 0x702, 0);
    assert_eq!(hb.first().map(|f| f.data().to_vec()), Some(vec![0x00]));
    assert_eq!(hb.last().map(|f| f.data().to_vec()), Some(vec![0x05]));
}
