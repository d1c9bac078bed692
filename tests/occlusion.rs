//! The virtual-sphere occlusion model against an f64 reference written here, independently of
//! the library: the ray-sphere quadratic solved the textbook way in f64 (whose cancellation
//! costs ~8 of f64's 16 digits, far more than f32 needs), the inner sphere as a plain ray-sphere
//! hit test, and the mean by a brute-force midpoint sum. Then property tests over all of f32.

use hairbake::glam::{DVec3, Vec3};
use hairbake::occlusion::{Occluder, mean_visibility, path_length, visibility};
use proptest::prelude::*;

/// Reference distance from h n to the unit sphere along l (n, l normalised here, h clamped).
fn ref_path(n: DVec3, h: f64, l: DVec3) -> f64 {
    let (n, l) = (n.normalize(), l.normalize());
    let h = h.clamp(0.0, 1.0);
    let mu = n.dot(l);
    -h * mu + (1.0 - h * h * (1.0 - mu * mu)).max(0.0).sqrt()
}

/// Reference inner-sphere test: does the ray from h n along l meet the ball of radius r?
fn ref_blocked(n: DVec3, h: f64, l: DVec3, r: f64) -> bool {
    if r <= 0.0 {
        return false;
    }
    let p = n.normalize() * h.clamp(0.0, 1.0);
    let l = l.normalize();
    let c = p.length_squared() - r * r;
    if c < 0.0 {
        return true;
    }
    let b = p.dot(l);
    let disc = b * b - c;
    disc >= 0.0 && -b - disc.sqrt() >= 0.0
}

fn ref_visibility(n: DVec3, h: f64, l: DVec3, rho: f64, r: f64) -> f64 {
    if ref_blocked(n, h, l, r) { 0.0 } else { (-rho * ref_path(n, h, l)).exp() }
}

/// Reference mean over the sphere: midpoint sum over mu with 400k panels (the integrand depends
/// on mu alone by symmetry); a blocked panel midpoint contributes 0.
fn ref_mean(h: f64, rho: f64, r: f64) -> f64 {
    let n = 400_000;
    let mut sum = 0.0;
    for i in 0..n {
        let mu = -1.0 + 2.0 * (i as f64 + 0.5) / n as f64;
        let l = DVec3::new((1.0 - mu * mu).sqrt(), 0.0, mu);
        sum += ref_visibility(DVec3::Z, h, l, rho, r);
    }
    sum / n as f64
}

/// A unit direction at cosine `mu` from +z, built in f64 and rounded once to f32.
fn dir(mu: f64, azimuth: f64) -> Vec3 {
    let s = (1.0 - mu * mu).max(0.0).sqrt();
    DVec3::new(s * azimuth.cos(), s * azimuth.sin(), mu).as_vec3()
}

const HEIGHTS: [f32; 10] = [0.0, 1e-7, 0.3, 0.5, 0.9, 0.999, 0.99999, 1.0 - f32::EPSILON / 2.0, 1.0, 1.0 + 1e-6];
const MUS: [f64; 11] = [1.0, -1.0, 0.0, 1e-4, -1e-4, 0.5, -0.5, 1.0 - 1e-6, -1.0 + 1e-6, 0.999, -0.999];

#[test]
fn path_length_keeps_its_digits_where_the_textbook_form_cancels() {
    for &h in &HEIGHTS {
        for &mu in &MUS {
            let l = dir(mu, 0.7);
            let got = f64::from(path_length(Vec3::Z, h, l));
            let expect = ref_path(DVec3::Z, f64::from(h), l.as_dvec3());
            // Relative accuracy even for t ~ 1e-8 (h mu near 1). Rounding l to f32 and
            // renormalising it moves mu by ~1e-7, which moves t by |dt/dmu| 1e-7; near h mu = 1,
            // where the textbook form cancels, dt/dmu = -h + h^2 mu / sqrt(.) vanishes, so the
            // allowance does not hide the cancellation.
            let (hd, mud) = (f64::from(h).min(1.0), l.as_dvec3().normalize().z);
            let slope = (-hd + hd * hd * mud / (1.0 - hd * hd * (1.0 - mud * mud)).max(1e-300).sqrt()).abs();
            let tol = 1e-5 * expect + 2e-7 * slope.min(1.0) + 1e-12;
            assert!((got - expect).abs() <= tol, "h {h} mu {mu}: {got} vs {expect}");
        }
    }
    // The hardest case: on the surface a hair below it, looking straight out.
    let h = 1.0 - f32::EPSILON / 2.0;
    let got = f64::from(path_length(Vec3::Z, h, Vec3::Z));
    let expect = ref_path(DVec3::Z, f64::from(h), DVec3::Z);
    assert!(expect > 0.0 && ((got - expect) / expect).abs() < 1e-6, "{got} vs {expect}");
}

