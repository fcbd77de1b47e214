//! The estimator's unit tests (closed-form cases, the batch update, compliant ground).

use super::*;
use approx::assert_relative_eq;

fn prm() -> EstimatorParams {
    EstimatorParams::from_config(&husky_config::Config::defaults())
}

fn stance_feet() -> [Vector3<f64>; LEGS] {
    [
        Vector3::new(0.175, -0.12, -0.48),
        Vector3::new(0.175, 0.12, -0.48),
        Vector3::new(-0.175, -0.12, -0.48),
        Vector3::new(-0.175, 0.12, -0.48),
    ]
}

fn input<'a>(
    q: &'a UnitQuaternion<f64>,
    w: &'a Vector3<f64>,
    f: &'a Vector3<f64>,
    r: &'a [Vector3<f64>; LEGS],
    rd: &'a [Vector3<f64>; LEGS],
    contact: u32,
) -> ImuLegs<'a> {
    ImuLegs {
        q,
        w,
        specific_force: f,
        r,
        r_dot: rd,
        contact,
        normal_force: None,
    }
}

#[test]
fn standing_still_initialises_on_the_ground_and_stays() {
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::identity();
    let (w, f) = (Vector3::zeros(), Vector3::new(0.0, 0.0, 9.81));
    let r = stance_feet();
    let rd = [Vector3::zeros(); LEGS];
    for _ in 0..4000 {
        e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
    }
    assert_relative_eq!(e.position(), Vector3::new(0.0, 0.0, 0.48), epsilon = 1e-12);
    assert_relative_eq!(e.velocity(), Vector3::zeros(), epsilon = 1e-12);
    let d = e.covariance_diag();
    // The height is observable through the kinematics; the velocity converges well below its
    // initial 0.05 m/s (the vertical one within 0.02 m/s whatever its kinematic noise).
    eprintln!(
        "standing: velocity std x {:.2e}, z {:.2e} m/s",
        d[3].sqrt(),
        d[5].sqrt()
    );
    assert!(d[3].sqrt() < 0.01, "{d:?}");
    assert!(d[5].sqrt() < 0.02, "{d:?}");
    assert!(d[2].sqrt() < 0.02, "{d:?}");
}

#[test]
fn an_accelerometer_bias_while_standing_leaves_a_small_velocity_offset() {
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::identity();
    let w = Vector3::zeros();
    let f = Vector3::new(0.05, 0.0, 9.81);
    let r = stance_feet();
    let rd = [Vector3::zeros(); LEGS];
    for _ in 0..20_000 {
        e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
    }
    // Steady state: the corrections cancel the bias; the offset is bias / bandwidth.
    assert!(e.velocity().x.abs() < 5e-3, "{}", e.velocity());
    let v0 = e.velocity();
    e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
    assert!((e.velocity() - v0).norm() < 1e-7, "steady");
}

#[test]
fn a_gyroscope_bias_while_standing_is_estimated_and_does_not_drift_the_body() {
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::identity();
    let b = Vector3::new(1e-3, -1e-3, 1e-3);
    let f = Vector3::new(0.0, 0.0, 9.81);
    let r = stance_feet();
    let rd = [Vector3::zeros(); LEGS];
    for _ in 0..20_000 {
        e.update(&input(&q, &b, &f, &r, &rd, 0b1111));
    }
    // The yaw component shows in the feet's different velocities and converges; the roll
    // and pitch ones share the lever of every foot (r_z) with the body velocity and the
    // feet's random walk, and converge more slowly.
    let eb = e.gyro_bias();
    assert!((eb.z - b.z).abs() < 1e-4, "{eb}");
    assert!(eb.x > 0.3 * b.x && eb.y < 0.3 * b.y, "{eb}");
    // Without the bias state the velocity would settle on |b_xy| r_z = 0.68 mm/s.
    assert!(e.velocity().norm() < 4e-4, "{}", e.velocity());
}

