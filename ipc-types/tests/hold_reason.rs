//! The hold reasons' names: every defined bit has one, and `describe` lists the bits set.

use ipc_types::hold_reason::{self, ALL, NAMES, describe};

#[test]
fn every_bit_has_one_name_and_describe_lists_the_set_bits() {
    let mut seen = 0u32;
    for (bit, name) in NAMES {
        assert_eq!(bit.count_ones(), 1, "{name}");
        assert_eq!(seen & bit, 0, "{name} twice");
        seen |= bit;
        assert_eq!(describe(bit), name);
    }
    assert_eq!(seen, ALL);
    assert_eq!(describe(0), "none");
    assert_eq!(
        describe(hold_reason::JOINT_STATE_STALE | hold_reason::RECOVERING),
        "JOINT_STATE_STALE|RECOVERING"
    );
    assert_eq!(describe(hold_reason::TILT | 1 << 20), "TILT|0x100000");
}
