//! Paper eq. (7) against its closed form, and the RK4 stiffness bound of docs/model.md section 7.

use approx::assert_relative_eq;
use husky_config::Config;
use husky_model::Params;
use husky_model::ground::{
    GroundParams, RK4_REAL_STABILITY_LIMIT, max_stable_substep, stance_substep_bound,
};
use nalgebra::Vector3;
use proptest::prelude::*;

fn ground() -> GroundParams {
    GroundParams::from_config(&Config::defaults())
}

#[test]
fn sliding_foot_at_0_1_m_s_feels_coulomb_plus_viscous_friction() {
    let g = ground();
    let z = -0.004; // 40 N of spring
    for v in [0.1, -0.1] {
        let f = g.force(z, &Vector3::new(v, 0.0, 0.0));
        let fz = f.z;
        assert_relative_eq!(fz, 40.0, max_relative = 1e-12);
        let closed = g.mu_c * fz + g.mu_v * v.abs();
        // Documented errors: the tanh smoothing, plus the Stribeck term's remainder at 5 v_s.
        let stribeck = (g.mu_s - g.mu_c).abs() * fz * (-(v * v) / (g.v_s * g.v_s)).exp();
        let tol = g.smoothing_error_bound(v, fz) + stribeck + 1e-12;
        assert!(
            (f.x.abs() - closed).abs() <= tol,
            "v {v}: |f_x| {} vs {closed} (tol {tol:e})",
            f.x.abs()
        );
        assert!(f.x * v < 0.0, "friction opposes the slip");
        assert_eq!(f.y, 0.0);
    }
}

#[test]
fn stribeck_peak_at_low_speed_and_coulomb_at_high_speed() {
    let g = ground();
    assert_relative_eq!(g.stribeck(0.0), g.mu_s, max_relative = 1e-15);
    assert_relative_eq!(g.stribeck(1.0), g.mu_c, max_relative = 1e-15);
    let s = g.stribeck(g.v_s);
    let expected = g.mu_c - (g.mu_c - g.mu_s) * (-1.0f64).exp();
    assert_relative_eq!(s, expected, max_relative = 1e-15);
}

#[test]
fn smoothing_changes_the_force_by_less_than_1e4_above_5_eps() {
    let g = ground();
    let fz = 40.0;
    for k in 0..200 {
        let v = g.eps * (5.0 + 0.5 * k as f64);
        let smooth = g.tangential_force(v, fz);
        let sgn = -g.stribeck(v) * fz - g.mu_v * v;
        let err = (smooth - sgn).abs();
        assert!(
            err <= g.smoothing_error_bound(v, fz) + 1e-13,
            "v {v}: err {err:e}"
        );
        assert!(err <= 1e-4 * g.mu_s * fz, "v {v}: err {err:e}");
    }
}

#[test]
fn normal_force_never_pulls() {
    let g = ground();
    // Penetrating but lifting fast: -k z - d z_dot < 0 is clamped to 0.
    let f = g.force(-0.001, &Vector3::new(0.0, 0.0, 1.0));
    assert_eq!(f.z, 0.0);
    // Pressing: the spring plus the damper.
    let f = g.force(-0.002, &Vector3::new(0.0, 0.0, -0.1));
    assert_relative_eq!(f.z, g.k * 0.002 + g.d * 0.1, max_relative = 1e-14);
}

#[test]
fn friction_slope_at_zero_slip_matches_the_law() {
    let g = ground();
    let fz = 20.0;
    let dv = 1e-7;
    let fd = -(g.tangential_force(dv, fz) - g.tangential_force(-dv, fz)) / (2.0 * dv);
    assert_relative_eq!(fd, g.friction_slope(fz), max_relative = 1e-6);
}

#[test]
fn creep_speed_carries_the_load() {
    let g = ground();
    let v = g.creep_speed(5.0, 20.0).expect("inside the cone");
    // Up to the viscous term and the Stribeck decay (both tiny at 0.9 mm/s).
    assert_relative_eq!(-g.tangential_force(v, 20.0), 5.0, max_relative = 1e-3);
    assert!(g.creep_speed(7.0, 20.0).is_none(), "beyond mu_s u_z");
}

