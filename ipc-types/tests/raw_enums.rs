//! The raw values and names of every enumeration of the contract, pinned: they are the wire
//! format (shared memory between builds) and what logs, status and recordings show.

use ipc_types::{ControllerMode, Health, JointMode, OperatorMode, SafetyAction, Source};

/// Every variant decodes from its raw value and back, `ALL` is in raw order, and the values
/// next to the table decode to nothing.
macro_rules! check {
    ($ty:ident, $repr:ty, [$(($v:ident, $raw:expr)),+ $(,)?], unknown: [$($u:expr),*]) => {{
        let table = [$(($ty::$v, $raw as $repr)),+];
        assert_eq!($ty::ALL.to_vec(), table.iter().map(|(v, _)| *v).collect::<Vec<_>>());
        for (v, raw) in table {
            assert_eq!(v as $repr, raw, "{v:?}");
            assert_eq!(v.raw(), raw, "{v:?}");
            assert_eq!($ty::from_raw(raw), Some(v), "{v:?}");
        }
        $(assert_eq!($ty::from_raw($u), None, "{}", $u);)*
    }};
}

#[test]
fn every_raw_value_is_what_other_builds_send() {
    check!(Source, u32, [(Sim, 1), (Hardware, 2), (Software, 3)], unknown: [0, 4, u32::MAX]);
    check!(JointMode, u32, [(Track, 1), (Hold, 2), (EStop, 3)], unknown: [0, 4]);
    check!(
        OperatorMode,
        u32,
        [(Keep, 0), (Stand, 1), (Walk, 2), (Stop, 3)],
        unknown: [4, u32::MAX]
    );
    check!(
        SafetyAction,
        u32,
        [(EStop, 1), (Clear, 2), (ResetFaults, 3)],
        unknown: [0, 4]
    );
    check!(
        ControllerMode,
        u32,
        [(Idle, 0), (Standing, 1), (Walking, 2), (Stopping, 3), (Hold, 4), (EStop, 5)],
        unknown: [6, u32::MAX]
    );
    check!(
        Health,
        u32,
        [(Starting, 0), (Ok, 1), (Warning, 2), (Fault, 3), (Stopping, 4)],
        unknown: [5]
    );
}

#[test]
fn every_name_is_what_logs_and_status_show() {
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    assert_eq!(
        Source::ALL.map(Source::name).to_vec(),
        names(&["sim", "hardware", "software"])
    );
    assert_eq!(
        SafetyAction::ALL.map(SafetyAction::name).to_vec(),
        names(&["estop", "clear", "reset-faults"])
    );
    assert_eq!(
        ControllerMode::ALL.map(ControllerMode::name).to_vec(),
        names(&["Idle", "Standing", "Walking", "Stopping", "Hold", "EStop"])
    );
    assert_eq!(
        Health::ALL.map(Health::name).to_vec(),
        names(&["starting", "ok", "warning", "fault", "stopping"])
    );
}

#[test]
fn the_passive_modes_are_idle_hold_and_estop() {
    let passive: Vec<_> = ControllerMode::ALL
        .into_iter()
        .filter(|m| m.is_passive())
        .collect();
    assert_eq!(
        passive,
        [
            ControllerMode::Idle,
            ControllerMode::Hold,
            ControllerMode::EStop
        ]
    );
}
