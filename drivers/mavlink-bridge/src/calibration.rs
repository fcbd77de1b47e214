//! Thrust calibration: a measured table thrust (N) -> command (normalised 0..1 or PWM in us).
//!
//! The table comes from a static thrust stand (config `mavlink.calibration_*`). Between points the
//! command is linearly interpolated; the table is monotone, so the interpolant is monotone too, and
//! outside it the command is clamped to the first or last point (never extrapolated: beyond the
//! last measured point an EDF is at full throttle anyway). Fixed size, allocation-free.

use thiserror::Error;

/// Most points a table may hold (config validation enforces the same limit).
pub const MAX_POINTS: usize = 16;

/// Why a table was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibrationError {
    /// Fewer than 2 or more than [`MAX_POINTS`] points, or the two columns differ in length.
    #[error(
        "calibration: {thrust} thrust points and {command} command points (need 2..={MAX_POINTS}, equal)"
    )]
    Size {
        /// Thrust points.
        thrust: usize,
        /// Command points.
        command: usize,
    },
    /// Thrust not strictly increasing, command decreasing, or a non-finite value.
    #[error("calibration: point {index} breaks monotonicity or is not finite")]
    NotMonotone {
        /// Index of the offending point.
        index: usize,
    },
}

/// A monotone piecewise-linear map from thrust (N) to a command value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    thrust_n: [f64; MAX_POINTS],
    command: [f64; MAX_POINTS],
    len: usize,
}

impl Calibration {
    /// A table from thrust points (strictly increasing) and command points (non-decreasing).
    pub fn new(thrust_n: &[f64], command: &[f64]) -> Result<Self, CalibrationError> {
        let n = thrust_n.len();
        if !(2..=MAX_POINTS).contains(&n) || command.len() != n {
            return Err(CalibrationError::Size {
                thrust: n,
                command: command.len(),
            });
        }
        for i in 0..n {
            let finite = thrust_n[i].is_finite() && command[i].is_finite();
            let monotone =
                i == 0 || (thrust_n[i] > thrust_n[i - 1] && command[i] >= command[i - 1]);
            if !finite || !monotone {
                return Err(CalibrationError::NotMonotone { index: i });
            }
        }
        let mut c = Self {
            thrust_n: [0.0; MAX_POINTS],
            command: [0.0; MAX_POINTS],
            len: n,
        };
        c.thrust_n[..n].copy_from_slice(thrust_n);
        c.command[..n].copy_from_slice(command);
        Ok(c)
    }

    /// The command for `thrust_n`, clamped to the table. NaN maps to the first point (zero thrust).
    ///
    /// ```
    /// use husky_mavlink_bridge::calibration::Calibration;
    /// let c = Calibration::new(&[0.0, 10.0, 20.0], &[0.0, 0.5, 1.0]).unwrap();
    /// assert_eq!(c.command(5.0), 0.25);
    /// assert_eq!(c.command(25.0), 1.0);
    /// assert_eq!(c.command(-1.0), 0.0);
    /// ```
    pub fn command(&self, thrust_n: f64) -> f64 {
        let (x, y) = (&self.thrust_n[..self.len], &self.command[..self.len]);
        // NaN lands here too: the safe answer to a nonsense request is the lowest command.
        if thrust_n.is_nan() || thrust_n <= x[0] {
            return y[0];
        }
        let last = self.len - 1;
        if thrust_n >= x[last] {
            return y[last];
        }
        // First point strictly above t; exists because t < x[last].
        let hi = x.iter().position(|&xi| xi > thrust_n).unwrap_or(last);
        let lo = hi - 1;
        let f = (thrust_n - x[lo]) / (x[hi] - x[lo]);
        y[lo] + f * (y[hi] - y[lo])
    }

    /// The inverse: the thrust (N) an EDF gives for `command`, clamped to the table (what the
    /// simulated Pixhawk, [`crate::sim_pixhawk`], does with a received command). Linear between
    /// points; at a table point it returns that point's thrust exactly. Where the table is flat
    /// (equal commands for several thrusts) the command cannot tell them apart and the largest
    /// of them is returned, except at the first point (zero thrust). NaN maps to the first point.
    ///
    /// ```
    /// use husky_mavlink_bridge::calibration::Calibration;
    /// let c = Calibration::new(&[0.0, 10.0, 20.0], &[0.0, 0.5, 1.0]).unwrap();
    /// assert_eq!(c.thrust(0.25), 5.0);
    /// assert_eq!(c.thrust(1.5), 20.0);
    /// assert_eq!(c.thrust(-1.0), 0.0);
    /// ```
    pub fn thrust(&self, command: f64) -> f64 {
        let (x, y) = (&self.thrust_n[..self.len], &self.command[..self.len]);
        if command.is_nan() || command <= y[0] {
            return x[0];
        }
        let last = self.len - 1;
        if command >= y[last] {
            return x[last];
        }
        // First point strictly above the command; exists because command < y[last], and the one
        // before it is at or below the command, so y[hi] > y[lo].
        let hi = y.iter().position(|&yi| yi > command).unwrap_or(last);
        let lo = hi - 1;
        let f = (command - y[lo]) / (y[hi] - y[lo]);
        x[lo] + f * (x[hi] - x[lo])
    }

