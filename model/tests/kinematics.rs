//! Leg kinematics against themselves: round trips and every Jacobian against finite differences.

use approx::assert_abs_diff_eq;
use husky_config::Config;
use husky_model::kinematics::{
    d_to_virtual, leg_offset, motor_to_virtual, motor_to_virtual_jacobian, virtual_jacobian,
    virtual_to_d, virtual_to_motor,
};
use husky_model::{KinematicsError, LEGS, Params};
use nalgebra::{Matrix3, Vector3};
use proptest::prelude::*;

fn params() -> Params {
    Params::from_config(&Config::defaults())
}

/// Central finite differences of `f` at `x`, one column per coordinate.
fn fd_jacobian(f: impl Fn([f64; 3]) -> Vector3<f64>, x: [f64; 3]) -> Matrix3<f64> {
    let h = 1e-6;
    let mut j = Matrix3::zeros();
    for c in 0..3 {
        let (mut a, mut b) = (x, x);
        a[c] += h;
        b[c] -= h;
        j.set_column(c, &((f(a) - f(b)) / (2.0 * h)));
    }
    j
}

/// A grid over the configured joint ranges, ends included.
fn joint_grid(p: &Params, n: usize) -> Vec<[f64; 3]> {
    let at = |r: [f64; 2], i: usize| r[0] + (r[1] - r[0]) * i as f64 / (n - 1) as f64;
    let mut out = Vec::new();
    for a in 0..n {
        for b in 0..n {
            for c in 0..n {
                out.push([
                    at(p.joint_range[0], a),
                    at(p.joint_range[1], b),
                    at(p.joint_range[2], c),
                ]);
            }
        }
    }
    out
}

#[test]
fn motor_virtual_motor_round_trip_is_exact_to_1e12_over_the_joint_range() {
    let p = params();
    let mut worst: f64 = 0.0;
    for q in joint_grid(&p, 21) {
        let back = virtual_to_motor(p.l1, p.l2, motor_to_virtual(p.l1, p.l2, q));
        for k in 0..3 {
            worst = worst.max((back[k] - q[k]).abs());
        }
    }
    assert!(worst < 1e-12, "worst round-trip error {worst:e} rad");
}

#[test]
fn virtual_d_virtual_round_trip() {
    for gamma in [-0.6, -0.2, 0.0, 0.3, 0.6] {
        for phi in [-1.5, -0.4, 0.0, 0.7, 1.5] {
            for l in [0.3, 0.48, 0.58] {
                let (g, f, ll) = d_to_virtual(&virtual_to_d(gamma, phi, l));
                assert_abs_diff_eq!(g, gamma, epsilon = 1e-12);
                assert_abs_diff_eq!(f, phi, epsilon = 1e-12);
                assert_abs_diff_eq!(ll, l, epsilon = 1e-12);
            }
        }
    }
}

#[test]
fn paper_eq3_sign_conventions() {
    // phi > 0 swings the foot backward, gamma > 0 to the left, the leg points down.
    let d = virtual_to_d(0.0, 0.2, 0.5);
    assert!(d.x < 0.0 && d.z < 0.0);
    let d = virtual_to_d(0.2, 0.0, 0.5);
    assert!(d.y > 0.0 && d.z < 0.0);
    assert_abs_diff_eq!(
        virtual_to_d(0.0, 0.0, 0.5),
        Vector3::new(0.0, 0.0, -0.5),
        epsilon = 1e-15
    );
}

#[test]
fn foot_is_the_virtual_leg_of_the_motor_angles() {
    let p = params();
    for q in joint_grid(&p, 7) {
        let [g, f, l] = motor_to_virtual(p.l1, p.l2, q);
        for leg in 0..LEGS {
            assert_abs_diff_eq!(
                p.foot_in_body(leg, q),
                p.hip[leg] + virtual_to_d(g, f, l),
                epsilon = 1e-14
            );
        }
    }
}

#[test]
fn two_link_relation_is_the_linkage_in_the_sagittal_plane() {
    // At gamma = 0 the foot is the end of thigh (angle HS) plus shank (angle HS + K).
    let p = params();
    for (hs, k) in [(0.3, 0.9), (-0.5, 1.4), (1.0, 0.2)] {
        let d = leg_offset(p.l1, p.l2, [0.0, hs, k]);
        let x = -(p.l1 * f64::sin(hs) + p.l2 * f64::sin(hs + k));
        let z = -(p.l1 * f64::cos(hs) + p.l2 * f64::cos(hs + k));
        assert_abs_diff_eq!(d, Vector3::new(x, 0.0, z), epsilon = 1e-15);
    }
}

#[test]
fn leg_jacobian_matches_finite_differences() {
    let p = params();
    for q in joint_grid(&p, 6) {
        for leg in 0..LEGS {
            let fd = fd_jacobian(|x| p.foot_in_body(leg, x), q);
            assert_abs_diff_eq!(p.leg_jacobian(leg, q), fd, epsilon = 1e-8);
        }
    }
}

#[test]
fn virtual_and_motor_to_virtual_jacobians_match_finite_differences() {
    let p = params();
    for v in [[0.1, 0.2, 0.45], [-0.5, 1.2, 0.35], [0.0, -0.9, 0.57]] {
        let fd = fd_jacobian(|x| virtual_to_d(x[0], x[1], x[2]), v);
        assert_abs_diff_eq!(virtual_jacobian(v[0], v[1], v[2]), fd, epsilon = 1e-8);
    }
    for q in joint_grid(&p, 6) {
        let fd = fd_jacobian(|x| Vector3::from(motor_to_virtual(p.l1, p.l2, x)), q);
        assert_abs_diff_eq!(motor_to_virtual_jacobian(p.l1, p.l2, q), fd, epsilon = 1e-8);
    }
}

