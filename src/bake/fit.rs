//! Fitting h_O to a measured unoccluded fraction: find h with
//! `occlusion::mean_visibility(h, rho, r) = fraction`.
//!
//! `mean_visibility` is non-decreasing in h, so the root is bracketed. It is tabulated once per
//! (rho, r) on a grid of h (dense near 1 and just above r), and each CP's root is found by bisection of
//! the table for its bracket and linear interpolation inside it. What the model cannot express
//! is clamped and reported as a residual:
//! - a fraction above `mean_visibility(1)` (more open than a point on the sphere's surface) gives
//!   h = 1;
//! - a fraction below `mean_visibility(0)` (darker than the centre; only without an inner sphere,
//!   whose model reaches 0 below r) gives h = 0;
//! - with an inner sphere the model jumps from 0 (h < r, inside the skin) to
//!   `mean_visibility(r)` (on it): a fraction in between gives h = r.

use crate::occlusion::mean_visibility;
use rayon::prelude::*;

/// The tabulated model for one (rho, r).
#[derive(Clone, Debug)]
pub struct HeightFit {
    heights: Vec<f32>,
    values: Vec<f32>,
    rho: f32,
    inner_radius: f32,
    /// `table_error`, measured on first use (two quadratures per step of the table, about twice
    /// the table's own).
    table_error: std::sync::OnceLock<f32>,
}

/// A fitted height and how far the model at that height is from the measured fraction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fit {
    pub h_o: f32,
    pub residual: f32,
}

/// Steps of the tables `HeightFit::shared` builds (what every bake uses).
pub const STEPS: usize = 512;