#[test]
fn visibility_matches_the_reference_over_the_hard_cases() {
    let rhos = [0.0f32, 1.0, 10.0, 1e5];
    for &h in &HEIGHTS {
        let radii = [0.0f32, 0.1, (h - 1e-3).max(0.0), h, (h + 1e-3).min(0.999), 0.999];
        for &r in &radii {
            for &rho in &rhos {
                for &mu in &MUS {
                    for az in [0.0, 2.0] {
                        let l = dir(mu, az);
                        let got = f64::from(visibility(Vec3::Z, h, l, rho, r));
                        let (hd, rd, ld) = (f64::from(h).min(1.0), f64::from(r), l.as_dvec3());
                        // Skip directions within a hair of the inner sphere's silhouette, where
                        // rounding the inputs to f32 may legitimately flip the answer.
                        let line = hd * ld.cross(DVec3::Z).length();
                        if rd > 0.0 && ((line - rd).abs() < 1e-5 || (hd - rd).abs() < 1e-6) {
                            continue;
                        }
                        let expect = ref_visibility(DVec3::Z, hd, ld, f64::from(rho), rd);
                        assert!(got.is_finite() && (0.0..=1.0).contains(&got));
                        if expect == 0.0 || got == 0.0 {
                            assert!(got <= 1e-30 && expect <= 1e-30, "h {h} r {r} rho {rho} mu {mu}: {got} vs {expect}");
                            continue;
                        }
                        // Compare exponents: an absolute error dt in t is rho dt in ln v.
                        let t = ref_path(DVec3::Z, hd, ld);
                        let tol = f64::from(rho) * (2e-7 + 1e-5 * t) + 1e-6;
                        assert!((got.ln() - expect.ln()).abs() <= tol, "h {h} r {r} rho {rho} mu {mu}: {got} vs {expect}");
                    }
                }
            }
        }
    }
}

#[test]
fn inner_sphere_silhouette_is_sharp_and_outward_rays_pass() {
    // A point at h = 0.6 with skin r = 0.3: inward rays whose line passes just inside r are
    // blocked, just outside are not; an outward ray is never blocked, though its line passes
    // inside r (the seed's bare condition would block it).
    let (h, r) = (0.6f64, 0.3f64);
    for (factor, blocked) in [(0.999, true), (1.001, false)] {
        let sin = r * factor / h;
        let l = DVec3::new(sin, 0.0, -(1.0 - sin * sin).sqrt()).as_vec3();
        let v = visibility(Vec3::Z, h as f32, l, 1.0, r as f32);
        assert_eq!(v == 0.0, blocked, "factor {factor}: {v}");
        let outward = DVec3::new(sin, 0.0, (1.0 - sin * sin).sqrt()).as_vec3();
        assert!(visibility(Vec3::Z, h as f32, outward, 1.0, r as f32) > 0.0);
    }
    // On the skin (h = r) the inner sphere is a half-space blocker.
    assert_eq!(visibility(Vec3::Z, 0.3, dir(-1e-3, 0.0), 1.0, 0.3), 0.0);
    assert!(visibility(Vec3::Z, 0.3, dir(1e-3, 0.0), 1.0, 0.3) > 0.0);
    // Below the skin everything is blocked.
    assert_eq!(visibility(Vec3::Z, 0.2, Vec3::Z, 0.0, 0.3), 0.0);
}

#[test]
fn out_of_domain_inputs_are_clamped_not_propagated() {
    let l = Vec3::new(0.3, 0.2, 0.9);
    // Unnormalised vectors give the same answer as normalised ones.
    let a = visibility(Vec3::new(0.0, 0.0, 7.0), 0.5, l * 3.0, 2.0, 0.2);
    let b = visibility(Vec3::Z, 0.5, l.normalize(), 2.0, 0.2);
    assert!((a - b).abs() < 1e-6);
    // A hair above 1 after interpolation is on the surface.
    assert_eq!(path_length(Vec3::Z, 1.0 + 1e-6, Vec3::Z), 0.0);
    assert_eq!(path_length(Vec3::Z, 1.0 + 1e-6, Vec3::NEG_Z), 2.0);
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        assert!(visibility(Vec3::Z, bad, l, 1.0, 0.2).is_finite());
        assert!(visibility(Vec3::Z, 0.5, l, bad, 0.2).is_finite());
        assert!(visibility(Vec3::Z, 0.5, l, 1.0, bad).is_finite());
        assert!(visibility(Vec3::splat(bad), 0.5, l, 1.0, 0.2).is_finite());
        assert!(visibility(Vec3::Z, 0.5, Vec3::splat(bad), 1.0, 0.2).is_finite());
        assert!(mean_visibility(bad, 1.0, 0.2).is_finite());
        assert!(mean_visibility(0.5, bad, 0.2).is_finite());
    }
    // rho = +inf: fully dark except where there is no material at all.
    assert_eq!(visibility(Vec3::Z, 1.0, Vec3::Z, f32::INFINITY, 0.0), 1.0);
    assert_eq!(visibility(Vec3::Z, 0.5, Vec3::Z, f32::INFINITY, 0.0), 0.0);
}

