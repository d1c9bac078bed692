//! The seed's long-hair source: "a ray tracer computes volumetric ambient occlusion with bent
//! normals (over a full sphere of directions) at each control point".
//!
//! For every CP, K rays leave the CP in a spherical Fibonacci set (Gonzalez 2010) turned by a
//! rotation drawn from a hash of the CP's index, so results are deterministic while neighbouring
//! CPs sample different directions. A ray
//! - starts at the CP with `tmin` twice the strand's radius, so it leaves its own capsule, and
//!   skips the two segments of its own strand that meet at the CP;
//! - has visibility 0 if it meets the skin at any distance (the skin is opaque); a root on the
//!   skin is blocked by it for rays heading into the surface, not for rays leaving it;
//! - otherwise has transmittance `prod (1 - alpha)` over the hair segments it crosses within the
//!   AO radius, with `alpha` the strand opacity (the fraction of light one crossing of a strand
//!   stops; the strand's width enters through the capsule the ray must pass through), as
//!   `transmittance::through_hair` computes it for the reference renderer too (a ray below
//!   `MIN_TRANSMITTANCE` counts as 0).
//!
//! From the K visibilities V_k along d_k: the unoccluded fraction `f = mean V_k`, the bent normal
//! `N_O = normalize(sum (V_k - f) d_k)` (the visibility-weighted mean direction, less the direction
//! set's own small imbalance `f sum d_k`), and h_O fitted so that the model's mean visibility
//! equals f (`fit`). Where the bent vector vanishes (every ray blocked, every ray open, or
//! occlusion without a preferred direction: `|bent| <= 1e-4 K`) N_O falls back to the smooth skin
//! normal nearest the CP, or +z without skin; h_O is still the fit of f. Everything stays finite:
//! a CP inside the skin sees the skin along every ray (f = 0).
//!
//! `filter_along_strands` then shares the rays of neighbours: a strand's CPs sit close together
//! and see nearly the same occlusion, so averaging each CP's bent vector and fraction with its
//! two neighbours' (weights 1 2 1) before N_O and h_O are taken from them cuts the noise of the
//! estimate as doubling K would, for nothing (`bench bake`: at K = 64 on the default groom, the
//! mean N_O error against K = 1024 falls from 10.0 to 7.1 degrees and the h_O error from 0.033
//! to 0.024; K = 128 unfiltered has 7.0 and 0.023). The pipeline filters every full bake; a
//! bake of chosen CPs (`bake_points`) is each CP's own rays.

use super::Attributes;
use super::fit::HeightFit;
use crate::accel::{HairBvh, SkinBvh};
use crate::skin::Mesh;
use crate::strands::Hair;
use crate::occlusion;
use crate::sampling::{fibonacci_directions, rotation_for};
use glam::{Quat, Vec3};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Parameters of the ray-traced bake.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// K, rays per CP, >= 1.
    pub rays: u32,
    /// Longest distance a ray looks for hair, world units (`f32::INFINITY` for no limit). The skin
    /// is tested at any distance.
    pub ao_radius: f32,
    /// Opacity of one strand crossing, (0, 1].
    pub opacity: f32,
    /// The occlusion model's density and inner-sphere radius, for the h_O fit.
    pub occlusion: occlusion::Params,
    /// A rotation applied to every CP's direction set (identity for a normal bake). Rotating a
    /// scene and its direction frame together rotates the result exactly.
    pub direction_frame: Quat,
}

/// What the bake measured besides the attributes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Output {
    pub attributes: Attributes,
    /// Unoccluded fraction per CP.
    pub fraction: Vec<f32>,
    /// The visibility-weighted mean direction per CP, `(1/K) sum (V_k - f) d_k`: its component
    /// along a fixed axis is the traced first moment of visibility about it (`calibrate`).
    pub bent: Vec<Vec3>,
    /// The traced first moment about the CP's own N_O (`debiased_moment`).
    pub moment: Vec<f32>,
    /// |model - fraction| per CP after the h_O fit (0 where the model can express the fraction).
    pub residual: Vec<f32>,
    /// Accuracy of the fit's table.
    pub table_error: f32,
    pub rays: u64,
    pub hair_crossings: u64,
    pub skin_blocked: u64,
    /// CPs whose bent vector vanished (N_O from the skin fallback).
    pub fallback_normals: u64,
}