impl HeightFit {
    /// The table for (rho, r) with `STEPS` steps, built once per process and shared (building it
    /// costs tens of milliseconds, more than baking a small sample of CPs); at most 64 kept.
    pub fn shared(rho: f32, inner_radius: f32) -> std::sync::Arc<HeightFit> {
        use std::collections::HashMap;
        use std::sync::{Arc, Mutex, OnceLock};
        static CACHE: OnceLock<Mutex<HashMap<(u32, u32), Arc<HeightFit>>>> = OnceLock::new();
        let key = (rho.to_bits(), inner_radius.to_bits());
        let cache = CACHE.get_or_init(Default::default);
        if let Some(fit) = cache.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return fit.clone();
        }
        let fit = Arc::new(HeightFit::new(rho, inner_radius, STEPS));
        let mut cache = cache.lock().unwrap_or_else(|e| e.into_inner());
        // Fitted densities differ per groom: keep the cache bounded in a long-lived service.
        if cache.len() >= 64 {
            cache.clear();
        }
        cache.insert(key, fit.clone());
        fit
    }

    /// Tabulates the model at `4 (n + 1)` heights: `n` uniform steps, steps dense near h = 1
    /// (`1 - (1 - i/n)^2`, where the model's knee narrows as sqrt(1 - h^2)), and two families
    /// dense just above r (`r + (1 - r)(i/n)^2` and `(i/n)^4`), where the skin's shadow cone
    /// `sqrt(1 - r^2/h^2)` opens like sqrt(h - r): with squares alone the first step above r
    /// still held that square root, and a fraction just above the skin's came back 6e-4 off.
    pub fn new(rho: f32, inner_radius: f32, n: usize) -> Self {
        let r = inner_radius.clamp(0.0, 1.0);
        let mut heights = Vec::with_capacity(4 * (n + 1));
        for i in 0..=n {
            let u = i as f32 / n as f32;
            heights.extend([u, 1.0 - (1.0 - u).powi(2), r + (1.0 - r) * u * u, r + (1.0 - r) * u.powi(4)]);
        }
        heights.sort_by(f32::total_cmp);
        heights.dedup();
        // Each value is one quadrature (some 20 us): in parallel, the table costs half its time
        // on two cores, and the values do not depend on the thread count.
        let mut values: Vec<f32> = heights.par_iter().map(|&h| mean_visibility(h, rho, r)).collect();
        // Keep the table monotone against quadrature rounding (~1e-9).
        for i in 1..values.len() {
            values[i] = values[i].max(values[i - 1]);
        }
        HeightFit { heights, values, rho, inner_radius: r, table_error: Default::default() }
    }

    /// Largest |mean_visibility(fitted h_O) - fraction| over fractions the model can express,
    /// measured at the midpoints of the grid (away from the jump at r): how well a fitted h_O
    /// reproduces a fraction. (Errors in h_O itself are unbounded where the model is flat, and
    /// harmless there.) Measured once, when first asked for: the model's exact value at the
    /// midpoint of every grid step, fitted back through the table.
    pub fn table_error(&self) -> f32 {
        *self.table_error.get_or_init(|| {
            let (rho, r) = (self.rho, self.inner_radius);
            // On one thread: a parallel loop inside `get_or_init` could, from a rayon worker,
            // steal a task that waits on this same cell.
            (0..self.heights.len() - 1)
                .filter_map(|i| {
                    let (h0, h1) = (self.heights[i], self.heights[i + 1]);
                    if r > 0.0 && h0 < r && h1 >= r {
                        return None;
                    }
                    let mid = 0.5 * (h0 + h1);
                    let f = mean_visibility(mid, rho, r);
                    Some((mean_visibility(self.solve(f).h_o, rho, r) - f).abs())
                })
                .fold(0.0f32, f32::max)
        })
    }

    /// The model's fraction at the ends of its range: (h = 0, h = 1).
    pub fn range(&self) -> (f32, f32) {
        (self.values[0], *self.values.last().unwrap())
    }

    /// h_O for a measured unoccluded fraction in [0,1] (NaN counts as 0).
    pub fn solve(&self, fraction: f32) -> Fit {
        let f = fraction.max(0.0).min(1.0);
        let (lo, hi) = self.range();
        if f <= lo {
            return Fit { h_o: 0.0, residual: lo - f };
        }
        if f >= hi {
            return Fit { h_o: 1.0, residual: f - hi };
        }
        // Bisection for the bracket values[i] < f <= values[i + 1].
        let (mut a, mut b) = (0usize, self.values.len() - 1);
        while b - a > 1 {
            let m = (a + b) / 2;
            if self.values[m] < f { a = m } else { b = m }
        }
        let (h0, h1) = (self.heights[a], self.heights[b]);
        let r = self.inner_radius;
        if r > 0.0 && h0 < r && h1 >= r {
            // Across the model's jump at the skin: the nearest expressible value is at h = r.
            return Fit { h_o: r, residual: self.values[b] - f };
        }
        let (v0, v1) = (self.values[a], self.values[b]);
        let t = if v1 > v0 { (f - v0) / (v1 - v0) } else { 0.0 };
        Fit { h_o: h0 + (h1 - h0) * t, residual: 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_the_model_back_to_its_height() {
        // The production table, over the densities a calibration may fit (DENSITY_RANGE) and
        // the inner radii a plan uses: every fraction the model can express, 2,000 of them
        // evenly over its range, is reproduced to 4e-5 (the README's figure), the model
        // evaluated here directly, not through the table's own error estimate. Within 1e-3 of
        // the skin's own value the bound is 1e-4: there the model opens like sqrt(h - r), and
        // one f32 step of h (1.5e-8 at r = 0.2) moves the fraction by about 2e-4; and above
        // rho = 20, where the knee near h = 1 is sharpest (4.1e-5 measured at rho 64).
        for rho in [1.0f32 / 16.0, 0.5, 2.0, 6.0, 20.0, 64.0] {
            for r in [0.0f32, 0.2, 0.4, 0.7] {
                let fit = HeightFit::new(rho, r, STEPS);
                let on_skin = if r > 0.0 { mean_visibility(r, rho, r) } else { 0.0 };
                let (lo, hi) = fit.range();
                for i in 0..4000 {
                    let f = lo.max(on_skin) + (hi - lo.max(on_skin)) * (i as f32 + 0.5) / 4000.0;
                    let got = fit.solve(f);
                    assert!(got.residual == 0.0 && (r..=1.0).contains(&got.h_o), "rho {rho} r {r} f {f}: {got:?}");
                    let off = (mean_visibility(got.h_o, rho, r) - f).abs();
                    let bound = if (r > 0.0 && f < on_skin + 1e-3) || rho > 20.0 { 1e-4 } else { 4e-5 };
                    assert!(off < bound, "rho {rho} r {r}: fraction {f} (on the skin {on_skin}) reproduced {off} off");
                }
            }
        }
        // And h_O itself comes back where the model is steep enough to say it.
        for h in [0.45f32, 0.6, 0.8, 0.95] {
            let got = HeightFit::new(2.0, 0.4, STEPS).solve(mean_visibility(h, 2.0, 0.4));
            assert!((got.h_o - h).abs() < 1e-3, "h {h}: {got:?}");
        }
    }

    #[test]
    fn out_of_range_fractions_are_clamped_and_reported() {
        let fit = HeightFit::new(2.0, 0.0, 128);
        let (lo, hi) = fit.range();
        assert!((lo - (-2.0f32).exp()).abs() < 1e-5);
        let above = fit.solve(0.99);
        assert_eq!(above.h_o, 1.0);
        assert!((above.residual - (0.99 - hi)).abs() < 1e-6);
        let below = fit.solve(0.0);
        assert_eq!(below, Fit { h_o: 0.0, residual: lo });
        assert_eq!(fit.solve(f32::NAN).h_o, 0.0);
        // With a skin: fractions between 0 and the value on the skin map to the skin.
        let fit = HeightFit::new(2.0, 0.4, 128);
        assert_eq!(fit.range().0, 0.0);
        let on_skin = mean_visibility(0.4, 2.0, 0.4);
        let got = fit.solve(0.5 * on_skin);
        assert_eq!(got.h_o, 0.4);
        assert!((got.residual - 0.5 * on_skin).abs() < 1e-6);
        assert_eq!(fit.solve(0.0).h_o, 0.0);
    }
}
