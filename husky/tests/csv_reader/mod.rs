//! A reader of the per-tick CSV that `husky sim --csv FILE` writes, for the scenario tests.
//!
//! It is deliberately independent of `husky::summary` (no shared code or constants): it finds
//! its columns by the names in the CSV's header line and recomputes the figures of the issue-18
//! bar from the truth columns, so a definition that drifts in the summary shows up as a
//! disagreement (`csv_reader_agrees_with_the_summary`).
//!
//! Definitions (from the text):
//! - walking: from the first row whose `mode` is Walking or Stopping and that has a foot out of
//!   stance (`foot{i}_stance` = 0), to the end;
//! - a loaded sample: a foot in a walking row with true `foot{i}_fz` >= 2 N;
//! - its touchdown: the row where that foot's true load rises to 2 N;
//! - slip: a loaded sample at least 20 ms after its touchdown with `foot{i}_slip` > 1 cm/s;
//! - pyramid: max(|fx|, |fy|) > mu fz; Euclidean cone: hypot(fx, fy) > mu fz;
//! - measured margin of a row: min over its loaded feet of mu fz - max(|fx|, |fy|), N (the ERG's
//!   friction rows, at the ground's mu).

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;

/// Smallest true normal force of a loaded foot, N.
pub const LOADED: f64 = 2.0;

/// The rows of one CSV, as numbers by column name (the mode as its name).
pub struct Run {
    cols: HashMap<String, usize>,
    rows: Vec<Vec<f64>>,
    modes: Vec<String>,
}

/// The bar's figures of one run.
#[derive(Debug, Clone, Copy, Default)]
pub struct Figures {
    /// Walking rows.
    pub walk_rows: usize,
    /// Loaded samples (the cone's denominator).
    pub loaded: usize,
    /// Loaded samples past their touchdown window (the slip's denominator).
    pub slip_samples: usize,
    /// Slip share, %.
    pub slip_pct: f64,
    /// Share outside the friction pyramid, %.
    pub pyramid_pct: f64,
    /// Share outside the Euclidean cone, %.
    pub cone_pct: f64,
    /// Distance walked in x over the walking rows, m.
    pub distance_m: f64,
    /// Observer total z force RMSE against the truth over the walking rows, N.
    pub observer_rmse_z: f64,
    /// Constrained-model total z force RMSE, N.
    pub constrained_rmse_z: f64,
}

impl Run {
    /// Reads a CSV written by `husky sim --csv`.
    pub fn read(path: &Path) -> Run {
        let text = std::fs::read_to_string(path).expect("the CSV is readable");
        let mut lines = text.lines();
        let header = lines.next().expect("a header line");
        let cols: HashMap<String, usize> = header
            .split(',')
            .enumerate()
            .map(|(i, c)| (c.to_string(), i))
            .collect();
        let mode_col = cols["mode"];
        let mut rows = Vec::new();
        let mut modes = Vec::new();
        for line in lines {
            let mut row = Vec::with_capacity(cols.len());
            for (i, cell) in line.split(',').enumerate() {
                if i == mode_col {
                    modes.push(cell.to_string());
                    row.push(f64::NAN);
                } else {
                    row.push(cell.parse::<f64>().unwrap_or(f64::NAN));
                }
            }
            assert_eq!(row.len(), cols.len(), "a row with the header's columns");
            rows.push(row);
        }
        Run { cols, rows, modes }
    }

    /// The value of column `name` in row `k`.
    pub fn get(&self, k: usize, name: &str) -> f64 {
        let c = *self
            .cols
            .get(name)
            .unwrap_or_else(|| panic!("no column {name}"));
        self.rows[k][c]
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Index of the first walking row (see the module docs), if the robot walked.
    pub fn walk_start(&self) -> Option<usize> {
        (0..self.len()).find(|&k| {
            matches!(self.modes[k].as_str(), "Walking" | "Stopping")
                && (0..4).any(|i| self.get(k, &format!("foot{i}_stance")) < 0.5)
        })
    }

    /// The figures at ground friction `mu`.
    pub fn figures(&self, mu: f64) -> Figures {
        let mut f = Figures::default();
        let Some(k0) = self.walk_start() else {
            return f;
        };
        let mut t_td = [f64::NEG_INFINITY; 4];
        let mut was_loaded = [true; 4];
        let (mut slip, mut pyr, mut cone) = (0usize, 0usize, 0usize);
        let (mut se_obs, mut se_con) = (0.0, 0.0);
        for k in 0..self.len() {
            let t = self.get(k, "t");
            let mut truth_z = 0.0;
            let mut con_z = 0.0;
            for i in 0..4 {
                let fz = self.get(k, &format!("foot{i}_fz"));
                truth_z += fz;
                con_z += self.get(k, &format!("con{i}_fz"));
                let loaded = fz >= LOADED;
                if loaded && !was_loaded[i] {
                    t_td[i] = t;
                }
                was_loaded[i] = loaded;
                if k < k0 || !loaded {
                    continue;
                }
                let fx = self.get(k, &format!("foot{i}_fx"));
                let fy = self.get(k, &format!("foot{i}_fy"));
                f.loaded += 1;
                pyr += usize::from(fx.abs().max(fy.abs()) > mu * fz);
                cone += usize::from(fx.hypot(fy) > mu * fz);
                if t - t_td[i] >= 0.020 - 1e-6 {
                    f.slip_samples += 1;
                    slip += usize::from(self.get(k, &format!("foot{i}_slip")) > 0.01);
                }
            }
            if k >= k0 {
                f.walk_rows += 1;
                se_obs += (self.get(k, "obs_fz") - truth_z).powi(2);
                se_con += (con_z - truth_z).powi(2);
            }
        }
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
        f.slip_pct = pct(slip, f.slip_samples);
        f.pyramid_pct = pct(pyr, f.loaded);
        f.cone_pct = pct(cone, f.loaded);
        f.distance_m = self.get(self.len() - 1, "px") - self.get(k0, "px");
        let n = f.walk_rows.max(1) as f64;
        f.observer_rmse_z = (se_obs / n).sqrt();
        f.constrained_rmse_z = (se_con / n).sqrt();
        f
    }

    /// Measured margin of row `k` at ground friction `mu` (module docs); +inf with no loaded foot.
    pub fn measured_margin(&self, k: usize, mu: f64) -> f64 {
        let mut h = f64::INFINITY;
        for i in 0..4 {
            let fz = self.get(k, &format!("foot{i}_fz"));
            if fz < LOADED {
                continue;
            }
            let ft = self
                .get(k, &format!("foot{i}_fx"))
                .abs()
                .max(self.get(k, &format!("foot{i}_fy")).abs());
            h = h.min(mu * fz - ft);
        }
        h
    }

    /// Walking rows in which the applied reference v_w moved since the previous row.
    pub fn v_w_moves(&self) -> Vec<usize> {
        let k0 = self.walk_start().unwrap_or(self.len());
        (k0.max(1)..self.len())
            .filter(|&k| {
                self.get(k, "v_w_x") != self.get(k - 1, "v_w_x")
                    || self.get(k, "v_w_y") != self.get(k - 1, "v_w_y")
            })
            .collect()
    }
}
