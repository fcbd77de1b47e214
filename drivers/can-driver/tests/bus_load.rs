//! Configurations the bus cannot carry are refused, naming the numbers (docs/drivers.md arithmetic).

mod common;

use husky_can_driver::master::MasterError;
use husky_can_driver::runner::BusWorker;
use husky_can_driver::transport::inproc::InProcBus;
use husky_can_driver::{BusMaster, bus_configs};

fn twelve_drives_on_one_bus(cycle_hz: f64) -> String {
    let mut s =
        format!("[[can.bus]]\ninterface = \"can0\"\nbitrate = 1000000\ncycle_hz = {cycle_hz:.1}\n");
    for j in 0..12 {
        s += &format!("[[can.drive]]\nnode_id = {}\nbus = 0\njoint = {j}\n", j + 1);
    }
    s
}

fn refusal(overlay: &str) -> String {
    let buses = bus_configs(&common::config(overlay)).unwrap();
    let errors: Vec<String> = buses
        .iter()
        .filter_map(|b| match BusMaster::new(b) {
            Err(e @ MasterError::Load(_)) => Some(e.to_string()),
            Err(e) => panic!("{e}"),
            Ok(_) => None,
        })
        .collect();
    assert!(!errors.is_empty(), "accepted");
    errors[0].clone()
}

#[test]
fn two_khz_on_one_bus_is_refused_with_the_numbers() {
    let e = refusal(&twelve_drives_on_one_bus(2000.0));
    // (55 + 24 * 115) bits * 2000/s + 12 heartbeats * 65 bits * 10/s = 5,637,800 bit/s.
    assert_eq!(
        e,
        "can.bus[0] (can0): 25 frames per cycle (12 drives: SYNC + RPDO1 + TPDO1 each) at 2000 Hz \
         on 1000000 bit/s is 563.8 % worst-case bus load, over the limit of 70 % (can.load_limit_pct); \
         lower can.bus[0].cycle_hz or spread the drives over more buses"
    );
}

#[test]
fn one_khz_on_four_buses_is_over_the_default_limit() {
    let mut o = String::new();
    for i in 0..4 {
        o +=
            &format!("[[can.bus]]\ninterface = \"can{i}\"\nbitrate = 1000000\ncycle_hz = 1000.0\n");
    }
    let e = refusal(&o);
    assert!(e.contains("7 frames per cycle (3 drives"), "{e}");
    assert!(e.contains("at 1000 Hz"), "{e}");
    assert!(
        e.contains("74.7 % worst-case bus load, over the limit of 70 %"),
        "{e}"
    );
    // A higher limit accepts it, without TPDO2 (109 % with it).
    let buses = bus_configs(&common::config(&format!(
        "[can]\nload_limit_pct = 80.0\n{o}"
    )))
    .unwrap();
    let m = BusMaster::new(&buses[0]).unwrap();
    assert!(!m.load().tpdo2);
    assert!((m.load().load_pct - 74.695).abs() < 1e-9);
}

#[test]
fn the_shipped_layout_fits_with_tpdo2_and_the_worker_refuses_like_the_master() {
    let buses = bus_configs(&common::config("")).unwrap();
    for b in &buses {
        let m = BusMaster::new(b).unwrap();
        assert!(m.load().tpdo2);
        assert!(m.load().load_pct < 70.0);
    }
    let over = bus_configs(&common::config(&twelve_drives_on_one_bus(2000.0))).unwrap();
    let bus = InProcBus::new("can0");
    let e = BusWorker::new(&over[0], bus.endpoint()).unwrap_err();
    assert!(e.to_string().contains("563.8 %"), "{e}");
}
