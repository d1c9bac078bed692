//! Prefiltering the environment with the seed's pair of cosine kernels, so that a shading sample
//! needs a few bilinear lookups and no cosine weighting.
//!
//! - Diffuse map: `D(n) = (1/pi) * integral L(w) max(0, n.w) dw`, the irradiance over pi (a
//!   constant environment of radiance 1 gives D = 1). Kajiya-Kay's diffuse term is the integral of
//!   a Lambertian cylinder over its normals orthogonal to the tangent T,
//!   `sin(T, L) = (1/2) * integral_{normals n _|_ T} max(0, n.L) dphi`, so the diffuse response to
//!   the whole environment is a sum of `D` over those normals (see `shading`).
//! - Specular map: `S(r) = ((p + 1) / 2pi) * integral L(w) max(0, r.w)^p dw`, the environment
//!   seen through a normalised Phong lobe of exponent `p` around `r` (again 1 for a constant
//!   environment of radiance 1). Kajiya-Kay's specular term peaks on the cone of mirror directions
//!   around T; `shading` sums `S` over directions on that cone.
//!
//! Both are brute-force sums over the texels of a working copy of the environment (area-weighted
//! box downsampling of the input to a resolution the kernel needs), normalised by the discrete sum
//! of the kernel so that a constant environment is reproduced exactly, and only over the source
//! rows within the kernel's support. They are stored as world-space cube maps (`cube`), whose
//! lookups are cheap. The result is a pure function of the inputs, computed once per environment
//! and reused for every frame.

use super::LatLong;
use super::cube::CubeMap;
use glam::{DVec3, Vec3};
use rayon::prelude::*;

/// Resolutions and the specular exponent of a prefilter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// Diffuse cube map face size, texels (a face spans 90 degrees).
    pub diffuse_size: usize,
    /// Specular cube map face size, texels.
    pub specular_size: usize,
    /// Phong exponent p of the specular kernel, > 0.
    pub exponent: f32,
}

impl Default for Params {
    fn default() -> Self {
        Params { diffuse_size: 16, specular_size: 32, exponent: 60.0 }
    }
}

/// The two prefiltered maps.
#[derive(Clone, Debug, PartialEq)]
pub struct Prefiltered {
    pub diffuse: CubeMap,
    pub specular: CubeMap,
    pub params: Params,
}

impl Prefiltered {
    /// `D(n)`: irradiance over pi around unit normal `n`.
    #[inline]
    pub fn diffuse(&self, n: Vec3) -> Vec3 {
        self.diffuse.lookup(n)
    }

    /// `S(r)`: Phong-filtered radiance around unit direction `r`.
    #[inline]
    pub fn specular(&self, r: Vec3) -> Vec3 {
        self.specular.lookup(r)
    }
}

/// The widths of the working copies `prefilter` convolves (diffuse, specular) for a map
/// `env_width` texels wide: four source texels per output texel for the diffuse map (a coarser
/// copy moves bright sources across the cosine kernel's horizon by a whole block, errors of 1-2 %
/// on real probes), and four texels across the half-width of the specular kernel; never wider
/// than the map.
pub fn working_widths(env_width: usize, params: Params) -> (usize, usize) {
    let p = params.exponent.max(1e-3);
    let half_width_deg = if p <= 1.0 { 60.0 } else { 0.5f32.powf(1.0 / p).acos().to_degrees() };
    let spec_w = ((1440.0 / half_width_deg).ceil() as usize).next_power_of_two().clamp(128, 1024);
    let diffuse_w = (16 * params.diffuse_size.max(1)).clamp(128, 1024);
    // As `downsample` rounds them.
    let fit = |w: usize| if (w.max(2) & !1) >= env_width { env_width } else { w.max(2) & !1 };
    (fit(diffuse_w), fit(spec_w))
}

/// The cosine below which the specular kernel's terms are dropped (under 1e-7 of the peak:
/// cos^p < 1e-7 <=> cos < 1e-7^(1/p)).
pub fn specular_cutoff(exponent: f32) -> f64 {
    (1e-7f64).powf(1.0 / f64::from(exponent.max(1e-3)))
}

