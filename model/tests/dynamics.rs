//! The HROM rigid body and RK4 against closed forms: free fall, torque-free rotation,
//! thruster wrench, contact Jacobian.

use approx::{assert_abs_diff_eq, assert_relative_eq};
use husky_config::Config;
use husky_model::dynamics::{contact_jacobian, contact_wrench, skew, thrust_body, thrust_wrench};
use husky_model::integrate::rk4_step;
use husky_model::{BodyState, Params};
use nalgebra::{UnitQuaternion, Vector3, Vector6};

fn params() -> Params {
    Params::from_config(&Config::defaults())
}

#[test]
fn free_fall_matches_half_g_t_squared_to_1e9_over_one_second() {
    let p = params();
    let mut s = BodyState::at_rest(Vector3::new(0.0, 0.0, 10.0));
    s.v = Vector3::new(0.3, -0.2, 1.0);
    let (v0, p0) = (s.v, s.p);
    let h = 1.0 / 2000.0 / 20.0;
    let n = 40_000;
    for _ in 0..n {
        s = rk4_step(&s, h, |_, x| p.body_rate(x, &Vector6::zeros()));
    }
    let t = n as f64 * h;
    let expected = p0 + v0 * t + p.gravity * (0.5 * t * t);
    assert_abs_diff_eq!(s.p, expected, epsilon = 1e-9);
    assert_abs_diff_eq!(s.v, v0 + p.gravity * t, epsilon = 1e-9);
}

#[test]
fn torque_free_body_conserves_energy_and_world_angular_momentum_over_10s() {
    let mut p = params();
    p.gravity = Vector3::zeros();
    let mut s = BodyState::at_rest(Vector3::zeros());
    // Spin about all three axes, near the unstable intermediate axis (y): a real tumble.
    s.w = Vector3::new(0.4, 3.0, -0.7);
    s.q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
    let (e0, l0) = (p.kinetic_energy(&s), p.angular_momentum_world(&s));
    let h = 1.0 / 2000.0;
    for _ in 0..20_000 {
        s = rk4_step(&s, h, |_, x| p.body_rate(x, &Vector6::zeros()));
    }
    let (e1, l1) = (p.kinetic_energy(&s), p.angular_momentum_world(&s));
    assert_relative_eq!(e1, e0, max_relative = 1e-6);
    assert!((l1 - l0).norm() / l0.norm() < 1e-6, "L {l0} -> {l1}");
    // It did tumble: the body rate changed a lot while the world momentum stayed.
    assert!(
        (s.w - Vector3::new(0.4, 3.0, -0.7)).norm() > 1.0,
        "w = {}",
        s.w
    );
    assert_abs_diff_eq!(s.q.norm(), 1.0, epsilon = 1e-15);
}

#[test]
fn mass_matrix_and_bias_are_the_hrom_terms() {
    let p = params();
    let m = p.mass_matrix();
    assert_eq!(m[(0, 0)], p.mass);
    assert_eq!(m[(4, 4)], p.inertia[(1, 1)]);
    assert_eq!(m[(0, 3)], 0.0);
    let w = Vector3::new(0.5, -1.0, 2.0);
    let h = p.bias(&w);
    assert_abs_diff_eq!(h[2], p.mass * 9.81, epsilon = 1e-12);
    let gyro = w.cross(&(p.inertia * w));
    assert_abs_diff_eq!(Vector3::new(h[3], h[4], h[5]), gyro, epsilon = 1e-15);
    // Standard form: M nu_dot + h = u.
    let u = Vector6::new(1.0, 2.0, 3.0, 0.1, -0.2, 0.3);
    let nd = p.generalized_acceleration(&w, &u);
    assert_abs_diff_eq!(m * nd + h, u, epsilon = 1e-12);
}

#[test]
fn thrust_wrench_is_the_sum_of_body_z_forces_and_their_moments() {
    let p = params();
    let q = UnitQuaternion::from_euler_angles(0.1, 0.2, -0.3);
    let t = [15.0, 12.0, 9.0, 4.0];
    let u = thrust_wrench(&p, &q, &t);
    let f = q * Vector3::new(0.0, 0.0, 40.0);
    assert_abs_diff_eq!(Vector3::new(u[0], u[1], u[2]), f, epsilon = 1e-12);
    let mut m = Vector3::zeros();
    for (pt, tj) in p.thruster.iter().zip(t) {
        m += pt.cross(&Vector3::new(0.0, 0.0, tj));
    }
    assert_abs_diff_eq!(Vector3::new(u[3], u[4], u[5]), m, epsilon = 1e-12);
    // Front pair stronger than the rear pair pitches the nose up (negative moment about y).
    let (_, mb) = thrust_body(&p, &[10.0, 10.0, 5.0, 5.0]);
    assert!(mb.y < 0.0 && mb.x.abs() < 1e-12 && mb.z == 0.0);
}

#[test]
fn contact_jacobian_maps_force_to_wrench_and_velocity_to_foot_velocity() {
    let q = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7);
    let r = Vector3::new(0.175, -0.12, -0.48);
    let j = contact_jacobian(&q, &r);
    let f = Vector3::new(3.0, -2.0, 20.0);
    let w = j.transpose() * f;
    assert_abs_diff_eq!(w, contact_wrench(&q, &r, &f), epsilon = 1e-12);
    assert_abs_diff_eq!(
        Vector3::new(w[3], w[4], w[5]),
        r.cross(&q.inverse_transform_vector(&f)),
        epsilon = 1e-12
    );
    // J nu is the velocity of the body-fixed point: v + R (w x r).
    let s = BodyState {
        p: Vector3::new(0.1, 0.2, 0.5),
        v: Vector3::new(0.3, -0.1, 0.05),
        q,
        w: Vector3::new(0.4, -0.8, 1.2),
    };
    assert_abs_diff_eq!(
        j * s.nu(),
        s.point_velocity(&r, &Vector3::zeros()),
        epsilon = 1e-12
    );
    assert_abs_diff_eq!(skew(&r) * f, r.cross(&f), epsilon = 1e-15);
}

#[test]
fn foot_velocity_is_the_derivative_of_the_foot_position() {
    // p_F = p + R r(t) with R_dot = R [w]x: finite differences over one RK4 step.
    let p = params();
    let s0 = BodyState {
        p: Vector3::new(0.0, 0.0, 0.5),
        v: Vector3::new(0.2, 0.1, -0.3),
        q: UnitQuaternion::from_euler_angles(0.1, 0.05, 0.3),
        w: Vector3::new(0.5, -0.4, 0.9),
    };
    let mut free = p.clone();
    free.gravity = Vector3::zeros();
    let r = |t: f64| Vector3::new(0.17 + 0.2 * t, -0.12, -0.48 + 0.1 * t);
    let rd = Vector3::new(0.2, 0.0, 0.1);
    let dt = 1e-5;
    let step = |h: f64| rk4_step(&s0, h, |_, x| free.body_rate(x, &Vector6::zeros()));
    let (a, b) = (step(dt), step(-dt));
    let fd = (a.point_to_world(&r(dt)) - b.point_to_world(&r(-dt))) / (2.0 * dt);
    assert_abs_diff_eq!(s0.point_velocity(&r(0.0), &rd), fd, epsilon = 1e-8);
}