#[test]
fn constant_velocity_walk_over_fixed_feet_is_tracked() {
    // The body moves at v over feet fixed in the world: the feet in the body frame move back
    // at -v, the IMU reads 1 g. Feet fixed at the initial stance; the state follows exactly.
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3);
    let w = Vector3::zeros();
    let f = Vector3::new(0.0, 0.0, 9.81);
    let v = Vector3::new(0.2, -0.05, 0.0);
    let feet_w: [Vector3<f64>; LEGS] =
        core::array::from_fn(|i| q * stance_feet()[i] + Vector3::new(0.0, 0.0, 0.48));
    let ts = prm().ts;
    let mut p = Vector3::new(0.0, 0.0, 0.48);
    let rd: [Vector3<f64>; LEGS] = core::array::from_fn(|_| q.inverse() * -v);
    for k in 0..2000 {
        let r: [Vector3<f64>; LEGS] = core::array::from_fn(|i| q.inverse() * (feet_w[i] - p));
        e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
        if k > 400 {
            assert!((e.velocity() - v).norm() < 2e-3, "{k}: {}", e.velocity());
        }
        p += v * ts;
    }
    // Position relative to the feet is observable: it follows the true track.
    let p_est = e.position();
    assert!((p_est - (p - v * ts)).norm() < 2e-3, "{p_est} vs {p}");
}

#[test]
fn one_step_matches_the_batch_kalman_update() {
    // The sequential 3-vector updates equal the textbook batch update with H stacked.
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::from_euler_angles(0.05, -0.03, 0.2);
    let w = Vector3::new(0.1, -0.2, 0.05);
    let f = Vector3::new(0.3, -0.1, 9.7);
    let r = stance_feet();
    let rd: [Vector3<f64>; LEGS] =
        core::array::from_fn(|i| Vector3::new(0.01 * i as f64, -0.02, 0.005));
    for _ in 0..50 {
        e.update(&input(&q, &w, &f, &r, &rd, 0b1111));
    }
    let mask = 0b1001;
    // Batch reference: predict, then one update with the 12 rows of feet 0 and 3.
    let prm = prm();
    let mut x = e.x;
    let mut pm = e.p;
    let rm = *q.to_rotation_matrix().matrix();
    let a = rm * f + prm.gravity;
    let mut fm = SMatrix::<f64, N, N>::identity();
    for c in 0..3 {
        fm[(P + c, V + c)] = prm.ts;
    }
    let v = x.fixed_rows::<3>(V).into_owned();
    let pp = x.fixed_rows::<3>(P).into_owned() + v * prm.ts + a * (0.5 * prm.ts * prm.ts);
    x.fixed_rows_mut::<3>(P).copy_from(&pp);
    x.fixed_rows_mut::<3>(V).copy_from(&(v + a * prm.ts));
    pm = fm * pm * fm.transpose();
    for c in 0..3 {
        pm[(P + c, P + c)] += prm.position_noise.powi(2) * prm.ts;
        pm[(V + c, V + c)] += prm.accel_noise.powi(2) * prm.ts;
        pm[(B + c, B + c)] += prm.gyro_bias_noise.powi(2) * prm.ts;
        for i in [0, 3] {
            pm[(foot(i) + c, foot(i) + c)] += prm.foot_noise.powi(2) * prm.ts;
        }
    }
    let mut h = SMatrix::<f64, 12, N>::zeros();
    let mut z = SVector::<f64, 12>::zeros();
    let mut rn = SMatrix::<f64, 12, 12>::zeros();
    for (row, i) in [0usize, 3].iter().enumerate() {
        let b = 6 * row;
        let m = rm * skew(&r[*i]);
        for c in 0..3 {
            for d in 0..3 {
                h[(b + 3 + c, B + d)] = m[(c, d)];
            }
        }
        for c in 0..3 {
            h[(b + c, P + c)] = -1.0;
            h[(b + c, foot(*i) + c)] = 1.0;
            h[(b + 3 + c, V + c)] = 1.0;
            rn[(b + c, b + c)] = prm.kin_position_noise.powi(2);
            rn[(b + 3 + c, b + 3 + c)] = if c == 2 {
                prm.kin_vertical_velocity_noise.powi(2)
            } else {
                prm.kin_velocity_noise.powi(2)
            };
        }
        z.fixed_rows_mut::<3>(b).copy_from(&(rm * r[*i]));
        z.fixed_rows_mut::<3>(b + 3)
            .copy_from(&-(rm * (w.cross(&r[*i]) + rd[*i])));
    }
    let s = h * pm * h.transpose() + rn;
    let k = pm * h.transpose() * s.try_inverse().unwrap();
    let x_ref = x + k * (z - h * x);
    let p_ref = (SMatrix::<f64, N, N>::identity() - k * h) * pm;
    e.update(&input(&q, &w, &f, &r, &rd, mask));
    // Feet 1 and 2 are re-placed from the kinematics: compare p, v, b and feet 0, 3.
    for idx in (0..12).chain(18..21) {
        assert_relative_eq!(e.x[idx], x_ref[idx], epsilon = 1e-10);
    }
    for a in (0..12).chain(18..21) {
        for b in (0..12).chain(18..21) {
            assert_relative_eq!(e.p[(a, b)], p_ref[(a, b)], epsilon = 1e-10);
        }
    }
    // The feet in the air (left out of the corrections' N x N work) are placed under the
    // corrected body: at p + R r_i, with p's covariance and its correlations, plus sigma_r^2.
    let var = prm.kin_position_noise.powi(2);
    for i in [1usize, 2] {
        let placed = x_ref.fixed_rows::<3>(P) + rm * r[i];
        for a in 0..3 {
            assert_relative_eq!(e.x[foot(i) + a], placed[a], epsilon = 1e-10);
            for k in (0..12).chain(18..21) {
                assert_relative_eq!(e.p[(k, foot(i) + a)], p_ref[(k, P + a)], epsilon = 1e-10);
                assert_relative_eq!(e.p[(foot(i) + a, k)], p_ref[(k, P + a)], epsilon = 1e-10);
            }
            for j in [1usize, 2] {
                for b in 0..3 {
                    let diag = if i == j && a == b { var } else { 0.0 };
                    assert_relative_eq!(
                        e.p[(foot(i) + a, foot(j) + b)],
                        p_ref[(P + a, P + b)] + diag,
                        epsilon = 1e-10
                    );
                }
            }
        }
    }
}