/// The bake was cancelled through its flag.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("bake cancelled")]
pub struct Cancelled;

/// Bakes N_O and h_O for every CP of `hair`. `progress(done, total)` is called from worker
/// threads; setting `cancel` stops the bake within a few CPs per thread.
pub fn bake(
    hair: &Hair,
    skin: &Mesh,
    skin_bvh: &SkinBvh,
    hair_bvh: &HairBvh,
    params: &Params,
    progress: &(dyn Fn(u64, u64) + Sync),
    cancel: &AtomicBool,
) -> Result<Output, Cancelled> {
    let all: Vec<u32> = (0..hair.n_points() as u32).collect();
    bake_points(hair, skin, skin_bvh, hair_bvh, params, &all, progress, cancel)
}

/// Bakes the CPs listed in `points` (global indices; the output follows their order), with all
/// of `hair` as occluders. A CP's result does not depend on which others are baked with it.
#[allow(clippy::too_many_arguments)]
pub fn bake_points(
    hair: &Hair,
    skin: &Mesh,
    skin_bvh: &SkinBvh,
    hair_bvh: &HairBvh,
    params: &Params,
    points: &[u32],
    progress: &(dyn Fn(u64, u64) + Sync),
    cancel: &AtomicBool,
) -> Result<Output, Cancelled> {
    let fit = HeightFit::shared(params.occlusion.rho, params.occlusion.inner_radius);
    let mut out = trace_points(hair, skin, skin_bvh, hair_bvh, params, points, Some(&fit), progress, cancel)?;
    out.table_error = fit.table_error();
    Ok(out)
}

