//! Frame conventions: the autopilot's NED world / FRD body -> ours (x forward, y left, z up).
//!
//! PX4 and ArduPilot report attitude in aerospace conventions (MAVLink common.xml,
//! ATTITUDE_QUATERNION: "quaternion components, w, x, y, z", the rotation from the body frame FRD,
//! x forward / y right / z down, to the local frame NED, x north / y east / z down). Our frames
//! (docs/model.md section 1, `ipc-types`): world x forward (north at zero yaw),
//! y left, z up; body x forward, y left, z up; quaternions `[w, x, y, z]`, body to world.
//!
//! Both changes of frame are the same matrix `M = diag(1, -1, -1)`: NED -> ours-world and
//! FRD -> ours-body each flip y and z, which is a rotation by pi about x. A vector in our body frame
//! maps to our world frame by
//!
//! ```text
//! v_world = M v_ned = M R_px4 v_frd = M R_px4 M v_body      (M = M^T = M^-1)
//! R_ours  = M R_px4 M
//! ```
//!
//! With `q_m = (0, 1, 0, 0)` the quaternion of `M`, `q_ours = q_m * q_px4 * q_m^-1`: conjugating by a
//! half turn about x keeps `w` and `x` and negates `y` and `z`:
//!
//! ```text
//! q_ours = (w, x, -y, -z)        for q_px4 = (w, x, y, z)
//! ```
//!
//! Body vectors (angular velocity, specific force) map with `M` alone:
//! `(x, y, z)_FRD -> (x, -y, -z)_ours`. Checks: yaw 90 deg in NED (nose east) is yaw -90 deg about our
//! z up (nose to the right, -y); the accelerometer of a level vehicle at rest reads (0, 0, -g) in FRD
//! and (0, 0, +g) in ours.

/// Quaternion `[w, x, y, z]` body FRD -> world NED (PX4) to ours, body FLU -> world x-forward/y-left/z-up.
///
/// ```
/// use husky_mavlink_bridge::frames::quat_frd_ned_to_ours;
/// // Nose east in NED (yaw +90 deg about down) is yaw -90 deg about our z up.
/// let h = std::f64::consts::FRAC_1_SQRT_2;
/// assert_eq!(quat_frd_ned_to_ours([h, 0.0, 0.0, h]), [h, 0.0, 0.0, -h]);
/// ```
pub fn quat_frd_ned_to_ours(q: [f64; 4]) -> [f64; 4] {
    [q[0], q[1], -q[2], -q[3]]
}

