//! Bright regions of an environment as area lights (compact ones, and broad ones cut into
//! pieces where the planner asks), and the residual environment they leave: the seed's future
//! work ("extract the brightest areas of the IBL texture into
//! directional lights ... and apply our method to the residual texture"), so that a sun can be
//! shadowed while the smooth rest is lit by the virtual-sphere model, where it is good.
//!
//! Threshold and connected components, weighted by solid angle:
//! 1. With texel luminance `Y_t` and solid angle `Omega_t` (sr), the map's mean luminance is
//!    `M = sum Y_t Omega_t / sum Omega_t`. Candidates are texels with `Y_t > contrast * M`.
//! 2. Candidates joined by an edge or a corner (wrapping in phi) form components.
//! 3. A component's fill `F` is the solid-angle mean radiance of the non-candidate texels
//!    around it (the sky behind the light; zero if it has none). Each of its texels keeps
//!    `min(L_t, F)` per channel in the residual; the light carries the rest, per channel
//!    `P = sum (L_t - min(L_t, F)) Omega_t` (W/m^2/sr times sr: the irradiance it gives a surface
//!    facing it), so lights plus residual integrate to the original exactly.
//! 4. A component becomes a light only if it is compact (solid angle at most `max_solid_angle`)
//!    and carries a real share of the map's light (luminance of `P` at least `min_share` of
//!    `sum Y_t Omega_t`); others stay in the residual as they are. With `split`, a larger
//!    component is first cut into pieces that are compact (`median_cut`), each over the
//!    component's fill.
//!
//! Each light is a cone: its direction the power-weighted mean of its texels' directions, its
//! solid angle theirs summed, its radiance `P / Omega` (so an area light, not a delta: glints
//! keep their width). Where nothing qualifies there is no residual: it is the original, bit for
//! bit, and no copy of the map is made. Besides the residual, the work holds a label and a
//! candidate flag per texel (5 bytes) and the members of each component.

use super::{LatLong, luminance};
use glam::{DVec3, Vec3};

/// When a region counts as a light.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExtractOptions {
    /// A candidate texel is this many times brighter than the map's mean luminance.
    pub contrast: f32,
    /// Largest solid angle of a light, sr (0.05 sr: a cone of 7.2 degrees half-angle).
    pub max_solid_angle: f32,
    /// Smallest share of the map's light (luminance-weighted, over the sphere) a light carries.
    pub min_share: f32,
    /// Most lights kept (the largest shares first).
    pub max_lights: usize,
    /// A component larger than `max_solid_angle` is cut into pieces that are not (`median_cut`),
    /// each a light over the component's fill, instead of left in the residual.
    pub split: bool,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions { contrast: 8.0, max_solid_angle: 0.05, min_share: 0.05, max_lights: 4, split: false }
    }
}

/// Compact regions: at most 0.05 sr, 8x the mean luminance, 1 % of the light, the four largest
/// (a sun, a window: what the seed's future work names).
pub const COMPACT: ExtractOptions = ExtractOptions { contrast: 8.0, max_solid_angle: 0.05, min_share: 0.01, max_lights: 4, split: false };

/// Broad regions as well: 3x the mean, larger ones cut into pieces of at most 0.5 sr (a cone of
/// 23 degrees half-angle), 1 % of the light, the eight largest (a window wall, a bright sky;
/// where the planner finds the virtual sphere cannot be left the light near the fur's horizon,
/// `plan::grazing`).
pub const BROAD: ExtractOptions = ExtractOptions { contrast: 3.0, max_solid_angle: 0.5, min_share: 0.01, max_lights: 8, split: true };

/// An area light taken out of an environment.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Light {
    /// Unit direction towards the light's centre (world frame: the map's rotation applied).
    pub direction: Vec3,
    /// Solid angle, sr.
    pub solid_angle: f32,
    /// Mean radiance over the solid angle above the residual's fill, linear RGB.
    pub radiance: Vec3,
    /// `radiance * solid_angle` per channel, in f64 as summed.
    pub power: DVec3,
    /// Share of the map's light (luminance), in (0, 1].
    pub share: f32,
    /// Texels it was made of.
    pub texels: usize,
}