/// `bake_points` with h_O fitted through `fit`; without one (`None`) every h_O and residual is
/// 0, the rest (N_O, fractions, bent vectors, moments, counts) the same: for a calibration, which
/// reads only what the rays measured (and then need not tabulate the model at the scene's
/// density). The table error is left 0 either way.
#[allow(clippy::too_many_arguments)]
pub fn trace_points(
    hair: &Hair,
    skin: &Mesh,
    skin_bvh: &SkinBvh,
    hair_bvh: &HairBvh,
    params: &Params,
    points: &[u32],
    fit: Option<&HeightFit>,
    progress: &(dyn Fn(u64, u64) + Sync),
    cancel: &AtomicBool,
) -> Result<Output, Cancelled> {
    let directions = fibonacci_directions(params.rays.max(1));
    let owner = hair.strand_of_points();
    let total = points.len() as u64;
    let done = AtomicU64::new(0);
    let tmax = if params.ao_radius > 0.0 { params.ao_radius } else { f32::INFINITY };
    struct Cp {
        n_o: Vec3,
        h_o: f32,
        fraction: f32,
        bent: Vec3,
        moment: f32,
        residual: f32,
        crossings: u64,
        skin_blocked: u64,
        fallback: bool,
    }
    // Traced in the Z order of the CPs (`accel::morton_order`), so that rays traced one after
    // another cross the same BVH nodes and strands, in cache; each result goes back to its
    // place in `points`.
    let order = crate::accel::morton_order(&points.iter().map(|&i| hair.points.get(i as usize).copied().unwrap_or(Vec3::ZERO)).collect::<Vec<_>>());
    let traced: Vec<Option<Cp>> = order
        .par_iter()
        .with_min_len(64)
        .map(|&slot| points[slot as usize])
        .map(|i| {
            let i = i as usize;
            if cancel.load(Ordering::Relaxed) {
                return None;
            }
            let p = hair.points[i];
            let own = owner[i];
            let tmin = hair.widths[i].max(1e-6);
            let rotation = params.direction_frame * rotation_for(i as u64);
            // Sums over all rays (in ray order, so N_O is what it always was), and over the even-
            // and odd-numbered rays apart (for the moment's bias, below).
            let (mut bent, mut sum, mut halves) = (Vec3::ZERO, 0.0f32, [Vec3::ZERO; 2]);
            let set_sum: Vec3 = directions.iter().map(|&d0| rotation * d0).sum();
            let mut set_halves = [Vec3::ZERO; 2];
            let (mut crossings, mut skin_blocked) = (0u64, 0u64);
            for (k, &d0) in directions.iter().enumerate() {
                let d = rotation * d0;
                set_halves[k % 2] += d;
                // A skin hit closer than the strand's width is the CP's own contact (a root).
                if skin_bvh.blocks_from(p, d, tmin) {
                    skin_blocked += 1;
                    continue;
                }
                if tmin >= tmax {
                    // An AO radius inside the strand's own width: no hair to see.
                    bent += d;
                    halves[k % 2] += d;
                    sum += 1.0;
                    continue;
                }
                // The two segments of its own strand that meet at the CP are not in the way.
                let ray = super::transmittance::Ray { origin: p, dir: d, tmin, tmax };
                let (transmit, n) = super::transmittance::through_hair(hair_bvh, ray, params.opacity, |strand, index| {
                    strand == own && (index as usize == i || index as usize + 1 == i)
                });
                crossings += n;
                if transmit > 0.0 {
                    bent += transmit * d;
                    halves[k % 2] += transmit * d;
                    sum += transmit;
                }
            }
            let fraction = sum / directions.len() as f32;
            let moment = debiased_moment(
                (bent - fraction * set_sum) / directions.len() as f32,
                [0, 1].map(|h| (halves[h] - fraction * set_halves[h]) / ((directions.len() + 1 - h) / 2).max(1) as f32),
            );
            let solved = fit.map_or(super::fit::Fit { h_o: 0.0, residual: 0.0 }, |fit| fit.solve(fraction));
            // sum (V_k - f) d_k: the visibility-weighted direction without the direction set's own
            // small imbalance, which would otherwise give a fully open CP an arbitrary N_O.
            let bent = bent - fraction * set_sum;
            let (n_o, fallback) = match bent.try_normalize() {
                Some(n) if bent.length() > 1e-4 * directions.len() as f32 => (n, false),
                _ => {
                    let n = skin_bvh
                        .closest_point(p, f32::INFINITY)
                        .map(|hit| skin.smooth_normal(hit.triangle as usize, hit.bary))
                        .unwrap_or(Vec3::Z);
                    (n, true)
                }
            };
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            if d % 4096 == 0 || d == total {
                progress(d, total);
            }
            let bent = bent / directions.len() as f32;
            Some(Cp { n_o, h_o: solved.h_o, fraction, bent, moment, residual: solved.residual, crossings, skin_blocked, fallback })
        })
        .collect();
    let mut results: Vec<Option<Cp>> = (0..points.len()).map(|_| None).collect();
    for (&slot, cp) in order.iter().zip(traced) {
        results[slot as usize] = cp;
    }
    if cancel.load(Ordering::Relaxed) || results.iter().any(Option::is_none) {
        return Err(Cancelled);
    }
    let mut out = Output { rays: total * directions.len() as u64, ..Default::default() };
    for cp in results.into_iter().flatten() {
        out.attributes.n_o.push(cp.n_o);
        out.attributes.h_o.push(cp.h_o);
        out.fraction.push(cp.fraction);
        out.bent.push(cp.bent);
        out.moment.push(cp.moment);
        out.residual.push(cp.residual);
        out.hair_crossings += cp.crossings;
        out.skin_blocked += cp.skin_blocked;
        out.fallback_normals += u64::from(cp.fallback);
    }
    Ok(out)
}