#[test]
fn with_no_foot_in_contact_the_imu_alone_carries_p_and_v() {
    let mut e = Estimator::new(prm());
    let q = UnitQuaternion::identity();
    let w = Vector3::zeros();
    let r = stance_feet();
    let rd = [Vector3::zeros(); LEGS];
    let g = Vector3::new(0.0, 0.0, 9.81);
    for _ in 0..2000 {
        e.update(&input(&q, &w, &g, &r, &rd, 0b1111));
    }
    let (p0, v0) = (e.position(), e.velocity());
    let pv0 = e.covariance_diag()[3];
    // Free fall for 0.25 s: the specific force is zero.
    let n = 500;
    let zero = Vector3::zeros();
    for _ in 0..n {
        e.update(&input(&q, &w, &zero, &r, &rd, 0));
    }
    let t = n as f64 * prm().ts;
    assert_relative_eq!(e.velocity(), v0 + prm().gravity * t, epsilon = 1e-9);
    assert_relative_eq!(
        e.position(),
        p0 + v0 * t + prm().gravity * (0.5 * t * t),
        epsilon = 1e-9
    );
    // Velocity variance grows by q_a^2 t; the feet follow the body.
    let d = e.covariance_diag();
    assert_relative_eq!(d[3], pv0 + prm().accel_noise.powi(2) * t, epsilon = 1e-9);
    assert_relative_eq!(e.foot(0), e.position() + r[0], epsilon = 1e-12);
}