/// About how many kernel terms `prefilter` sums (diffuse, specular): per output texel, the
/// working copy's texels within the kernel's support (a hemisphere; the specular cone). The
/// planner's cost model, so that plans do not depend on a measured time.
pub fn terms(env_width: usize, params: Params) -> (f64, f64) {
    let (dw, sw) = working_widths(env_width, params);
    let texels = |w: usize| (w * (w / 2).max(1)) as f64;
    let outputs = |size: usize| (6 * (size.max(1) + 2) * (size.max(1) + 2)) as f64;
    let cone = 0.5 * (1.0 - specular_cutoff(params.exponent));
    (outputs(params.diffuse_size) * texels(dw) * 0.5, outputs(params.specular_size) * texels(sw) * cone)
}

/// Prefilters `env` (see the module doc).
pub fn prefilter(env: &LatLong, params: Params) -> Prefiltered {
    let p = params.exponent.max(1e-3);
    let (diffuse_w, spec_w) = working_widths(env.width, params);
    let diffuse_src = downsample(env, diffuse_w);
    let specular_src = downsample(env, spec_w);
    let diffuse = convolve(&diffuse_src, params.diffuse_size.max(1), std::f64::consts::FRAC_PI_2, |c| c.map(|c| c.max(0.0)));
    let cutoff = specular_cutoff(p);
    // A whole exponent (the usual case) by repeated squaring lane by lane, several times faster
    // than `powf`; within about p/2 f64 ulps of it (the squarings' roundings), far under the
    // f32 the maps are stored in.
    let whole = (p.fract() == 0.0 && (1.0..=4096.0).contains(&p)).then_some(p as u32);
    let specular = convolve(&specular_src, params.specular_size.max(1), cutoff.acos(), |c| {
        let mut k = match whole {
            Some(e) => whole_power(c, e),
            None => c.map(|c| c.max(0.0).powf(f64::from(p))),
        };
        for l in 0..LANES {
            if !(c[l] > cutoff) {
                k[l] = 0.0;
            }
        }
        k
    });
    Prefiltered { diffuse, specular, params }
}

/// The environment as skin under a slab of fur of optical depth `depth` sees it,
/// `P(n) = integral L(w) K(n.w) dw / integral K(n.w) dw` with `K(c) = c exp(-depth / c)` for
/// `c > 0` (0 below the horizon): the cosine times the slab's transmittance along `w`. A constant
/// environment of radiance 1 gives 1; `depth = 0` is the diffuse map `D`, on the same working
/// copy, to the bit. Stored as a cube map of face `size`. The skin's shading under its calibrated
/// mean visibility (`bake::calibrate::skin_depth`): `V_mean pi P(n)` is its `integral V L cos dw`.
pub fn slab_lobe(env: &LatLong, size: usize, depth: f32) -> CubeMap {
    let tau = if depth.is_finite() { f64::from(depth.max(0.0)) } else { 0.0 };
    let (diffuse_w, _) = working_widths(env.width, Params { diffuse_size: size, specular_size: 1, exponent: 1.0 });
    let src = downsample(env, diffuse_w);
    convolve(&src, size.max(1), std::f64::consts::FRAC_PI_2, |c| {
        let c = c.map(|c| c.max(0.0));
        if tau == 0.0 { c } else { c.map(|c| if c > 0.0 { c * (-tau / c).exp() } else { 0.0 }) }
    })
}

/// Area-weighted box downsampling to `width` x `width/2` (a copy if already that size or smaller).
pub fn downsample(env: &LatLong, width: usize) -> LatLong {
    let width = width.max(2) & !1;
    if width >= env.width {
        return env.clone();
    }
    let height = width / 2;
    let mut sum = vec![DVec3::ZERO; width * height];
    let mut weight = vec![0.0f64; width * height];
    for y in 0..env.height {
        let w = f64::from(env.texel_solid_angle(y));
        let oy = y * height / env.height;
        for x in 0..env.width {
            let o = oy * width + x * width / env.width;
            sum[o] += env.texels[y * env.width + x].as_dvec3() * w;
            weight[o] += w;
        }
    }
    let texels = sum.iter().zip(&weight).map(|(s, &w)| if w > 0.0 { (*s / w).as_vec3() } else { Vec3::ZERO }).collect();
    LatLong { width, height, texels, rotation: env.rotation }
}

/// Source texels `convolve` sums at once, each lane a running sum of its own.
const LANES: usize = 4;

