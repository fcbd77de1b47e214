//! The compact recording (`husky record --encoding compact`, the service's): protobuf with every
//! `double` stored as a `float`, rounded to what the robot can measure, so that a day of
//! recording fits on the Jetson (docs/recording.md "Compact").
//!
//! A number is rounded twice, both to nearest:
//! 1. to its field's resolution, a power of two in the field's SI unit ([`resolution`]: about
//!    an encoder count for a joint angle, 1 mm/s for a velocity, 8 mN for a force), which
//!    also makes a value that is noise around zero exactly zero (left out of the message);
//! 2. to [`SIGNIFICANT_BITS`] significant bits, the leading one included (a relative error of
//!    at most 2^-12 = 2.4e-4), which bounds what a large value costs.
//!
//! Non-finite values (`erg_margin` is `+inf` while standing) are kept as they are. The schema
//! says `float` (package [`super::proto::COMPACT_PACKAGE`]), so every protobuf reader decodes it
//! without knowing any of this.

use super::proto::P;

/// Significant bits of a compact number, its leading one included.
pub const SIGNIFICANT_BITS: u32 = 12;

/// The absolute resolution of a field named `field`, in its SI unit; `None`: only the
/// relative rounding (a field not in the table, whose scale the recorder does not know:
/// covariances, margins, the telemetry).
pub fn resolution(field: &str) -> Option<f64> {
    let log2 = match field {
        // rad (joints), m (body), quaternion components: 6.1e-5 (a 17-bit encoder's count is
        // 4.8e-5 rad).
        "position" | "orientation" | "foot_position" => -14,
        // rad/s, m/s: 9.8e-4.
        "velocity" | "angular_velocity" | "foot_velocity" | "slip_speed" => -10,
        // N m, N, m/s^2: 7.8e-3 (an ELMO's torque reading is 1/1000 of its rated torque, a few
        // mN m; a fan's PWM step is tens of mN; an IMU's noise is above 0.01 m/s^2).
        "torque" | "torque_ff" | "thrust_n" | "specific_force" | "foot_force" => -7,
        _ => return None,
    };
    Some(2f64.powi(log2))
}

/// `x` rounded as the compact encoding stores it (see the module docs).
pub fn round(x: f64, resolution: Option<f64>) -> f32 {
    if !x.is_finite() {
        return x as f32;
    }
    let x = match resolution {
        Some(r) => (x / r).round() * r,
        None => x,
    };
    let drop = 24 - SIGNIFICANT_BITS;
    let bits = (x as f32).to_bits();
    let half = 1u32 << (drop - 1);
    // Round to nearest on the magnitude's bits (sign bit untouched; a carry moves into the
    // exponent, which is the next binade: still to nearest).
    let sign = bits & 0x8000_0000;
    let mag = ((bits & 0x7fff_ffff) + half) & !((1u32 << drop) - 1);
    f32::from_bits(sign | mag.min(0x7f80_0000))
}

/// The compact form of the protobuf value `p` of a field named `field` (a message's own
/// fields are named by it; a row of an array of arrays takes its parent's name).
pub fn compact(p: &P, field: &str) -> P {
    match p {
        P::F64(x) => P::F32(round(*x, resolution(field))),
        P::Seq(items) => P::Seq(items.iter().map(|x| compact(x, field)).collect()),
        P::Msg(name, fields) => P::Msg(
            name,
            fields.iter().map(|(f, v)| (*f, compact(v, f))).collect(),
        ),
        other => other.clone(),
    }
}