/// Replaces each CP's bent vector and fraction in `out` by their weighted mean over the CPs of
/// its strand within `radius` of it, weights `radius + 1 - |j - i|` (1 2 1 for radius 1,
/// renormalised where the strand ends), and takes N_O (the mean bent vector normalised; the CP's
/// own N_O where it vanishes, as the bake's test `|bent| <= 1e-4` has it), h_O and the residual
/// (`fit` of the mean fraction) from them. The moments stay each CP's own. The CPs of `out` are
/// strands in order: strand k is `starts[k]..starts[k + 1]` (`Hair::starts` for a bake of every
/// CP); an `out` of another size is left as it is, as is everything at radius 0.
pub fn filter_along_strands(starts: &[u32], out: &mut Output, radius: usize, fit: &HeightFit) {
    let n = starts.last().map_or(0, |&e| e as usize);
    let sizes = [out.fraction.len(), out.bent.len(), out.attributes.n_o.len(), out.attributes.h_o.len(), out.residual.len()];
    if radius == 0 || starts.first() != Some(&0) || sizes.iter().any(|&len| len != n) {
        return;
    }
    let (bent, fraction) = (out.bent.clone(), out.fraction.clone());
    let results: Vec<(Vec3, f32, Option<Vec3>, crate::bake::fit::Fit)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let s = starts.partition_point(|&first| first as usize <= i) - 1;
            let (first, end) = (starts[s] as usize, starts[s + 1] as usize);
            let (mut b, mut f, mut w) = (Vec3::ZERO, 0.0f32, 0.0f32);
            for j in i.saturating_sub(radius).max(first)..(i + radius + 1).min(end) {
                let weight = (radius + 1 - i.abs_diff(j)) as f32;
                (b, f, w) = (b + weight * bent[j], f + weight * fraction[j], w + weight);
            }
            let (b, f) = (b / w, f / w);
            (b, f, if b.length() > 1e-4 { b.try_normalize() } else { None }, fit.solve(f))
        })
        .collect();
    for (i, (b, f, n_o, solved)) in results.into_iter().enumerate() {
        out.bent[i] = b;
        out.fraction[i] = f;
        if let Some(n) = n_o {
            out.attributes.n_o[i] = n;
        }
        out.attributes.h_o[i] = solved.h_o;
        out.residual[i] = solved.residual;
    }
}

/// The first moment of the true visibility about N_O = `bent / |bent|`, estimated from the K
/// rays that also chose N_O. `|bent|` itself is biased up: the rays' noise lengthens the vector
/// along the axis it picks, by about `s / 2B` (B the true length, s the noise's variance across
/// the axis), while the true visibility's moment about that noisy axis is `B - s / 2B`. The
/// moment with the axis from one half of the rays (`halves`: the even and the odd ones, each
/// vector divided by its own count) and the length along it from the other, averaged both ways,
/// is about `B - s / B` when the rays' noise is independent (half the rays, twice the noise: a
/// ray through hair meets strands or not). `(|bent| + 2 split) / 3` cancels the bias to first
/// order. (Where the visibility is smooth the quasi-random set's halves are noisier than that and
/// this overcorrects, but there the bias is tiny: 0.6 % at 64 rays for a two-step sky.) Falls
/// back to `|bent|` when a half's vector vanishes.
pub fn debiased_moment(bent: Vec3, halves: [Vec3; 2]) -> f32 {
    let full = bent.length();
    match (halves[0].try_normalize(), halves[1].try_normalize()) {
        (Some(a), Some(b)) => (full + halves[1].dot(a) + halves[0].dot(b)) / 3.0,
        _ => full,
    }
}

/// The CPs a strided bake traces: every `stride`-th CP of each strand, and always its last.
pub fn strided_points(hair: &Hair, stride: usize) -> Vec<u32> {
    let stride = stride.max(1);
    let mut points = Vec::new();
    for s in 0..hair.n_strands() {
        let r = hair.range(s);
        for i in r.clone() {
            if (i - r.start) % stride == 0 || i + 1 == r.end {
                points.push(i as u32);
            }
        }
    }
    points
}