/// The body is set down on compliant ground: each foot's load ramps from 0 to `F` over
/// 0.2 s (`F (1 - cos(pi t / T)) / 2`) and the feet sink as the ground's spring and damper
/// make them (`d s' + k s = f`, integrated here by RK4 on a fine step, independently of
/// the filter's exact exponential); the legs stay as they are, so the body goes down with
/// the feet and the accelerometer reads its acceleration. With the ground's stiffness and
/// damping the filter's height follows the true one; believing the ground rigid, it reads
/// high by the sink `F / k` (2 mm), so the check can fail.
#[test]
fn on_compliant_ground_the_height_follows_the_sinking_feet() {
    let base = prm();
    let (k, d) = (base.ground_stiffness, base.ground_damping);
    assert!(k > 0.0 && d > 0.0, "the defaults model the ground");
    let (f_max, ramp, ts) = (20.0, 0.2, base.ts);
    let force = |t: f64| {
        if t < ramp {
            0.5 * f_max * (1.0 - (std::f64::consts::PI * t / ramp).cos())
        } else {
            f_max
        }
    };
    let run = |prm: EstimatorParams| {
        let mut e = Estimator::new(prm);
        let q = UnitQuaternion::identity();
        let w = Vector3::zeros();
        let rd = [Vector3::zeros(); LEGS];
        let r = stance_feet();
        // Truth: the sink s and its rate; the body at 0.48 - s.
        let (mut sink, mut t) = (0.0f64, 0.0f64);
        let sub = 20;
        let h = ts / sub as f64;
        let rate = |t: f64, s: f64| (force(t) - k * s) / d;
        let (mut worst_p, mut worst_v) = (0.0f64, 0.0f64);
        for n in 0..2000 {
            let v_before = -rate(t, sink);
            for _ in 0..sub {
                let k1 = rate(t, sink);
                let k2 = rate(t + h / 2.0, sink + h / 2.0 * k1);
                let k3 = rate(t + h / 2.0, sink + h / 2.0 * k2);
                let k4 = rate(t + h, sink + h * k3);
                sink += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
                t += h;
            }
            // The tick's mean acceleration of the body (its velocity is -s').
            let a = (-rate(t, sink) - v_before) / ts;
            let fz = [force(t); LEGS];
            let sf = Vector3::new(0.0, 0.0, 9.81 + a);
            e.update(&ImuLegs {
                normal_force: Some(&fz),
                ..input(&q, &w, &sf, &r, &rd, 0b1111)
            });
            if n > 0 {
                worst_p = worst_p.max((e.position().z - (0.48 - sink)).abs());
                worst_v = worst_v.max((e.velocity().z + rate(t, sink)).abs());
            }
        }
        (e.position().z - (0.48 - sink), worst_p, worst_v, sink)
    };
    let (end, worst_p, worst_v, sink) = run(base);
    assert_relative_eq!(sink, f_max / k, epsilon = 1e-9);
    // The feet random-walk (q_s), so a little of the sink goes into them: 1 % of it.
    eprintln!("height off by {end} m at rest, up to {worst_p} m; velocity up to {worst_v} m/s");
    assert!(end.abs() < 5e-5, "height off by {end} m at rest");
    assert!(
        worst_p < 5e-5,
        "height off by up to {worst_p} m while sinking"
    );
    assert!(
        worst_v < 5e-4,
        "vertical velocity off by up to {worst_v} m/s"
    );
    let rigid = run(EstimatorParams {
        ground_stiffness: 0.0,
        ..prm()
    });
    assert!(
        (rigid.0 - f_max / k).abs() < 1e-4,
        "believing the ground rigid the height reads {} m high (the sink is {} m)",
        rigid.0,
        f_max / k
    );
}

/// The written-out `N x 3` by `3 x 3` product is nalgebra's, bit for bit (the same order of
/// sums), on entries of mixed signs and magnitudes.
#[test]
fn the_column_product_is_nalgebras_to_the_bit() {
    let a = SMatrix::<f64, N, 3>::from_fn(|i, j| {
        let x = (i * 7 + j * 13) as f64;
        (x * 0.37).sin() * 10f64.powi((i % 5) as i32 - 2)
    });
    let b = Matrix3::from_fn(|i, j| ((i * 3 + j) as f64 * 1.1).cos() - 0.3);
    let ours = mul_n3(&a, &b);
    let theirs = a * b;
    for (x, y) in ours.iter().zip(theirs.iter()) {
        assert_eq!(x.to_bits(), y.to_bits(), "{x} vs {y}");
    }
    // And the correction's `x += K y`.
    let y = Vector3::new(0.3, -1.7, 2.9);
    let x0 = SVector::<f64, N>::from_fn(|i, _| (i as f64 * 0.61).cos());
    let mut ours = x0;
    add_n3_times(&mut ours, &a, &y);
    let theirs = x0 + a * y;
    for (x, y) in ours.iter().zip(theirs.iter()) {
        assert_eq!(x.to_bits(), y.to_bits(), "{x} vs {y}");
    }
}

/// The blocked downdate is `P - K B^T` to the bit on the upper triangle (the lower one is
/// overwritten by the mirror), in the portable and, where the CPU has it, the AVX2 build.
#[test]
fn the_blocked_downdate_is_p_minus_k_b_transposed_on_the_upper_triangle() {
    let p0 = SMatrix::<f64, N, N>::from_fn(|i, j| ((i * N + j) as f64 * 0.173).sin() + 2.0);
    let k = SMatrix::<f64, N, 3>::from_fn(|i, j| ((i + 5 * j) as f64 * 0.29).cos() * 1e-2);
    let b = SMatrix::<f64, N, 3>::from_fn(|i, j| ((3 * i + j) as f64 * 0.41).sin());
    let want = p0 - k * b.transpose();
    for avx2 in [false, husky_model::fmath::avx2_available()] {
        let mut p = p0;
        rank3_downdate(&mut p, &k, &b, avx2);
        for j in 0..N {
            for i in 0..=j {
                assert_eq!(
                    p[(i, j)].to_bits(),
                    want[(i, j)].to_bits(),
                    "({i}, {j}) avx2 {avx2}"
                );
            }
        }
    }
}
