//! Hair as strands of control points (CPs) joined by a uniform Catmull-Rom spline.
//!
//! The curve passes through every CP. End conditions: a phantom point is reflected through each
//! end (`P[-1] = 2 P[0] - P[1]`, `P[n] = 2 P[n-1] - P[n-2]`), so the curve leaves each end along
//! the end chord. Per-CP attributes (width, N_O, h_O) are interpolated linearly along each span,
//! N_O renormalised.
//!
//! Tangents stay defined at duplicate and collinear CPs: the spline derivative is used where it
//! is non-zero, else the nearest non-zero chord of the strand, else +z (a strand whose CPs all
//! coincide).

pub mod cyhair;
pub mod xgen;
pub mod groom;

use glam::Vec3;

/// All strands of a groom, stored flat: strand `i` owns CPs `starts[i]..starts[i + 1]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Hair {
    /// CP positions, world units.
    pub points: Vec<Vec3>,
    /// Strand width (diameter) at each CP, world units.
    pub widths: Vec<f32>,
    /// Offsets into `points`; `starts.len() == n_strands + 1`, `starts[0] == 0`.
    pub starts: Vec<u32>,
}

impl Hair {
    /// Bytes of its points, widths and strand offsets.
    pub fn approximate_bytes(&self) -> u64 {
        self.points.len() as u64 * (std::mem::size_of::<Vec3>() as u64 + 4) + self.starts.len() as u64 * 4
    }

    /// Builds a groom from per-strand CP lists with one width for every CP.
    pub fn from_strands(strands: &[Vec<Vec3>], width: f32) -> Self {
        let mut hair = Hair { starts: vec![0], ..Default::default() };
        for s in strands {
            hair.points.extend_from_slice(s);
            hair.widths.extend(std::iter::repeat_n(width, s.len()));
            hair.starts.push(hair.points.len() as u32);
        }
        hair
    }

    pub fn n_strands(&self) -> usize {
        self.starts.len().saturating_sub(1)
    }

    pub fn n_points(&self) -> usize {
        self.points.len()
    }

    /// The CP index range of strand `i`.
    pub fn range(&self, i: usize) -> std::ops::Range<usize> {
        self.starts[i] as usize..self.starts[i + 1] as usize
    }

    /// The CPs of strand `i`.
    pub fn strand(&self, i: usize) -> &[Vec3] {
        &self.points[self.range(i)]
    }

    /// The strand that owns each CP.
    pub fn strand_of_points(&self) -> Vec<u32> {
        let mut owner = Vec::with_capacity(self.points.len());
        for i in 0..self.n_strands() {
            owner.extend(std::iter::repeat_n(i as u32, self.range(i).len()));
        }
        owner
    }

    /// The strand that owns CP `i` (a binary search of `starts`).
    pub fn strand_of_points_at(&self, i: usize) -> usize {
        self.starts.partition_point(|&s| s as usize <= i) - 1
    }

    /// The strands that have a length, and how many were left out: a strand of one CP, or whose
    /// every segment is point-like (`|b - a|^2 <= f32::MIN_POSITIVE`, as the capsule test has it),
    /// draws nothing and stops no light along its length, but a few thousand of them at one
    /// place made every ray there test all their segments (a bake that never ended).
    pub fn with_length(self) -> (Hair, usize) {
        let has_length = |s: usize| self.strand(s).windows(2).any(|w| (w[1] - w[0]).length_squared() > f32::MIN_POSITIVE);
        let keep: Vec<usize> = (0..self.n_strands()).filter(|&s| has_length(s)).collect();
        let dropped = self.n_strands() - keep.len();
        if dropped == 0 {
            return (self, 0);
        }
        let mut hair = Hair { starts: vec![0], ..Default::default() };
        for s in keep {
            let r = self.range(s);
            hair.points.extend_from_slice(&self.points[r.clone()]);
            hair.widths.extend_from_slice(&self.widths[r]);
            hair.starts.push(hair.points.len() as u32);
        }
        (hair, dropped)
    }