/// Reuses work along each strand: traces only [`strided_points`] and interpolates the CPs in
/// between from their traced neighbours on the strand (N_O renormalised, h_O, fraction, bent
/// vector and residual linearly, by CP index). `stride` 1 is the full bake.
#[allow(clippy::too_many_arguments)]
pub fn bake_strided(
    hair: &Hair,
    skin: &Mesh,
    skin_bvh: &SkinBvh,
    hair_bvh: &HairBvh,
    params: &Params,
    stride: usize,
    progress: &(dyn Fn(u64, u64) + Sync),
    cancel: &AtomicBool,
) -> Result<Output, Cancelled> {
    if stride <= 1 {
        return bake(hair, skin, skin_bvh, hair_bvh, params, progress, cancel);
    }
    let points = strided_points(hair, stride);
    let traced = bake_points(hair, skin, skin_bvh, hair_bvh, params, &points, progress, cancel)?;
    let n = hair.n_points();
    let mut out = Output {
        attributes: Attributes { n_o: vec![Vec3::Z; n], h_o: vec![0.0; n] },
        fraction: vec![0.0; n],
        bent: vec![Vec3::ZERO; n],
        moment: vec![0.0; n],
        residual: vec![0.0; n],
        table_error: traced.table_error,
        rays: traced.rays,
        hair_crossings: traced.hair_crossings,
        skin_blocked: traced.skin_blocked,
        fallback_normals: traced.fallback_normals,
    };
    for (k, &i) in points.iter().enumerate() {
        let i = i as usize;
        out.attributes.n_o[i] = traced.attributes.n_o[k];
        out.attributes.h_o[i] = traced.attributes.h_o[k];
        out.fraction[i] = traced.fraction[k];
        out.bent[i] = traced.bent[k];
        out.moment[i] = traced.moment[k];
        out.residual[i] = traced.residual[k];
    }
    // Fill the gaps between consecutive traced CPs of the same strand.
    for w in points.windows(2) {
        let (a, b) = (w[0] as usize, w[1] as usize);
        if b <= a + 1 || hair.strand_of_points_at(a) != hair.strand_of_points_at(b) {
            continue;
        }
        for i in a + 1..b {
            let t = (i - a) as f32 / (b - a) as f32;
            out.attributes.n_o[i] = crate::strands::lerp_normal(out.attributes.n_o[a], out.attributes.n_o[b], t);
            out.attributes.h_o[i] = out.attributes.h_o[a] + (out.attributes.h_o[b] - out.attributes.h_o[a]) * t;
            out.fraction[i] = out.fraction[a] + (out.fraction[b] - out.fraction[a]) * t;
            out.bent[i] = out.bent[a].lerp(out.bent[b], t);
            out.moment[i] = out.moment[a] + (out.moment[b] - out.moment[a]) * t;
            out.residual[i] = out.residual[a] + (out.residual[b] - out.residual[a]) * t;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filtering_along_strands_averages_neighbours_on_the_same_strand_only() {
        // Strands of 3, 1 and 2 CPs; bent vectors and fractions chosen by hand.
        let starts = [0u32, 3, 4, 6];
        let bent = vec![Vec3::X, Vec3::Y, Vec3::Z, Vec3::new(0.0, 0.0, -0.5), Vec3::ZERO, Vec3::new(0.0, 3e-5, 0.0)];
        let fraction = vec![0.2, 0.4, 0.9, 0.5, 0.1, 0.3];
        let n_o: Vec<Vec3> = bent.iter().map(|b| b.normalize_or(Vec3::X)).collect();
        let fit = HeightFit::shared(2.0, 0.4);
        let mut out = Output { attributes: Attributes { n_o: n_o.clone(), h_o: vec![0.0; 6] }, fraction: fraction.clone(), bent: bent.clone(), moment: vec![0.1; 6], residual: vec![0.0; 6], ..Default::default() };
        let untouched = out.clone();
        filter_along_strands(&starts, &mut out, 0, &fit);
        assert_eq!(out, untouched);
        filter_along_strands(&starts[..3], &mut out, 1, &fit);
        assert_eq!(out, untouched, "another size: left as it is");
        let mut short = Output { residual: vec![0.0; 5], ..out.clone() };
        filter_along_strands(&starts, &mut short, 1, &fit);
        assert_eq!(short.bent, untouched.bent, "a short residual: left as it is");
        filter_along_strands(&[1, 6], &mut out, 1, &fit);
        assert_eq!(out, untouched, "strands not from 0: left as it is");
        filter_along_strands(&starts, &mut out, 1, &fit);
        // Interior (1 2 1) / 4; ends (2 1) / 3; a strand of one CP is its own mean.
        let expect_bent = [(2.0 * bent[0] + bent[1]) / 3.0, (bent[0] + 2.0 * bent[1] + bent[2]) / 4.0, (bent[1] + 2.0 * bent[2]) / 3.0, bent[3], (2.0 * bent[4] + bent[5]) / 3.0, (bent[4] + 2.0 * bent[5]) / 3.0];
        let expect_fraction = [(0.4 + 0.4) / 3.0, (0.2 + 0.8 + 0.9) / 4.0, (0.4 + 1.8) / 3.0, 0.5, (0.2 + 0.3) / 3.0, (0.1 + 0.6) / 3.0];
        for i in 0..6 {
            assert!((out.bent[i] - expect_bent[i]).length() < 1e-6, "{i}: {} vs {}", out.bent[i], expect_bent[i]);
            assert!((out.fraction[i] - expect_fraction[i]).abs() < 1e-6, "{i}");
            assert_eq!(out.attributes.h_o[i], fit.solve(out.fraction[i]).h_o, "{i}");
            assert_eq!(out.moment[i], 0.1);
        }
        for i in 0..4 {
            assert!((out.attributes.n_o[i] - expect_bent[i].normalize()).length() < 1e-6, "{i}");
        }
        // Where the mean bent vector vanishes (|b| <= 1e-4), each CP keeps its own N_O.
        assert_eq!(&out.attributes.n_o[4..], &n_o[4..]);
    }

    #[test]
    fn the_debiased_moment_removes_most_of_the_bias_of_the_bent_length() {
        // Rays that each see a strand or not at random, with probability 0.8 of open sky above
        // z = 0.3 and 0.2 below: the true mean direction is b = 0.6 (1 - 0.09) / 4 z, the moment
        // about an axis n is b . n. Over many CPs |bent| overestimates the moment about its own
        // axis; the debiased estimate lands much closer.
        let b = Vec3::new(0.0, 0.0, 0.6 * 0.91 / 4.0);
        for rays in [64u32, 256] {
            let directions = fibonacci_directions(rays);
            let (mut full, mut debiased, mut truth) = (0.0f64, 0.0f64, 0.0f64);
            let trials = 20_000u64;
            for trial in 0..trials {
                let rotation = rotation_for(trial);
                let (mut halves, mut set_halves, mut sum) = ([Vec3::ZERO; 2], [Vec3::ZERO; 2], 0.0);
                for (k, &d0) in directions.iter().enumerate() {
                    let d = rotation * d0;
                    let open = if d.z > 0.3 { 0.8 } else { 0.2 };
                    let u = (crate::sampling::splitmix(trial * 1000 + k as u64) >> 11) as f32 / (1u64 << 53) as f32;
                    let v = if u < open { 1.0 } else { 0.0 };
                    halves[k % 2] += v * d;
                    set_halves[k % 2] += d;
                    sum += v;
                }
                let f = sum / rays as f32;
                let bent = (halves[0] + halves[1] - f * (set_halves[0] + set_halves[1])) / rays as f32;
                let m = debiased_moment(bent, [0, 1].map(|h| (halves[h] - f * set_halves[h]) / (rays / 2) as f32));
                full += f64::from(bent.length());
                debiased += f64::from(m);
                truth += f64::from(bent.try_normalize().map_or(0.0, |n| b.dot(n)));
            }
            let (full, debiased, truth) = (full / trials as f64, debiased / trials as f64, truth / trials as f64);
            assert!(full > 1.02 * truth, "{rays} rays: no bias to remove: {full} {truth}");
            assert!((debiased - truth).abs() < 0.25 * (full - truth), "{rays} rays: full {full}, debiased {debiased}, truth {truth}");
        }
        // Degenerate halves fall back to the full length.
        assert_eq!(debiased_moment(Vec3::new(0.0, 0.0, 0.2), [Vec3::ZERO, Vec3::Z]), 0.2);
    }

    #[test]
    fn strided_points_keep_ends() {
        let hair = Hair::from_strands(&[vec![Vec3::ZERO; 6], vec![Vec3::ONE], vec![Vec3::X; 3]], 0.01);
        assert_eq!(strided_points(&hair, 2), vec![0, 2, 4, 5, 6, 7, 9]);
        assert_eq!(strided_points(&hair, 1).len(), 10);
    }

}