#[test]
fn single_mode_bound_reproduces_model_md_section_7() {
    // docs/model.md: slope 0.3 x 40 N / 1e-3 = 1.2e4 N s/m on ~0.3 kg: bound ~70 us.
    let p = Params::from_config(&Config::defaults());
    let h = max_stable_substep(&p, 0.3, 40.0);
    assert!((h - 2.785 * 0.3 / (1.2e4 + 0.5)).abs() < 1e-8, "{h}");
    assert!(h > 65e-6 && h < 75e-6);
}

#[test]
fn stance_bound_counts_every_stance_foot_and_rules_out_12_substeps() {
    let c = Config::defaults();
    let p = Params::from_config(&c);
    let b = stance_substep_bound(&p, c.controller.body_height_m, 1.0);
    // The whole weight's friction slope acts on the ~0.3 kg roll-sway mode.
    assert!(b.m_eff > 0.25 && b.m_eff < 0.35, "{b:?}");
    assert!(b.h_max > 30e-6 && b.h_max < 40e-6, "{b:?}");
    assert!(
        0.5e-3 / 12.0 > b.h_max,
        "12 sub-steps would be unstable: {b:?}"
    );
    assert!(
        0.5e-3 / f64::from(c.sim.substeps) < b.h_max,
        "the default is stable: {b:?}"
    );
    assert_relative_eq!(
        b.h_max * b.lambda,
        RK4_REAL_STABILITY_LIMIT,
        max_relative = 1e-12
    );
    // Longer legs and heavier loads make it stiffer.
    let longer = stance_substep_bound(&p, p.leg_max, 1.0);
    let heavier = stance_substep_bound(&p, c.controller.body_height_m, 1.5);
    assert!(longer.h_max < b.h_max && heavier.h_max < b.h_max);
}

#[test]
fn rk4_stability_limit_is_where_the_amplification_reaches_one() {
    let r = |x: f64| 1.0 - x + x * x / 2.0 - x.powi(3) / 6.0 + x.powi(4) / 24.0;
    assert!((r(RK4_REAL_STABILITY_LIMIT) - 1.0).abs() < 1e-12);
    assert!(r(RK4_REAL_STABILITY_LIMIT - 0.01).abs() < 1.0);
    assert!(r(RK4_REAL_STABILITY_LIMIT + 0.01).abs() > 1.0);
}

proptest! {
    #[test]
    fn no_force_above_the_ground(z in 1e-12f64..1.0, vx in -2.0f64..2.0, vy in -2.0f64..2.0, vz in -2.0f64..2.0) {
        let f = ground().force(z, &Vector3::new(vx, vy, vz));
        prop_assert_eq!(f, Vector3::zeros());
    }

    #[test]
    fn the_ground_only_takes_energy(z in -0.02f64..0.0, vx in -1.0f64..1.0, vy in -1.0f64..1.0, vz in -1.0f64..1.0) {
        let g = ground();
        let v = Vector3::new(vx, vy, vz);
        let f = g.force(z, &v);
        prop_assert!(f.z >= 0.0);
        // Friction is dissipative on each axis.
        prop_assert!(f.x * vx <= 0.0 && f.y * vy <= 0.0);
        // Friction stays inside the pyramid (plus the viscous term).
        prop_assert!(f.x.abs() <= g.mu_s.max(g.mu_c) * f.z + g.mu_v * vx.abs() + 1e-12);
    }

    #[test]
    fn four_foot_kernel_gives_the_bits_of_the_scalar_law(
        z in proptest::array::uniform4(-0.01f64..0.01),
        vx in proptest::array::uniform4(-0.2f64..0.2),
        vy in proptest::array::uniform4(-0.02f64..0.02),
        vz in proptest::array::uniform4(-0.5f64..0.5),
    ) {
        let g = ground();
        let f4 = g.kernel().force4(&z, &vx, &vy, &vz);
        for i in 0..4 {
            let f = g.force(z[i], &Vector3::new(vx[i], vy[i], vz[i]));
            prop_assert_eq!([f.x.to_bits(), f.y.to_bits(), f.z.to_bits()],
                [f4[0][i].to_bits(), f4[1][i].to_bits(), f4[2][i].to_bits()]);
        }
    }
}