impl Light {
    /// Half-angle of the cone with this solid angle, radians: `acos(1 - Omega / 2 pi)`.
    pub fn angular_radius(&self) -> f32 {
        (1.0 - f64::from(self.solid_angle) / std::f64::consts::TAU).clamp(-1.0, 1.0).acos() as f32
    }
}

/// Which regions of a map are lights (`regions`): the compact ones (`COMPACT`) if `compact`,
/// then the first `broad` of the broad ones (`BROAD`) of what those leave.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Regions {
    pub compact: bool,
    pub broad: usize,
}

impl Regions {
    /// The compact regions alone (what the planner starts from).
    pub const COMPACT: Regions = Regions { compact: true, broad: 0 };
}

/// The lights of `map` that `which` names, compact ones first, and the residual (`None`: no
/// lights, the residual is `map` itself).
pub fn regions(map: &LatLong, which: Regions) -> (Vec<Light>, Option<LatLong>) {
    let (mut lights, residual) = if which.compact { extract(map, &COMPACT) } else { (Vec::new(), None) };
    if which.broad == 0 {
        return (lights, residual);
    }
    let base = residual.as_ref().unwrap_or(map);
    let broad = find(base, &ExtractOptions { max_lights: which.broad, ..BROAD });
    lights.extend(broad.lights());
    let left = broad.residual(base, broad.len());
    (lights, left.or(residual))
}

/// The lights of `map` and the residual map (same size and rotation); `None` when there are no
/// lights (the residual is then `map` itself).
pub fn extract(map: &LatLong, options: &ExtractOptions) -> (Vec<Light>, Option<LatLong>) {
    let found = find(map, options);
    (found.lights(), found.residual(map, found.len()))
}

/// The regions `extract` makes lights of, the largest shares first, with what each leaves in the
/// residual: the residual of any number of the first of them (`residual`) without a new search.
#[derive(Clone, Debug, Default)]
pub struct Extraction {
    found: Vec<Found>,
}

#[derive(Clone, Debug)]
struct Found {
    members: Vec<usize>,
    fill: Vec3,
    light: Light,
}

impl Extraction {
    pub fn len(&self) -> usize {
        self.found.len()
    }

    pub fn is_empty(&self) -> bool {
        self.found.is_empty()
    }

    /// The lights, the largest shares first.
    pub fn lights(&self) -> Vec<Light> {
        self.found.iter().map(|f| f.light).collect()
    }

    /// The residual of `map` (the one searched) once its first `k` lights are taken out: each of
    /// their texels keeps `min(L_t, F)`; `None` for `k = 0` (the residual is `map` itself).
    pub fn residual(&self, map: &LatLong, k: usize) -> Option<LatLong> {
        let k = k.min(self.found.len());
        if k == 0 {
            return None;
        }
        let mut residual = map.clone();
        (0..k).for_each(|j| self.take(&mut residual, j));
        Some(residual)
    }

    /// Takes the `j`th light out of `map` (the one searched, or a residual of it): each of its
    /// texels keeps `min(L_t, F)`. Lights do not share texels, so taking them one at a time is
    /// `residual`.
    pub fn take(&self, map: &mut LatLong, j: usize) {
        let f = &self.found[j];
        for &i in &f.members {
            map.texels[i] = map.texels[i].min(f.fill);
        }
    }
}