    /// The command at zero thrust (the first point: thrust below the table clamps to it).
    pub fn zero(&self) -> f64 {
        self.command[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> Calibration {
        Calibration::new(
            &[0.0, 2.0, 5.0, 10.0, 15.0, 19.61],
            &[0.0, 0.2, 0.35, 0.55, 0.77, 1.0],
        )
        .unwrap()
    }

    #[test]
    fn table_points_map_exactly() {
        let c = shipped();
        for (t, u) in [
            (0.0, 0.0),
            (2.0, 0.2),
            (5.0, 0.35),
            (10.0, 0.55),
            (15.0, 0.77),
            (19.61, 1.0),
        ] {
            assert_eq!(c.command(t), u, "at {t} N");
        }
    }

    #[test]
    fn between_points_is_linear() {
        let c = shipped();
        // Hand-computed: 3.5 N is halfway between 2 and 5 N -> (0.2 + 0.35) / 2.
        approx::assert_relative_eq!(c.command(3.5), 0.275, epsilon = 1e-12);
        // 12 N: 0.55 + 0.4 * 0.22.
        approx::assert_relative_eq!(c.command(12.0), 0.638, epsilon = 1e-12);
    }

    #[test]
    fn outside_the_table_clamps_and_nan_is_zero_thrust() {
        let c = shipped();
        assert_eq!(c.command(-3.0), 0.0);
        assert_eq!(c.command(50.0), 1.0);
        assert_eq!(c.command(f64::NAN), 0.0);
        assert_eq!(c.command(f64::INFINITY), 1.0);
    }

    #[test]
    fn interpolant_is_monotone_on_a_dense_sweep() {
        let c = shipped();
        let mut prev = c.command(-1.0);
        for i in 0..=2500 {
            let u = c.command(i as f64 * 0.01 - 1.0);
            assert!(u >= prev, "not monotone at {} N", i as f64 * 0.01 - 1.0);
            prev = u;
        }
    }

    fn shipped_pwm() -> Calibration {
        Calibration::new(
            &[0.0, 2.0, 5.0, 10.0, 15.0, 19.61],
            &[1000.0, 1200.0, 1350.0, 1550.0, 1770.0, 2000.0],
        )
        .unwrap()
    }

    #[test]
    fn inverse_is_exact_at_the_table_points() {
        for c in [shipped(), shipped_pwm()] {
            for i in 0..c.len {
                let (t, u) = (c.thrust_n[i], c.command[i]);
                assert_eq!(c.thrust(u), t, "thrust({u})");
                assert_eq!(c.thrust(c.command(t)), t, "round trip at {t} N");
            }
        }
    }

    #[test]
    fn inverse_is_linear_between_points_and_clamps() {
        let c = shipped();
        // Hand-computed: 0.275 is halfway between 0.2 and 0.35 -> halfway between 2 and 5 N.
        approx::assert_relative_eq!(c.thrust(0.275), 3.5, epsilon = 1e-12);
        // 0.638 = 0.55 + 0.4 * 0.22 -> 10 + 0.4 * 5 N.
        approx::assert_relative_eq!(c.thrust(0.638), 12.0, epsilon = 1e-12);
        assert_eq!(c.thrust(-0.5), 0.0);
        assert_eq!(c.thrust(1.5), 19.61);
        assert_eq!(c.thrust(f64::NAN), 0.0);
        let p = shipped_pwm();
        approx::assert_relative_eq!(p.thrust(1100.0), 1.0, epsilon = 1e-12);
        assert_eq!(p.thrust(900.0), 0.0);
    }

    #[test]
    fn inverse_is_monotone_and_undoes_the_command_on_a_dense_sweep() {
        let c = shipped();
        let mut prev = c.thrust(-0.1);
        for i in 0..=12_000 {
            let u = i as f64 * 1e-4 - 0.1;
            let t = c.thrust(u);
            assert!(t >= prev, "not monotone at {u}");
            prev = t;
            if (0.0..=1.0).contains(&u) {
                approx::assert_relative_eq!(c.command(t), u, epsilon = 1e-12);
            }
        }
        for i in 0..=1961 {
            let t = i as f64 * 0.01;
            approx::assert_relative_eq!(c.thrust(c.command(t)), t, epsilon = 1e-9);
        }
    }

    #[test]
    fn inverse_of_a_flat_stretch_is_its_largest_thrust() {
        let c = Calibration::new(&[0.0, 1.0, 2.0, 3.0], &[0.0, 0.5, 0.5, 1.0]).unwrap();
        assert_eq!(c.thrust(0.5), 2.0);
        approx::assert_relative_eq!(c.thrust(0.75), 2.5, epsilon = 1e-12);
        let z = Calibration::new(&[0.0, 1.0, 2.0], &[0.0, 0.0, 1.0]).unwrap();
        assert_eq!(z.thrust(0.0), 0.0);
    }

    #[test]
    fn bad_tables_are_refused() {
        assert!(matches!(
            Calibration::new(&[0.0], &[0.0]),
            Err(CalibrationError::Size { .. })
        ));
        assert!(matches!(
            Calibration::new(&[0.0, 1.0], &[0.0]),
            Err(CalibrationError::Size { .. })
        ));
        assert_eq!(
            Calibration::new(&[0.0, 1.0, 1.0], &[0.0, 0.5, 0.6]),
            Err(CalibrationError::NotMonotone { index: 2 })
        );
        assert_eq!(
            Calibration::new(&[0.0, 1.0], &[0.5, 0.4]),
            Err(CalibrationError::NotMonotone { index: 1 })
        );
        assert_eq!(
            Calibration::new(&[0.0, f64::NAN], &[0.0, 1.0]),
            Err(CalibrationError::NotMonotone { index: 1 })
        );
    }
}