/// The compact form of a whole message `p`.
pub fn message(p: &P) -> P {
    compact(p, "")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_number_is_within_its_resolution_and_its_relative_bound() {
        let rel = 2f64.powi(-(SIGNIFICANT_BITS as i32));
        for field in ["position", "velocity", "torque", "erg_margin"] {
            let r = resolution(field);
            for i in -2000..2000 {
                let x = f64::from(i) * 0.0137 + 1e-7 * f64::from(i % 7);
                let y = f64::from(round(x, r));
                let bound = r.unwrap_or(0.0) / 2.0 + x.abs() * rel * 1.0001 + 1e-12;
                assert!((y - x).abs() <= bound, "{field} {x} -> {y} (bound {bound})");
            }
        }
    }

    #[test]
    fn noise_around_zero_is_zero_and_non_finite_values_stay() {
        assert_eq!(round(1e-9, resolution("velocity")).to_bits(), 0);
        assert_eq!(round(f64::INFINITY, None), f32::INFINITY);
        assert!(round(f64::NAN, None).is_nan());
        assert_eq!(round(-2.5, resolution("torque")), -2.5);
        // 12 significant bits: 1 + 2^-11 is kept, 1 + 2^-13 is not.
        assert_eq!(round(1.0 + 2f64.powi(-11), None), 1.0 + 2f32.powi(-11));
        assert_eq!(round(1.0 + 2f64.powi(-13), None), 1.0);
        // The carry into the next binade.
        assert_eq!(round(2.0 - 2f64.powi(-20), None), 2.0);
    }

    #[test]
    fn compact_schemas_have_no_double_and_a_message_decodes_back() {
        use super::super::{Kind, channels, proto};
        use ipc_types::Message as _;
        use prost::Message as _;
        use prost_types::field_descriptor_proto::Type;
        for spec in channels().iter().filter(|s| s.kind != Kind::LogRecord) {
            let set = prost_types::FileDescriptorSet::decode(&*spec.kind.compact_schema())
                .expect("descriptor set");
            for f in &set.file {
                assert_eq!(f.package(), proto::COMPACT_PACKAGE, "{}", spec.topic);
                for m in &f.message_type {
                    for fl in &m.field {
                        assert_ne!(fl.r#type(), Type::Double, "{} {}", spec.topic, fl.name());
                    }
                }
            }
            assert!(spec.kind.compact_name().starts_with(proto::COMPACT_PACKAGE));
        }
        let mut t = ipc_types::SimTruth::zeroed();
        t.position = [1.234_567, -0.000_01, 3.0];
        t.foot_force[2] = [0.3, -12.345_6, 97.1];
        t.energy = 1_234.567_8;
        let mut buf = Vec::new();
        super::super::AnyMsg::from(t)
            .write_compact(&mut buf)
            .expect("encode");
        let back: ipc_types::SimTruth =
            proto::decode(&Kind::SimTruth.compact_shape(), &buf).expect("decode");
        for (got, want, field) in [
            (back.position[0], t.position[0], "position"),
            (back.position[1], t.position[1], "position"),
            (back.foot_force[2][1], t.foot_force[2][1], "foot_force"),
            (back.energy, t.energy, "energy"),
        ] {
            assert_eq!(got, f64::from(round(want, resolution(field))), "{field}");
            let bound = resolution(field).unwrap_or(0.0) / 2.0 + want.abs() * 2f64.powi(-12);
            assert!((got - want).abs() <= bound, "{field}: {got} for {want}");
        }
        assert_eq!(back.position[1], 0.0, "below the resolution");
    }

    #[test]
    fn a_message_keeps_its_shape_with_floats() {
        let p = P::Msg(
            "JointState",
            vec![
                ("seq", P::U64(7)),
                ("position", P::Seq(vec![P::F64(0.1), P::F64(-0.2)])),
                ("foot_force", P::Seq(vec![P::Seq(vec![P::F64(10.001)])])),
            ],
        );
        let P::Msg(_, f) = message(&p) else { panic!() };
        assert_eq!(f[0].1, P::U64(7));
        let P::Seq(pos) = &f[1].1 else { panic!() };
        let q = 2f32.powi(-14);
        assert_eq!(pos[0], P::F32((0.1f32 / q).round() * q));
        let P::Seq(rows) = &f[2].1 else { panic!() };
        assert_eq!(rows[0], P::Seq(vec![P::F32(10.0)]));
    }
}