/// `c[l]^e` lane by lane by repeated squaring (`e >= 1`).
#[inline(always)]
fn whole_power(c: [f64; LANES], e: u32) -> [f64; LANES] {
    let (mut out, mut base, mut e) = ([1.0f64; LANES], c, e);
    loop {
        if e & 1 != 0 {
            for l in 0..LANES {
                out[l] *= base[l];
            }
        }
        e >>= 1;
        if e == 0 {
            return out;
        }
        for l in 0..LANES {
            base[l] *= base[l];
        }
    }
}

/// Output texel = sum over source texels of `kernel(cos) L dw`, over the sum of `kernel(cos) dw`,
/// for every texel of a cube map of face `size`. `support` is the kernel's angular radius (it is
/// 0 beyond): only the source texels within it are visited (`super::cone_spans`). The kernel
/// takes `LANES` cosines at once; a run shorter than the lanes is padded with cosines of 0,
/// where every kernel here is 0.
fn convolve(src: &LatLong, size: usize, support: f64, kernel: impl Fn([f64; LANES]) -> [f64; LANES] + Sync) -> CubeMap {
    // By component: source directions in world space (the map's rotation applied), radiance x
    // solid angle, and solid angle.
    let mut columns: [Vec<f64>; 7] = Default::default();
    for y in 0..src.height {
        let w = f64::from(src.texel_solid_angle(y));
        for x in 0..src.width {
            let d = src.texel_direction(x, y).as_dvec3();
            let l = src.texels[y * src.width + x].as_dvec3() * w;
            for (column, v) in columns.iter_mut().zip([d.x, d.y, d.z, l.x, l.y, l.z, w]) {
                column.push(v);
            }
        }
    }
    let [dx, dy, dz, red, green, blue, omega] = &columns;
    let stride = size + 2;
    let cos_support = support.cos();
    let texels: Vec<Vec3> = (0..6 * stride * stride)
        .into_par_iter()
        .map(|k| {
            let (face, j, i) = (k / (stride * stride), k / stride % stride, k % stride);
            let n = CubeMap::texel_direction(size, face, i, j).as_dvec3();
            let mut acc = [[0.0f64; LANES]; 4];
            // Only the texels that can fall within the support (`super::cone_spans`).
            super::cone_spans(src.width, src.height, src.rotation, n, cos_support, |range| {
                let mut i = range.start;
                while i < range.end {
                    let lanes = |v: &[f64]| -> [f64; LANES] {
                        if i + LANES <= range.end { v[i..i + LANES].try_into().expect("LANES texels") } else { std::array::from_fn(|l| if i + l < range.end { v[i + l] } else { 0.0 }) }
                    };
                    let (x, y, z) = (lanes(dx), lanes(dy), lanes(dz));
                    let k = kernel(std::array::from_fn(|l| n.x * x[l] + n.y * y[l] + n.z * z[l]));
                    for (a, v) in acc.iter_mut().zip([lanes(red), lanes(green), lanes(blue), lanes(omega)]) {
                        for l in 0..LANES {
                            a[l] += v[l] * k[l];
                        }
                    }
                    i += LANES;
                }
            });
            let [r, g, b, norm] = acc.map(|a| a.iter().sum::<f64>());
            if norm > 0.0 { (DVec3::new(r, g, b) / norm).as_vec3() } else { Vec3::ZERO }
        })
        .collect();
    CubeMap { size, texels }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all_texels(map: &CubeMap) -> impl Iterator<Item = (Vec3, Vec3)> + '_ {
        let stride = map.stride();
        (0..6 * stride * stride).map(move |k| {
            let (face, j, i) = (k / (stride * stride), k / stride % stride, k % stride);
            (CubeMap::texel_direction(map.size, face, i, j), map.texels[k])
        })
    }

    #[test]
    fn the_slab_lobe_of_no_depth_is_the_diffuse_map_and_a_constant_stays_constant() {
        let env = LatLong::from_fn(64, 32, |d| Vec3::new(1.0 + d.z, 0.5 + d.x.max(0.0), 2.0 * d.y * d.y));
        let params = Params { diffuse_size: 6, specular_size: 4, exponent: 20.0 };
        assert_eq!(slab_lobe(&env, 6, 0.0), prefilter(&env, params).diffuse);
        let constant = LatLong::constant(64, 32, Vec3::new(0.5, 1.0, 2.0));
        for depth in [0.1, 0.7, 3.0] {
            for (_, t) in all_texels(&slab_lobe(&constant, 4, depth)) {
                assert!(t.distance(Vec3::new(0.5, 1.0, 2.0)) < 1e-5, "depth {depth}: {t}");
            }
        }
    }

    #[test]
    fn the_slab_lobe_of_a_linear_sky_matches_its_first_moment() {
        // For L(w) = 1 + w.z the lobe gives 1 + n.z int c^2 e^(-t/c) dc / int c e^(-t/c) dc (its
        // first moment), here by a midpoint sum in f64, independent of the map's code.
        let env = LatLong::from_fn(256, 128, |d| Vec3::splat(1.0 + d.z));
        for depth in [0.0f64, 0.3, 1.5] {
            let (mut m1, mut m0) = (0.0f64, 0.0f64);
            for i in 0..100_000 {
                let c = (i as f64 + 0.5) / 100_000.0;
                let k = c * (-depth / c).exp();
                (m1, m0) = (m1 + c * k, m0 + k);
            }
            for (n, t) in all_texels(&slab_lobe(&env, 8, depth as f32)) {
                let expect = 1.0 + f64::from(n.z) * m1 / m0;
                assert!((f64::from(t.x) - expect).abs() < 0.01, "depth {depth}, n {n}: {} against {expect}", t.x);
            }
        }
    }

    #[test]
    fn constant_environment_is_reproduced_exactly() {
        let env = LatLong::constant(64, 32, Vec3::new(0.5, 1.0, 2.0));
        let pre = prefilter(&env, Params { diffuse_size: 4, specular_size: 8, exponent: 20.0 });
        for (_, t) in all_texels(&pre.diffuse).chain(all_texels(&pre.specular)) {
            assert!(t.distance(Vec3::new(0.5, 1.0, 2.0)) < 1e-5, "{t}");
        }
    }

    #[test]
    fn diffuse_of_a_linear_sky_matches_the_closed_form() {
        // For L(w) = 1 + w.z the irradiance over pi is 1 + (2/3) n.z (the cosine lobe's first
        // moment), a closed form independent of the code under test.
        let env = LatLong::from_fn(256, 128, |d| Vec3::splat(1.0 + d.z));
        let pre = prefilter(&env, Params { diffuse_size: 8, specular_size: 4, exponent: 10.0 });
        for (n, got) in all_texels(&pre.diffuse) {
            let expect = 1.0 + 2.0 / 3.0 * f64::from(n.z);
            assert!((f64::from(got.x) - expect).abs() < 2e-3, "{n}: {got} vs {expect}");
        }
    }

    #[test]
    fn specular_of_a_linear_sky_matches_the_closed_form() {
        // Normalised Phong lobe of exponent p: E[w.r] = (p + 1) / (p + 2), so for L = 1 + w.z the
        // filtered value is 1 + r.z (p + 1)/(p + 2).
        let p = 30.0;
        let env = LatLong::from_fn(256, 128, |d| Vec3::splat(1.0 + d.z));
        let pre = prefilter(&env, Params { diffuse_size: 4, specular_size: 8, exponent: p as f32 });
        for (r, got) in all_texels(&pre.specular) {
            let expect = 1.0 + f64::from(r.z) * (p + 1.0) / (p + 2.0);
            assert!((f64::from(got.x) - expect).abs() < 3e-3, "{r}: {got} vs {expect}");
        }
    }

    #[test]
    fn downsampling_keeps_total_power() {
        let env = LatLong::from_fn(256, 128, |d| Vec3::splat((3.0 * d.x).exp()));
        let small = downsample(&env, 64);
        assert_eq!((small.width, small.height), (64, 32));
        assert!((small.mean().x - env.mean().x).abs() < 1e-4 * env.mean().x);
    }

    #[test]
    fn rotation_of_the_environment_rotates_the_maps() {
        let mut env = LatLong::from_fn(64, 32, |d| Vec3::splat(1.0 + d.x));
        env.rotation = 1.0;
        let pre = prefilter(&env, Params { diffuse_size: 8, specular_size: 8, exponent: 10.0 });
        // The texel that held +x now lies at azimuth -1 rad: the filtered maps follow it.
        let n = Vec3::new(1.0f32.cos(), -1.0f32.sin(), 0.0);
        assert!((pre.diffuse(n).x - (1.0 + 2.0 / 3.0)).abs() < 0.02, "{}", pre.diffuse(n));
        assert!((pre.diffuse(-n).x - (1.0 - 2.0 / 3.0)).abs() < 0.02, "{}", pre.diffuse(-n));
    }
}