/// `members` (texel indices of `map`, solid angle `omega` per row) cut in two until no piece
/// is over `max_solid_angle` sr: each cut across the axis (x, y or z of the texels' directions)
/// along which they spread most, at the median of their solid angle along it (Debevec's median
/// cut, by area). Pieces in the order the cuts leave them; `members` itself if it is small enough.
fn median_cut(map: &LatLong, omega: &[f64], members: Vec<usize>, max_solid_angle: f64) -> Vec<Vec<usize>> {
    let w = map.width;
    let area = |part: &[(usize, Vec3)]| part.iter().map(|&(i, _)| omega[i / w]).sum::<f64>();
    if members.iter().map(|&i| omega[i / w]).sum::<f64>() <= max_solid_angle {
        return vec![members];
    }
    // Each texel's direction once, not in every comparison.
    let mut pieces = Vec::new();
    let mut todo = vec![members.into_iter().map(|i| (i, map.texel_direction(i % w, i / w))).collect::<Vec<_>>()];
    while let Some(mut part) = todo.pop() {
        let total = area(&part);
        if total <= max_solid_angle || part.len() < 2 {
            pieces.push(part.into_iter().map(|(i, _)| i).collect());
            continue;
        }
        let (lo, hi) = part.iter().fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), &(_, d)| (lo.min(d), hi.max(d)));
        let spread = hi - lo;
        let axis = if spread.x >= spread.y && spread.x >= spread.z { 0 } else if spread.y >= spread.z { 1 } else { 2 };
        // Sorted along the axis (ties by index: the cut is a function of the texels alone).
        part.sort_by(|a, b| a.1[axis].total_cmp(&b.1[axis]).then(a.0.cmp(&b.0)));
        let (mut below, mut cut) = (0.0f64, part.len() - 1);
        for (k, &(i, _)) in part.iter().enumerate() {
            below += omega[i / w];
            if below >= 0.5 * total {
                cut = (k + 1).min(part.len() - 1);
                break;
            }
        }
        let upper = part.split_off(cut.max(1));
        todo.push(upper);
        todo.push(part);
    }
    pieces
}