    /// The first CP of every strand (the origin for a strand without CPs).
    pub fn roots(&self) -> Vec<Vec3> {
        (0..self.n_strands()).map(|s| self.strand(s).first().copied().unwrap_or(Vec3::ZERO)).collect()
    }

    /// Axis-aligned bounds of all CPs (`None` for an empty groom).
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.points.first()?;
        Some(self.points.iter().fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p))))
    }
}

/// The four points of the Catmull-Rom span from `cps[i]` to `cps[i + 1]`, with reflected
/// phantom points at the ends. Requires `i + 1 < cps.len()`.
pub fn span(cps: &[Vec3], i: usize) -> [Vec3; 4] {
    let n = cps.len();
    let p1 = cps[i];
    let p2 = cps[i + 1];
    let p0 = if i == 0 { 2.0 * p1 - p2 } else { cps[i - 1] };
    let p3 = if i + 2 >= n { 2.0 * p2 - p1 } else { cps[i + 2] };
    [p0, p1, p2, p3]
}

/// Uniform Catmull-Rom position at `t` in [0,1] on the span `p` (from `p[1]` to `p[2]`).
pub fn catmull_rom(p: &[Vec3; 4], t: f32) -> Vec3 {
    let [p0, p1, p2, p3] = *p;
    let (t2, t3) = (t * t, t * t * t);
    0.5 * (2.0 * p1
        + (p2 - p0) * t
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
}

/// Derivative d/dt of [`catmull_rom`].
pub fn catmull_rom_derivative(p: &[Vec3; 4], t: f32) -> Vec3 {
    let [p0, p1, p2, p3] = *p;
    0.5 * ((p2 - p0)
        + 2.0 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t
        + 3.0 * (3.0 * p1 - p0 - 3.0 * p2 + p3) * t * t)
}

/// For each span `i` of a strand, a unit direction to fall back on where the spline's derivative
/// vanishes: the chord `cps[i + 1] - cps[i]` if it is non-zero, else the nearest non-zero chord
/// (searching forward first), else +z. Length `cps.len() - 1` (empty for fewer than 2 CPs).
pub fn fallback_directions(cps: &[Vec3]) -> Vec<Vec3> {
    let chords: Vec<Vec3> = cps.windows(2).map(|w| (w[1] - w[0]).normalize_or_zero()).collect();
    let mut out = chords.clone();
    // Forward fill from the next good chord, then backward fill from the previous one.
    let mut next = Vec3::ZERO;
    for i in (0..chords.len()).rev() {
        if chords[i] != Vec3::ZERO {
            next = chords[i];
        }
        out[i] = next;
    }
    let mut prev = Vec3::ZERO;
    for (o, c) in out.iter_mut().zip(&chords) {
        if *c != Vec3::ZERO {
            prev = *c;
        } else if *o == Vec3::ZERO {
            *o = prev;
        }
    }
    for o in &mut out {
        if *o == Vec3::ZERO {
            *o = Vec3::Z;
        }
    }
    out
}

/// Unit tangent at `t` on span `p`, falling back to `fallback` where the derivative is
/// negligible against the span's size (duplicate CPs, cusps).
pub fn tangent(p: &[Vec3; 4], t: f32, fallback: Vec3) -> Vec3 {
    let d = catmull_rom_derivative(p, t);
    let scale = (p[2] - p[1]).length() + (p[3] - p[0]).length();
    if d.length() > 1e-6 * scale && d.length() > f32::MIN_POSITIVE {
        d.normalize()
    } else {
        fallback
    }
}

/// Interpolates an occlusion normal between two CPs and renormalises it; where the two cancel
/// (opposite normals at t = 1/2) the nearer CP's normal is kept.
pub fn lerp_normal(a: Vec3, b: Vec3, t: f32) -> Vec3 {
    let n = a.lerp(b, t).normalize_or_zero();
    if n != Vec3::ZERO {
        n
    } else if t < 0.5 {
        a
    } else {
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strands_without_length_are_left_out_and_the_rest_kept_as_they_were() {
        let o = Vec3::ZERO;
        let hair = Hair::from_strands(&[vec![o, Vec3::X], vec![o; 5], vec![Vec3::ONE], vec![Vec3::Y, Vec3::Y, Vec3::Y * 2.0], vec![o, Vec3::splat(1e-30)]], 0.01);
        let (kept, dropped) = hair.clone().with_length();
        assert_eq!(dropped, 3);
        assert_eq!(kept, Hair::from_strands(&[vec![o, Vec3::X], vec![Vec3::Y, Vec3::Y, Vec3::Y * 2.0]], 0.01));
        let (same, none) = kept.clone().with_length();
        assert_eq!((same, none), (kept, 0));
    }

    #[test]
    fn curve_passes_through_control_points() {
        let cps = [Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::new(2.0, 1.0, 1.0)];
        for i in 0..3 {
            let s = span(&cps, i);
            assert!(catmull_rom(&s, 0.0).distance(cps[i]) < 1e-6);
            assert!(catmull_rom(&s, 1.0).distance(cps[i + 1]) < 1e-6);
        }
    }

    #[test]
    fn derivative_matches_finite_differences() {
        let cps = [Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::new(2.0, 1.0, 1.0)];
        let s = span(&cps, 1);
        for t in [0.1f32, 0.5, 0.9] {
            let h = 1e-3;
            let fd = (catmull_rom(&s, t + h) - catmull_rom(&s, t - h)) / (2.0 * h);
            assert!(fd.distance(catmull_rom_derivative(&s, t)) < 1e-2, "t = {t}");
        }
    }

    #[test]
    fn end_condition_leaves_along_the_end_chord() {
        let cps = [Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0)];
        let first = span(&cps, 0);
        let d = catmull_rom_derivative(&first, 0.0).normalize();
        assert!(d.distance(Vec3::X) < 1e-6, "{d}");
        let last = span(&cps, 1);
        let d = catmull_rom_derivative(&last, 1.0).normalize();
        assert!(d.distance(Vec3::Y) < 1e-6, "{d}");
    }

    #[test]
    fn tangents_stay_defined_at_duplicate_points() {
        let cps = [Vec3::ZERO, Vec3::ZERO, Vec3::ZERO, Vec3::Z, Vec3::Z];
        let fb = fallback_directions(&cps);
        assert_eq!(fb, vec![Vec3::Z, Vec3::Z, Vec3::Z, Vec3::Z]);
        for i in 0..cps.len() - 1 {
            let s = span(&cps, i);
            for t in [0.0, 0.5, 1.0] {
                let tan = tangent(&s, t, fb[i]);
                assert!(tan.is_finite() && (tan.length() - 1.0).abs() < 1e-5, "{i} {t} {tan}");
            }
        }
        // All coincident: +z.
        let fb = fallback_directions(&[Vec3::ONE; 3]);
        assert_eq!(fb, vec![Vec3::Z, Vec3::Z]);
        assert!(fallback_directions(&[Vec3::ONE]).is_empty());
    }

    #[test]
    fn tangents_of_collinear_points_follow_the_line() {
        let cps: Vec<Vec3> = (0..5).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        let fb = fallback_directions(&cps);
        for i in 0..4 {
            let t = tangent(&span(&cps, i), 0.3, fb[i]);
            assert!(t.distance(Vec3::X) < 1e-6);
        }
    }

    #[test]
    fn opposite_normals_do_not_vanish() {
        assert_eq!(lerp_normal(Vec3::Z, Vec3::NEG_Z, 0.5), Vec3::NEG_Z);
        assert_eq!(lerp_normal(Vec3::Z, Vec3::NEG_Z, 0.4), Vec3::Z);
        let n = lerp_normal(Vec3::Z, Vec3::X, 0.5);
        assert!((n.length() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn flat_storage_round_trips_strands() {
        let strands = vec![vec![Vec3::ZERO, Vec3::X], vec![Vec3::Y], vec![]];
        let hair = Hair::from_strands(&strands, 0.01);
        assert_eq!(hair.n_strands(), 3);
        assert_eq!(hair.strand(0), &strands[0][..]);
        assert_eq!(hair.strand(1), &strands[1][..]);
        assert!(hair.strand(2).is_empty());
        assert_eq!(hair.strand_of_points(), vec![0, 0, 1]);
    }
}