/// A body-frame vector (rates, specific force) from FRD to ours (x forward, y left, z up).
pub fn vec_frd_to_ours(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

/// The inverse of [`quat_frd_ned_to_ours`]: our quaternion (body -> world, z up) as the autopilot
/// reports it (body FRD -> world NED). The frame change is a half turn about x, its own inverse,
/// so this is the same map; the simulated Pixhawk ([`crate::sim_pixhawk`]) uses it.
///
/// ```
/// use husky_mavlink_bridge::frames::quat_ours_to_frd_ned;
/// // Yaw +90 deg about our z up (nose left, west at zero yaw) is yaw -90 deg about down in NED.
/// let h = std::f64::consts::FRAC_1_SQRT_2;
/// assert_eq!(quat_ours_to_frd_ned([h, 0.0, 0.0, h]), [h, 0.0, 0.0, -h]);
/// ```
pub fn quat_ours_to_frd_ned(q: [f64; 4]) -> [f64; 4] {
    [q[0], q[1], -q[2], -q[3]]
}

/// The inverse of [`vec_frd_to_ours`]: a body vector of ours (x forward, y left, z up) in FRD.
pub fn vec_ours_to_frd(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

/// `q` scaled to unit norm, or `None` when it is not finite or too far from unit to trust
/// (a float32 quaternion from the autopilot is unit to ~1e-7; `tolerance` bounds | |q| - 1 |).
pub fn normalised(q: [f64; 4], tolerance: f64) -> Option<[f64; 4]> {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !n.is_finite() || (n - 1.0).abs() > tolerance {
        return None;
    }
    Some([q[0] / n, q[1] / n, q[2] / n, q[3] / n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// Rotates `v` by the unit quaternion `q` (`q v q*`), written out independently of the code above.
    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let [w, x, y, z] = q;
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
    }

    /// PX4's quaternion from Euler angles (ZYX: yaw about down, pitch about right, roll about forward).
    fn q_ned_from_euler(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
        let (cr, sr) = ((roll / 2.0).cos(), (roll / 2.0).sin());
        let (cp, sp) = ((pitch / 2.0).cos(), (pitch / 2.0).sin());
        let (cy, sy) = ((yaw / 2.0).cos(), (yaw / 2.0).sin());
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    }

    fn assert_vec(a: [f64; 3], b: [f64; 3]) {
        for i in 0..3 {
            assert_relative_eq!(a[i], b[i], epsilon = 1e-12);
        }
    }

    #[test]
    fn nose_east_in_ned_points_along_our_minus_y() {
        let q = quat_frd_ned_to_ours(q_ned_from_euler(0.0, 0.0, 90f64.to_radians()));
        assert_vec(rotate(q, [1.0, 0.0, 0.0]), [0.0, -1.0, 0.0]);
        assert_vec(rotate(q, [0.0, 0.0, 1.0]), [0.0, 0.0, 1.0]);
    }

    #[test]
    fn nose_up_pitch_lifts_our_body_x_towards_world_z() {
        let q = quat_frd_ned_to_ours(q_ned_from_euler(0.0, 30f64.to_radians(), 0.0));
        let s = 30f64.to_radians().sin();
        assert_vec(
            rotate(q, [1.0, 0.0, 0.0]),
            [30f64.to_radians().cos(), 0.0, s],
        );
    }

    #[test]
    fn right_wing_down_roll_lowers_our_body_minus_y() {
        let q = quat_frd_ned_to_ours(q_ned_from_euler(20f64.to_radians(), 0.0, 0.0));
        // Our body -y is the right wing: it must go down (world z < 0).
        let right = rotate(q, [0.0, -1.0, 0.0]);
        assert_relative_eq!(right[2], -20f64.to_radians().sin(), epsilon = 1e-12);
    }

    #[test]
    fn conversion_agrees_with_the_frame_change_for_any_attitude() {
        // R_ours v = M R_px4 M v for every v: the defining identity, on a grid of attitudes.
        let m = |v: [f64; 3]| [v[0], -v[1], -v[2]];
        for (r, p, y) in [
            (0.3, -0.2, 2.5),
            (-1.0, 0.7, -0.4),
            (2.9, 1.2, 0.1),
            (0.0, -1.5, 3.1),
        ] {
            let q_px4 = q_ned_from_euler(r, p, y);
            let q = quat_frd_ned_to_ours(q_px4);
            for v in [
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
                [0.3, -0.5, 0.8],
            ] {
                assert_vec(rotate(q, v), m(rotate(q_px4, m(v))));
            }
        }
    }

    #[test]
    fn level_accelerometer_reads_plus_g_in_our_body_z() {
        assert_eq!(vec_frd_to_ours([0.0, 0.0, -9.81]), [0.0, 0.0, 9.81]);
        assert_eq!(vec_frd_to_ours([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3]);
    }

    #[test]
    fn ours_to_autopilot_inverts_autopilot_to_ours() {
        let m = |v: [f64; 3]| [v[0], -v[1], -v[2]];
        for (r, p, y) in [(0.3, -0.2, 2.5), (-1.0, 0.7, -0.4), (2.9, 1.2, 0.1)] {
            let q_px4 = q_ned_from_euler(r, p, y);
            let q = quat_frd_ned_to_ours(q_px4);
            assert_eq!(quat_ours_to_frd_ned(q), q_px4);
            // The defining identity the other way: R_px4 v = M R_ours M v.
            for v in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, -0.5, 0.8]] {
                assert_vec(rotate(quat_ours_to_frd_ned(q), v), m(rotate(q, m(v))));
            }
        }
        // A level robot at rest: +g along our body z up reads -g along FRD z (down).
        assert_eq!(vec_ours_to_frd([0.0, 0.0, 9.81]), [0.0, 0.0, -9.81]);
        assert_eq!(
            vec_frd_to_ours(vec_ours_to_frd([0.1, 0.2, 0.3])),
            [0.1, 0.2, 0.3]
        );
    }

    #[test]
    fn normalisation_rejects_garbage() {
        assert_eq!(normalised([0.0; 4], 0.01), None);
        assert_eq!(normalised([f64::NAN, 0.0, 0.0, 0.0], 0.01), None);
        assert_eq!(normalised([2.0, 0.0, 0.0, 0.0], 0.01), None);
        let q = normalised([1.000_000_1, 0.0, 0.0, 0.0], 0.01).unwrap();
        assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
    }
}