/// The regions of `map` that `options` makes lights of (`extract`, module doc).
pub fn find(map: &LatLong, options: &ExtractOptions) -> Extraction {
    let (w, h) = (map.width, map.height);
    // Labels are u32 (loaders bound a map far below 4 G texels; refuse rather than wrap).
    if w.checked_mul(h).is_none_or(|n| n >= u32::MAX as usize) {
        return Extraction::default();
    }
    let omega: Vec<f64> = (0..h).map(|y| f64::from(map.texel_solid_angle(y))).collect();
    let lum = |i: usize| f64::from(luminance(map.texels[i]));
    let (mut total, mut area) = (0.0f64, 0.0f64);
    for y in 0..h {
        for x in 0..w {
            // Negative or non-finite radiance is not light (loaders refuse it; be safe here).
            total += lum(y * w + x).max(0.0) * omega[y];
        }
        area += omega[y] * w as f64;
    }
    if !(total > 0.0 && total.is_finite() && area > 0.0) {
        return Extraction::default();
    }
    let threshold = f64::from(options.contrast) * total / area;
    let candidate: Vec<bool> = (0..w * h).map(|i| lum(i).is_finite() && lum(i) > threshold).collect();

    // Components by flood fill over the 8 neighbours, phi wrapping.
    let mut label = vec![u32::MAX; w * h];
    let mut components: Vec<Vec<usize>> = Vec::new();
    let neighbours = |i: usize, out: &mut Vec<usize>| {
        out.clear();
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        for dy in -1..=1isize {
            let ny = y + dy;
            if ny < 0 || ny >= h as isize {
                continue;
            }
            for dx in -1..=1isize {
                if dx == 0 && dy == 0 {
                    continue;
                }
                let nx = (x + dx).rem_euclid(w as isize);
                let j = ny as usize * w + nx as usize;
                if j != i && !out.contains(&j) {
                    out.push(j);
                }
            }
        }
    };
    let mut around = Vec::with_capacity(8);
    for start in 0..w * h {
        if !candidate[start] || label[start] != u32::MAX {
            continue;
        }
        let id = components.len() as u32;
        let mut members = vec![start];
        label[start] = id;
        let mut next = 0;
        while next < members.len() {
            neighbours(members[next], &mut around);
            next += 1;
            for &j in &around {
                if candidate[j] && label[j] == u32::MAX {
                    label[j] = id;
                    members.push(j);
                }
            }
        }
        components.push(members);
    }

    // Each component's fill, power and shape; the compact ones with a real share become lights.
    let mut found: Vec<Found> = Vec::new();
    for members in components {
        let solid_angle: f64 = members.iter().map(|&i| omega[i / w]).sum();
        if solid_angle > f64::from(options.max_solid_angle) && !options.split {
            continue;
        }
        // The ring: non-candidate neighbours, each once.
        let mut ring: Vec<usize> = Vec::new();
        for &i in &members {
            neighbours(i, &mut around);
            ring.extend(around.iter().copied().filter(|&j| !candidate[j]));
        }
        ring.sort_unstable();
        ring.dedup();
        let (mut sum, mut weight) = (DVec3::ZERO, 0.0f64);
        for &j in &ring {
            sum += map.texels[j].as_dvec3().max(DVec3::ZERO) * omega[j / w];
            weight += omega[j / w];
        }
        let fill = if weight > 0.0 { (sum / weight).as_vec3() } else { Vec3::ZERO };
        for members in median_cut(map, &omega, members, f64::from(options.max_solid_angle)) {
            let solid_angle: f64 = members.iter().map(|&i| omega[i / w]).sum();
            let (mut power, mut centre) = (DVec3::ZERO, DVec3::ZERO);
            for &i in &members {
                let l = map.texels[i];
                // In f64 from the two f32 values, so that what the light takes is exactly what the
                // residual's texel (that f32 `min`) no longer holds.
                let above = (l.as_dvec3() - l.min(fill).as_dvec3()) * omega[i / w];
                power += above;
                let [r, g, b] = super::LUMINANCE_WEIGHTS;
                centre += map.texel_direction(i % w, i / w).as_dvec3() * (r * above.x + g * above.y + b * above.z);
            }
            let [r, g, b] = super::LUMINANCE_WEIGHTS;
            let share = (r * power.x + g * power.y + b * power.z) / total;
            if !(share >= f64::from(options.min_share)) || centre.length_squared() == 0.0 {
                continue;
            }
            let light = Light {
                direction: centre.normalize().as_vec3(),
                solid_angle: solid_angle as f32,
                radiance: (power / solid_angle).as_vec3(),
                power,
                share: share as f32,
                texels: members.len(),
            };
            found.push(Found { members, fill, light });
        }
    }
    // Stable: equal shares keep the components' order, so a smaller `max_lights` keeps a prefix.
    found.sort_by(|a, b| b.light.share.total_cmp(&a.light.share));
    found.truncate(options.max_lights);
    Extraction { found }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environment::sky::Sky;

    /// Per channel, in f64: the integral of `map` over the sphere, sum L Omega.
    fn integral(map: &LatLong) -> DVec3 {
        let mut sum = DVec3::ZERO;
        for y in 0..map.height {
            for x in 0..map.width {
                sum += map.texels[y * map.width + x].as_dvec3() * f64::from(map.texel_solid_angle(y));
            }
        }
        sum
    }

    /// Lights plus residual give back the original's integral, per channel, to f64 rounding.
    fn assert_conserved(map: &LatLong, lights: &[Light], residual: &LatLong) {
        let (before, after) = (integral(map), integral(residual) + lights.iter().map(|l| l.power).sum::<DVec3>());
        for c in 0..3 {
            assert!((before[c] - after[c]).abs() <= 1e-9 * before[c].abs().max(1e-30), "channel {c}: {} vs {}", before[c], after[c]);
        }
    }

    fn sunny(sun_direction: Vec3, sun_radius_deg: f32, sun: f32) -> Sky {
        Sky {
            zenith: Vec3::new(0.3, 0.5, 1.0),
            horizon: Vec3::new(0.9, 0.9, 1.0),
            ground: Vec3::splat(0.2),
            sun_direction: sun_direction.normalize(),
            sun_radius: sun_radius_deg.to_radians(),
            sun_radiance: Vec3::new(1.0, 0.95, 0.8) * sun,
        }
    }

    #[test]
    fn a_sun_becomes_one_light_where_it_is_with_its_size_and_the_energy_is_kept() {
        let dir = Vec3::new(0.4, -0.3, 0.6).normalize();
        let sky = sunny(dir, 3.0, 2000.0);
        let map = sky.render(512, 256);
        let (lights, residual) = extract(&map, &ExtractOptions::default());
        let residual = residual.expect("a residual with lights");
        assert_eq!(lights.len(), 1, "{lights:?}");
        let l = lights[0];
        // Within half a texel (0.35 degrees) of the sun's centre, its cone as wide as the disc.
        assert!(l.direction.dot(dir).clamp(-1.0, 1.0).acos().to_degrees() < 0.35, "{:?} vs {dir:?}", l.direction);
        let disc = std::f32::consts::TAU * (1.0 - 3.0f32.to_radians().cos());
        assert!((l.solid_angle / disc - 1.0).abs() < 0.25, "{} sr against the disc's {disc}", l.solid_angle);
        assert!((l.angular_radius().to_degrees() - 3.0).abs() < 0.4, "{}", l.angular_radius().to_degrees());
        assert!(l.share > 0.5 && l.share <= 1.0, "{}", l.share);
        assert_conserved(&map, &lights, &residual);
        // The residual is the sky without its sun: no texel over the threshold is left, and it
        // holds the light of the sky alone but for the sun's anti-aliased rim.
        let mean = luminance(map.mean());
        let brightest = residual.texels.iter().map(|&c| luminance(c)).fold(0.0, f32::max);
        assert!(brightest <= 8.0 * mean, "{brightest} against the threshold {}", 8.0 * mean);
        let alone = integral(&sunny(dir, 0.0, 0.0).render(512, 256));
        let left = integral(&residual);
        assert!((left.y / alone.y - 1.0).abs() < 0.02, "{} against the sky's {}", left.y, alone.y);
    }

    #[test]
    fn a_sun_across_the_seam_is_one_light_and_two_suns_are_two() {
        // phi = pi sits on the map's seam (x = 0 and x = W - 1 meet there).
        let seam = Vec3::new(-1.0, 0.001, 0.3).normalize();
        let map = sunny(seam, 2.0, 3000.0).render(256, 128);
        let (lights, residual) = extract(&map, &ExtractOptions::default());
        let residual = residual.unwrap();
        assert_eq!(lights.len(), 1, "{lights:?}");
        assert!(lights[0].direction.dot(seam) > 0.999);
        assert_conserved(&map, &lights, &residual);
        let (a, b) = (Vec3::new(0.5, 0.5, 0.7).normalize(), Vec3::new(-0.3, 0.8, 0.2).normalize());
        let sa = sunny(a, 2.0, 3000.0);
        let cos_b = 2.0f32.to_radians().cos();
        let map = LatLong::from_fn(256, 128, |d| sa.radiance(d) + if d.dot(b) >= cos_b { Vec3::splat(2000.0) } else { Vec3::ZERO });
        let (lights, residual) = extract(&map, &ExtractOptions::default());
        let residual = residual.unwrap();
        assert_eq!(lights.len(), 2, "{lights:?}");
        // The brighter first.
        assert!(lights[0].direction.dot(a) > 0.999 && lights[1].direction.dot(b) > 0.999, "{lights:?}");
        assert!(lights[0].share > lights[1].share);
        assert_conserved(&map, &lights, &residual);
    }

    #[test]
    fn where_nothing_qualifies_the_residual_is_the_original_bit_for_bit() {
        let overcast = sunny(Vec3::Z, 0.0, 0.0).render(128, 64);
        let dim_spot = sunny(Vec3::X, 1.0, 3.0).render(128, 64);
        // A bright half sky is not compact.
        let half = LatLong::from_fn(128, 64, |d| if d.x > 0.0 { Vec3::splat(100.0) } else { Vec3::splat(0.1) });
        for (name, map) in [("overcast", overcast), ("dim spot", dim_spot), ("half", half), ("black", LatLong::constant(8, 4, Vec3::ZERO)), ("1 texel", LatLong::constant(1, 1, Vec3::ONE))] {
            let (lights, residual) = extract(&map, &ExtractOptions::default());
            assert!(lights.is_empty(), "{name}: {lights:?}");
            // No residual: the original itself, bit for bit, shaded as it is.
            assert!(residual.is_none(), "{name}");
        }
    }

    #[test]
    fn a_broad_region_is_cut_into_pieces_within_the_bound_that_keep_its_light() {
        // A bright cap of 40 degrees (1.47 sr) about +x on a dim sky: not compact, so no light;
        // split, pieces of at most 0.5 sr that cover the cap, every piece over the same fill.
        let axis = Vec3::X;
        let cos_cap = 40f32.to_radians().cos();
        let map = LatLong::from_fn(256, 128, |d| if d.dot(axis) >= cos_cap { Vec3::new(30.0, 25.0, 20.0) } else { Vec3::splat(0.5) });
        assert!(extract(&map, &COMPACT).0.is_empty());
        let options = ExtractOptions { max_lights: 64, ..BROAD };
        let found = find(&map, &options);
        let (lights, residual) = (found.lights(), found.residual(&map, found.len()).expect("lights"));
        assert!(lights.len() >= 3, "{} pieces", lights.len());
        for l in &lights {
            assert!(l.solid_angle <= options.max_solid_angle, "{l:?}");
            assert!(l.direction.dot(axis) >= cos_cap, "{l:?}");
        }
        let cap = std::f32::consts::TAU * (1.0 - cos_cap);
        let covered: f32 = lights.iter().map(|l| l.solid_angle).sum();
        assert!((covered / cap - 1.0).abs() < 0.05, "{covered} sr of the cap's {cap}");
        assert_conserved(&map, &lights, &residual);
        // The cap's texels keep the sky's fill (0.5) behind, the rest is untouched.
        for (t, r) in map.texels.iter().zip(&residual.texels) {
            assert!(*r == t.min(Vec3::splat(0.5)), "{t} -> {r}");
        }
        // A smaller `max_lights` keeps the same first lights, and its residual takes out those alone.
        let two = find(&map, &ExtractOptions { max_lights: 2, ..options });
        assert_eq!(two.lights(), lights[..2].to_vec());
        assert_eq!(two.residual(&map, 2), found.residual(&map, 2));
        assert!(found.residual(&map, 0).is_none());
    }

    #[test]
    fn a_small_bright_light_on_black_keeps_nothing_behind_and_a_rotated_map_moves_it() {
        let mut map = LatLong::constant(64, 32, Vec3::ZERO);
        map.texels[10 * 64 + 20] = Vec3::new(50.0, 40.0, 30.0);
        let (lights, residual) = extract(&map, &ExtractOptions::default());
        let residual = residual.unwrap();
        assert_eq!(lights.len(), 1);
        assert!(residual.texels.iter().all(|&c| c == Vec3::ZERO), "a black sky behind it");
        assert_eq!(lights[0].radiance, Vec3::new(50.0, 40.0, 30.0));
        assert!(lights[0].direction.dot(map.texel_direction(20, 10)) > 0.99999);
        assert_conserved(&map, &lights, &residual);
        map.rotation = 0.7;
        let (turned, _) = extract(&map, &ExtractOptions::default());
        assert!(turned[0].direction.dot(map.texel_direction(20, 10)) > 0.99999);
        assert!(turned[0].direction.dot(lights[0].direction) < 0.99);
    }
}