#[test]
fn mean_visibility_matches_the_brute_force_mean() {
    for &h in &[0.0f32, 0.25, 0.5, 0.9, 0.999, 1.0 - f32::EPSILON / 2.0, 1.0] {
        for &rho in &[0.0f32, 0.5, 3.0, 50.0, 1e5] {
            for &r in &[0.0f32, 0.1, 0.45, 0.95] {
                let got = f64::from(mean_visibility(h, rho, r));
                let expect = ref_mean(f64::from(h), f64::from(rho), f64::from(r));
                // The brute-force sum resolves features down to 5e-6 in mu; allow 2e-5.
                assert!((got - expect).abs() < 2e-5, "h {h} rho {rho} r {r}: {got} vs {expect}");
            }
        }
    }
}

#[test]
fn prepared_occluder_equals_the_free_function() {
    let o = Occluder::new(Vec3::new(1.0, 2.0, 2.0), 0.7, 3.0, 0.25);
    for mu in MUS {
        let l = dir(mu, 1.3);
        assert_eq!(o.visibility(l), visibility(Vec3::new(1.0, 2.0, 2.0), 0.7, l, 3.0, 0.25));
    }
}

fn vec3() -> impl Strategy<Value = Vec3> {
    (prop::num::f32::ANY, prop::num::f32::ANY, prop::num::f32::ANY).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

fn unit() -> impl Strategy<Value = Vec3> {
    (-1.0f64..=1.0, 0.0f64..std::f64::consts::TAU).prop_map(|(mu, az)| dir(mu, az))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn always_finite_and_in_range(n in vec3(), h in prop::num::f32::ANY, l in vec3(), rho in prop::num::f32::ANY, r in prop::num::f32::ANY) {
        let v = visibility(n, h, l, rho, r);
        prop_assert!(v.is_finite() && (0.0..=1.0).contains(&v), "{}", v);
        let t = path_length(n, h, l);
        prop_assert!(t.is_finite() && (0.0..=2.0).contains(&t), "{}", t);
    }

    #[test]
    fn non_increasing_in_rho(n in unit(), h in 0.0f32..=1.0, l in unit(), a in 0.0f32..1e5, b in 0.0f32..1e5, r in 0.0f32..1.0) {
        let (lo, hi) = (a.min(b), a.max(b));
        prop_assert!(visibility(n, h, l, lo, r) >= visibility(n, h, l, hi, r));
    }

    #[test]
    fn one_without_density_or_skin(n in unit(), h in 0.0f32..=1.0, l in unit()) {
        prop_assert_eq!(visibility(n, h, l, 0.0, 0.0), 1.0);
    }

    #[test]
    fn agrees_with_the_f64_reference(n in unit(), h in 0.0f32..=1.0, l in unit(), rho in 0.0f32..100.0, r in 0.0f32..0.99) {
        let (nd, hd, ld, rd) = (n.as_dvec3(), f64::from(h), l.as_dvec3(), f64::from(r));
        let line = hd * nd.normalize().cross(ld.normalize()).length();
        prop_assume!((line - rd).abs() > 1e-4 && (hd - rd).abs() > 1e-4);
        let got = f64::from(visibility(n, h, l, rho, r));
        let expect = ref_visibility(nd, hd, ld, f64::from(rho), rd);
        let t = ref_path(nd, hd, ld);
        let tol = (f64::from(rho) * (3e-7 + 1e-5 * t) + 1e-6) * expect.max(1e-30) + 1e-7;
        prop_assert!((got - expect).abs() <= tol, "{} vs {}", got, expect);
    }

    #[test]
    fn mean_is_monotone(h1 in 0.0f32..=1.0, h2 in 0.0f32..=1.0, rho1 in 0.0f32..50.0, rho2 in 0.0f32..50.0, r in 0.0f32..0.9) {
        let (hl, hh) = (h1.min(h2), h1.max(h2));
        let (rl, rh) = (rho1.min(rho2), rho1.max(rho2));
        let m = mean_visibility(hh, rl, r);
        prop_assert!((0.0..=1.0).contains(&m));
        prop_assert!(mean_visibility(hl, rl, r) <= m + 1e-6);
        prop_assert!(mean_visibility(hh, rh, r) <= m + 1e-6);
    }
}