#[test]
fn foot_velocity_is_the_time_derivative_of_the_foot() {
    let p = params();
    let (q, qd) = ([0.2, -0.3, 1.1], [0.7, -1.3, 2.1]);
    let dt = 1e-6;
    let at = |t: f64| p.foot_in_body(1, [q[0] + qd[0] * t, q[1] + qd[1] * t, q[2] + qd[2] * t]);
    let fd = (at(dt) - at(-dt)) / (2.0 * dt);
    assert_abs_diff_eq!(p.foot_velocity_in_body(1, q, qd), fd, epsilon = 1e-8);
}

#[test]
fn ik_puts_the_foot_where_asked() {
    let p = params();
    for leg in 0..LEGS {
        for target in [
            Vector3::new(0.05, -0.02, -0.48),
            Vector3::new(-0.1, 0.04, -0.40),
            Vector3::new(0.0, 0.0, -0.55),
        ] {
            let r = p.hip[leg] + target;
            let q = p.leg_ik(leg, &r).expect("reachable");
            assert_abs_diff_eq!(p.foot_in_body(leg, q), r, epsilon = 1e-12);
            assert!(q[2] > 0.0, "knee bends forward: {q:?}");
        }
    }
}

#[test]
fn ik_out_of_reach_reports_the_length_and_the_clamped_solution() {
    let p = params();
    let dir = Vector3::new(0.1, 0.05, -1.0).normalize();
    let far = p.hip[2] + dir * 0.7;
    match p.leg_ik(2, &far) {
        Err(KinematicsError::LegLength {
            leg,
            length,
            clamped,
            ..
        }) => {
            assert_eq!(leg, 2);
            assert_abs_diff_eq!(length, 0.7, epsilon = 1e-12);
            assert_abs_diff_eq!(
                p.foot_in_body(2, clamped),
                p.hip[2] + dir * p.leg_max,
                epsilon = 1e-12
            );
        }
        other => panic!("expected LegLength, got {other:?}"),
    }
    let near = p.hip[0] + dir * 0.1;
    let (q, clamped) = p.leg_ik_clamped(0, &near).expect("a direction exists");
    assert!(clamped);
    assert_abs_diff_eq!(
        p.foot_in_body(0, q),
        p.hip[0] + dir * p.leg_min,
        epsilon = 1e-12
    );
    assert!(matches!(
        p.leg_ik(0, &p.hip[0]),
        Err(KinematicsError::Degenerate { leg: 0 })
    ));
    assert!(matches!(
        p.leg_ik(0, &Vector3::new(f64::NAN, 0.0, 0.0)),
        Err(KinematicsError::Degenerate { .. })
    ));
}

proptest! {
    #[test]
    fn round_trip_anywhere_in_the_joint_range(
        hf in -0.6f64..0.6, hs in -1.8f64..1.8, k in 0.2f64..2.2,
    ) {
        let p = params();
        let q = [hf, hs, k];
        let back = virtual_to_motor(p.l1, p.l2, motor_to_virtual(p.l1, p.l2, q));
        for i in 0..3 {
            prop_assert!((back[i] - q[i]).abs() < 1e-12, "{q:?} -> {back:?}");
        }
        // IK of the forward kinematics gives the same angles back (inside the length range).
        let r = p.foot_in_body(3, q);
        if let Ok(q2) = p.leg_ik(3, &r) {
            for i in 0..3 {
                prop_assert!((q2[i] - q[i]).abs() < 1e-11, "{q:?} -> {q2:?}");
            }
        }
    }
}

/// The inverse kinematics with its Jacobian: the same motor angles and clamp flag as
/// `leg_ik_clamped` (to the bit), and the Jacobian of `leg_jacobian` at them to 1e-12, over
/// the feet of the joint grid, targets beyond both length limits (clamped), a foot straight
/// out to the side (`d_x = d_z = 0`), and `None` where `leg_ik_clamped` has no answer.
#[test]
fn the_ik_jacobian_is_the_leg_jacobian_at_the_solution() {
    let p = params();
    let mut targets = Vec::new();
    for leg in 0..LEGS {
        for q in joint_grid(&p, 7) {
            let r = p.foot_in_body(leg, q);
            let d = r - p.hip[leg];
            targets.push((leg, r));
            targets.push((leg, p.hip[leg] + d * 0.2)); // shorter than leg_min
            targets.push((leg, p.hip[leg] + d * 3.0)); // longer than leg_max
        }
        targets.push((leg, p.hip[leg] + Vector3::new(0.0, 0.3, 0.0)));
    }
    let mut clamped = 0;
    for (leg, r) in targets {
        let want = p.leg_ik_clamped(leg, &r).expect("a direction exists");
        let (q, was_clamped, j) = p.leg_ik_jacobian(leg, &r).expect("a direction exists");
        assert_eq!(
            q.map(f64::to_bits),
            want.0.map(f64::to_bits),
            "leg {leg} at {r:?}"
        );
        assert_eq!(was_clamped, want.1);
        clamped += usize::from(was_clamped);
        assert_abs_diff_eq!(j, p.leg_jacobian(leg, q), epsilon = 1e-12);
    }
    assert!(clamped > 0, "the clamped targets were clamped");
    for bad in [p.hip[1], Vector3::new(f64::NAN, 0.0, -0.4)] {
        assert!(p.leg_ik_clamped(1, &bad).is_none());
        assert!(p.leg_ik_jacobian(1, &bad).is_none());
    }
}
