//! The effect planner: decides from a built scene which effects it calls for and which it can
//! skip, each with a reason, an estimated cost and, for approximations, the error it claims.
//!
//! - **Occlusion source**: the nearest skin point for short fur, ray tracing for long hair
//!   (`bake::choose`), and ray tracing whenever the hair does not grow from the skin (the skin
//!   distance then says nothing about occlusion).
//! - **Inner sphere**: only where there is skin under the hair: kept when at least half of the
//!   strand roots lie on the skin (within 1 % of its equivalent radius), else r = 0. This skip is
//!   a correction, not an approximation: the sphere would model skin that is not there.
//! - **Specular**: off when its colour is zero (exact), or when its share of the radiance on the
//!   probes below is under a tenth of the target (the share is then the claimed error).
//! - **Rotation step**: only for animated scenes.
//! - **Prefilter resolution and K**: measured on the environment itself. 64 probe shading points
//!   (tangents and views spread over the sphere, occlusion normals and heights drawn like those
//!   of a groom, the scene's rho, r and material) are shaded by the seed's method for each
//!   candidate and compared with the method's own limit: 128 shading normals and both kernels
//!   summed exactly over the texels of a 256 x 128 (diffuse) and 192 x 96 (specular) copy of the
//!   environment instead of looked up in cube maps. The error is the relative
//!   RMS over the probes. The cheapest candidate (prefilter time plus `frames` x the shading
//!   cost of K) within the target wins; its claimed image tolerance against the finest setting
//!   is twice its probe error (the finest setting's own error is smaller, so the two differ by
//!   less than the sum of both). The target is about this discretisation only: the
//!   virtual-sphere model's own error against the ray-traced reference is what
//!   `bench accuracy` measures.
//! - **Lights**: the environment's compact bright regions (`environment::lights::regions`: a
//!   sun, a window) become area lights shadowed through the frame's own strands and skin, with
//!   the seed's method on the residual map (the prefilter, K and specular are then planned on
//!   the residual). Their shadows through the strands (`shadows`): a deep shadow map per light
//!   or one traced ray per shading point and light, whichever costs less at the scene's size
//!   (the scene may choose: `shading.shadows`); the skin's shadow is traced either way. Regions of at most 0.05 sr
//!   over 8x the mean luminance carrying 1 % of the map's light are lights (the four largest);
//!   the planner turns them on where one of them carries 5 %, and claims their share as its error
//!   where it leaves them to the virtual sphere, which cannot shadow them. Where the light the
//!   virtual sphere would still shade reaches the fur the camera sees near its horizon enough
//!   for its claim (below) to exceed 5 % (`HORIZON_TARGET`), broad regions are shaded apart
//!   too (`environment::lights::BROAD`: 3x the mean, cut into pieces of at most 0.5 sr), the
//!   fewest that bring the claim to half that: their light then reaches the fur through its
//!   own strands. The scene may force lights on or off; `Plan::apply` writes the decision into
//!   the scene (`on` or `off`, and what counted as a light), so a session of the planned scene
//!   as written shades the same lights.
//! - **Light near the fur's horizon**: no decision, a claim (`grazing`): the calibrated virtual
//!   sphere passes light within ten degrees of N_O's horizon more easily than fur does, so the
//!   band errors `bench split --band` measured are weighted by where the light the sphere
//!   shades reaches the fur the camera sees.
//! - **Reference**: only when asked.
//!
//! Costs are estimates from per-unit times measured on the development machine (2 cores, see
//! the README); the prefilter's from the number of kernel terms it sums (`prefilter::terms`), so
//! that a plan, like a frame, is a function of its inputs and not of the machine's load.

use crate::accel::SkinBvh;
use crate::bake::Source;
use crate::environment::LatLong;
use crate::environment::lights::{ExtractOptions, Light, Regions, regions};
use crate::shading::lights::Technique;
use crate::environment::prefilter::{self, Params, Prefiltered};
use crate::occlusion;
use crate::environment::luminance;
use crate::sampling::{fibonacci_directions, splitmix};
use crate::scene::Scene;
use crate::shading::{self, HairPoint, Material};
use glam::Vec3;
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

pub mod cache;
pub mod grazing;

/// Seconds per unit on the development machine (2 cores, all threads busy).
pub mod cost {
    /// Skin source, per CP (0.62 s for the default 600k CPs).
    pub const SKIN_SOURCE_PER_CP: f64 = 1.0e-6;
    /// Ray-traced bake, per ray (43 s for 600k CPs x 64 rays).
    pub const BAKE_PER_RAY: f64 = 1.1e-6;
    /// Building the hair BVH, per strand segment (0.42 s for the default 540k segments).
    pub const HAIR_BVH_PER_SEGMENT: f64 = 0.8e-6;
    /// Building the calibration's hair BVH (`HairBvh::for_few_rays`), per segment: what it adds
    /// to the time (140 ms for 540k on one core, beside the closest-point queries on the other:
    /// some 70 ms more than the queries alone).
    pub const FEW_RAYS_BVH_PER_SEGMENT: f64 = 0.13e-6;
    /// A calibration ray through that BVH (about twice a bake's: skin rays cross the whole
    /// layer; 0.21 s for the default groom's 81k skin and height rays).
    pub const CALIBRATION_PER_RAY: f64 = 2.6e-6;
    /// Fitting the density (the scan and bisection of `calibrate::fit_density`) and tabulating
    /// the h_O fit for it, seconds.
    pub const DENSITY_FIT: f64 = 0.05;
    /// The prefilter, per kernel term (`prefilter::terms`): a cosine term, and a Phong term (a
    /// power of a double). Fitted to the default sky at 8/16, 16/32 and 32/64 (68-91 ms, 0.27-0.31 s
    /// and 1.53-1.58 s with both cores).
    pub const PREFILTER_DIFFUSE_TERM: f64 = 1.0e-9;
    pub const PREFILTER_SPECULAR_TERM: f64 = 10.5e-9;
    /// Shading, per tessellated vertex and shading normal (diffuse and specular lookups).
    pub const SHADE_PER_VERTEX_K: f64 = 65e-9;
    /// The same with the specular lookups skipped.
    pub const SHADE_PER_VERTEX_K_DIFFUSE: f64 = 35e-9;
    /// Rotating N_O and moving the CPs, per CP and frame.
    pub const ROTATE_PER_CP: f64 = 40e-9;
    /// Reference, per sample of a tessellated vertex (three rays through the hair).
    pub const REFERENCE_PER_SAMPLE: f64 = 3.4e-6;
    /// A light's shadow ray, per tessellated vertex and frame (`shading::lights`).
    pub const SHADOW_RAY: f64 = 1.0e-6;
    /// A deep shadow map (`shading::shadow_map`): per piece of a segment (two passes and the
    /// sort), per texel, and per lookup of a shading point (with its ray against the skin).
    pub const SHADOW_MAP_PER_PIECE: f64 = 25e-9;
    pub const SHADOW_MAP_PER_TEXEL: f64 = 2e-9;
    pub const SHADOW_MAP_LOOKUP: f64 = 0.35e-6;
}

/// What counts as a light once lights are on, unless the light near the fur's horizon calls
/// for broad ones (`lights`).
pub const LIGHTS: ExtractOptions = crate::environment::lights::COMPACT;

/// The share of the light one region must carry for the planner to turn lights on.
pub const TURN_ON_SHARE: f32 = 0.05;

/// The claimed error of the light near the fur's horizon (`grazing`) above which the planner
/// shades broad regions apart too (`environment::lights::BROAD`): issue 11's 5 % of the mean.
pub const HORIZON_TARGET: f64 = 0.05;

/// The claim the broad regions are taken to bring it under: half the target, as the claim is an
/// estimate that has fallen short of the measured error by up to half (README, "Where the
/// error falls").
pub const HORIZON_AIM: f64 = 0.5 * HORIZON_TARGET;

/// The least a broad light must lower the claim by to be worth its shadows (a tenth of a
/// point), and the broad lights together (a point) to be taken at all.
pub const HORIZON_GAIN: (f64, f64) = (0.001, 0.01);

/// The lights decision (`lights`).
pub struct Lights {
    /// The lights (empty: off).
    pub lights: Vec<Light>,
    /// The map the seed's method shades, where there are lights.
    pub residual: Option<LatLong>,
    /// The choice as the plan shows it.
    pub choice: Choice,
    /// How their shadows are found (`shadows`).
    pub technique: Technique,
    /// Which regions are lights (`Scene::light_regions` once applied).
    pub regions: Regions,
    /// The claim of the light near the fur's horizon left to the virtual sphere (`grazing`);
    /// `None` where none could be made.
    pub grazing: Option<grazing::Grazing>,
}

/// The lights decision for `frames` x `vertices` shading points, with `inner_radius` the planned
/// inner sphere.
///
/// First the scene's own regions (`Scene::light_regions`, the compact ones unless a plan said
/// more; `lights_as_written`). Where the light the virtual sphere is then left would reach the
/// fur the camera sees near its horizon enough to claim an error over `HORIZON_TARGET`
/// (`grazing`), broad regions of what the compact lights leave (`environment::lights::BROAD`)
/// are taken as well, the fewest of them (the largest shares first) whose residual's claim is
/// within `HORIZON_AIM`, each lowering it by `HORIZON_GAIN.0` at least and all together by
/// `HORIZON_GAIN.1` (else none): their light then reaches the fur through its own strands,
/// shadowed, not through the virtual sphere, whose error is in that light (`bench split`,
/// README). Not where the scene turns lights off.
pub fn lights(scene: &Scene, skin_bvh: &SkinBvh, inner_radius: f32, frames: f64, vertices: f64) -> Lights {
    let (lights, residual, choice, technique) = lights_as_written(scene, frames, vertices);
    let env = &scene.environment;
    let normals = grazing::facing_normals(&scene.hair, &scene.skin, skin_bvh, scene.view.camera.eye);
    let model = occlusion::Params { inner_radius, ..scene.occlusion };
    let claim = |residual: Option<&LatLong>| grazing::grazing(env, residual.unwrap_or(env), &normals, &model);
    let left = claim(residual.as_ref());
    let before = left.as_ref().map(|g| g.claim).filter(|&c| c > HORIZON_TARGET);
    let widen = before.is_some() && scene.lights != crate::scene::desc::LightsDesc::Off && scene.light_regions == Regions::COMPACT;
    let (Some(before), true) = (before, widen) else {
        return Lights { lights, residual, choice, technique, regions: scene.light_regions, grazing: left };
    };
    // Broad regions of what the compact lights leave (the whole map where they are off).
    let base = residual.as_ref().unwrap_or(env);
    let broad = crate::environment::lights::find(base, &crate::environment::lights::BROAD);
    // One working copy, the lights taken out one at a time (the residual of the first k).
    let mut best: Option<(usize, grazing::Grazing)> = None;
    let (mut taken, mut held) = (base.clone(), 0);
    for k in 1..=broad.len() {
        broad.take(&mut taken, k - 1);
        held = k;
        // No claim on a residual with normals that weigh (`left` had one): no light left to
        // the virtual sphere, so nothing it could get wrong.
        let g = claim(Some(&taken)).unwrap_or(grazing::Grazing { shares: [0.0; 6], shaded: 0.0, claim: 0.0 });
        // The largest shares come first: a light that gains too little ends the search.
        if g.claim > best.as_ref().map_or(before, |b| b.1.claim) - HORIZON_GAIN.0 {
            break;
        }
        let met = g.claim <= HORIZON_AIM;
        best = Some((k, g));
        if met {
            break;
        }
    }
    let Some((k, g)) = best.filter(|b| b.1.claim <= before - HORIZON_GAIN.1) else {
        return Lights { lights, residual, choice, technique, regions: scene.light_regions, grazing: left };
    };
    // The copy went one light past the best where a light gained too little.
    let r = if held == k { taken } else { broad.residual(base, k).unwrap_or(taken) };
    let added = &broad.lights()[..k];
    let share: f64 = added.iter().map(|l| f64::from(l.share)).sum();
    let found: Vec<Light> = lights.iter().chain(added).copied().collect();
    let (technique, cost, why) = shadows(scene, &found, frames, vertices);
    let compact = if lights.is_empty() { String::new() } else { format!("; the {} compact ones kept ({})", lights.len(), listed(&lights)) };
    let choice = Choice {
        effect: "lights".into(),
        decision: format!("on, {} shadowed ({})", found.len(), technique.name()),
        reason: format!(
            "{}the light near the fur's horizon calls for broad regions (3x the mean, in pieces of at most 0.5 sr): left to the virtual sphere it claims {:.1} % (light near the fur's horizon, below), {:.1} % once {} {} {:.1} % of the light ({}){compact}: {why}, the seed's method on the residual",
            if scene.lights == crate::scene::desc::LightsDesc::On { "set by the scene; " } else { "" },
            100.0 * before,
            100.0 * g.claim,
            if k == 1 { "1 broad region".to_string() } else { format!("{k} broad regions") },
            if k == 1 { "carrying" } else { "together carrying" },
            100.0 * share,
            listed(added)
        ),
        cost_seconds: cost,
        tolerance: None,
    };
    Lights { lights: found, residual: Some(r), choice, technique, regions: Regions { compact: !lights.is_empty(), broad: k }, grazing: Some(g) }
}

/// Each light's share and cone, for a reason.
fn listed(found: &[Light]) -> String {
    found.iter().map(|l| format!("{:.1} % in a {:.1}-degree cone", 100.0 * l.share, l.angular_radius().to_degrees())).collect::<Vec<_>>().join(", ")
}

/// The lights decision with the scene's own `Scene::light_regions` alone: the lights (empty:
/// off), the residual map the seed's method shades (when there are lights), the choice as the
/// plan shows it and how their shadows are found (`shadows`). `frames` x `vertices` shading
/// points.
pub fn lights_as_written(scene: &Scene, frames: f64, vertices: f64) -> (Vec<Light>, Option<LatLong>, Choice, Technique) {
    use crate::scene::desc::LightsDesc;
    let forced = scene.lights == LightsDesc::On;
    let (found, residual) = regions(&scene.environment, scene.light_regions);
    let share: f64 = found.iter().map(|l| f64::from(l.share)).sum();
    let listed = listed(&found);
    let (technique, cost, why) = shadows(scene, &found, frames, vertices);
    // Off: nothing to shade apart, and the lights found (if any) claimed as the error.
    let off = |reason: String| {
        let tolerance = (!found.is_empty()).then_some(share);
        (Vec::new(), None, Choice { effect: "lights".into(), decision: "off".into(), reason, cost_seconds: 0.0, tolerance }, Technique::Rays)
    };
    if scene.lights == LightsDesc::Off {
        return off(if found.is_empty() { "set by the scene".into() } else { format!("set by the scene; the virtual sphere lights {listed} unshadowed") });
    }
    if found.is_empty() {
        return off(if forced {
            "set by the scene, but no compact region (<= 0.05 sr, 8x the mean) carries 1 % of the light: the seed's method on the whole map".into()
        } else {
            "no compact region (<= 0.05 sr, 8x the mean) carries 5 % of the light: the seed's method on the whole map".into()
        });
    }
    if !forced && !found.iter().any(|l| l.share >= TURN_ON_SHARE) {
        return off(format!("no compact region carries 5 % of the light ({listed}): left to the virtual sphere, unshadowed"));
    }
    let choice = Choice {
        effect: "lights".into(),
        decision: format!("on, {} shadowed ({})", found.len(), technique.name()),
        reason: format!(
            "{}{} the virtual sphere cannot shadow {} {:.1} % of the light ({listed}): {why}, the seed's method on the residual",
            if forced { "set by the scene; " } else { "" },
            match (found.len(), scene.light_regions.broad) {
                (1, 0) => "1 compact region".to_string(),
                (n, 0) => format!("{n} compact regions"),
                (1, 1) => "1 broad region".to_string(),
                (n, b) if n == b => format!("{n} broad regions"),
                (n, b) => format!("{} compact and {b} broad regions", n - b),
            },
            if found.len() == 1 { "carries" } else { "carry" },
            100.0 * share
        ),
        cost_seconds: cost,
        tolerance: None,
    };
    (found, residual, choice, technique)
}

/// How the lights' shadows through the strands are found for `lights` over `frames` x
/// `vertices` shading points: the scene's choice, or the cheaper of a traced ray per point (a
/// BVH of the segments per frame) and a deep shadow map per light (its pieces and texels per
/// frame, a lookup per point); the technique, its cost and the reason.
pub fn shadows(scene: &Scene, lights: &[Light], frames: f64, vertices: f64) -> (Technique, f64, String) {
    use crate::scene::desc::ShadowsDesc;
    use crate::shading::shadow_map::{DeepShadowMap, MAX_PIECES, RESOLUTION};
    let segments = scene.hair.n_points().saturating_sub(scene.hair.n_strands()) as f64;
    let points = (vertices + scene.skin.positions.len() as f64 * f64::from(crate::shading::lights::SKIN_SHADOW_RAYS)) * lights.len() as f64;
    let rays = frames * (segments * cost::HAIR_BVH_PER_SEGMENT + points * cost::SHADOW_RAY);
    let sizes = |resolution: u32| lights.iter().map(|l| DeepShadowMap::size(&scene.hair, l.direction, resolution)).collect::<Vec<_>>();
    // The finest resolution up to `RESOLUTION` whose largest map keeps to `MAX_PIECES` (a
    // segment's pieces beyond its first grow with the resolution); none where even one piece
    // per segment is too many.
    let mut resolution = RESOLUTION;
    let mut size = sizes(resolution);
    let most = size.iter().map(|s| s.1).max().unwrap_or(0) as f64;
    if most > MAX_PIECES as f64 {
        let room = 0.95 * (MAX_PIECES as f64 - segments) / (most - segments).max(1.0);
        resolution = (f64::from(RESOLUTION) * room).floor().clamp(0.0, f64::from(RESOLUTION)) as u32;
        size = sizes(resolution.max(1));
        // The linear model undercounts where segments' pieces round up: a tenth coarser at a
        // time until the map fits.
        while resolution >= 16 && size.iter().any(|s| s.1 > MAX_PIECES) {
            resolution = resolution * 9 / 10;
            size = sizes(resolution.max(1));
        }
    }
    let fits = resolution >= 16 && size.iter().all(|s| s.1 <= MAX_PIECES);
    let maps = frames * (size.iter().map(|&(texels, pieces)| texels as f64 * cost::SHADOW_MAP_PER_TEXEL + pieces as f64 * cost::SHADOW_MAP_PER_PIECE).sum::<f64>() + points * cost::SHADOW_MAP_LOOKUP);
    let maps_named = format!("a deep shadow map of the strands per light ({resolution} texels across)");
    let too_large = format!("the strands are too long across the light for a deep shadow map of at most {MAX_PIECES} pieces");
    match scene.shadows {
        ShadowsDesc::Rays => (Technique::Rays, rays, "set by the scene: a traced shadow ray per point and light".into()),
        ShadowsDesc::Maps if fits => (Technique::Maps { resolution }, maps, format!("set by the scene: {maps_named}")),
        ShadowsDesc::Maps => (Technique::Rays, rays, format!("maps set by the scene, but {too_large}: a traced shadow ray per point and light")),
        ShadowsDesc::Auto if !fits => (Technique::Rays, rays, format!("a traced shadow ray per point and light ({too_large})")),
        ShadowsDesc::Auto if maps < rays => (Technique::Maps { resolution }, maps, format!("{maps_named}, est. {maps:.2} s against {rays:.2} s for a traced ray per point")),
        ShadowsDesc::Auto => (Technique::Rays, rays, format!("a traced shadow ray per point and light, est. {rays:.2} s against {maps:.2} s for {maps_named}")),
    }
}

/// The default target: a per-point relative RMS of 25 % on the probes. Image differences are
/// smaller, since pixels mix strands and skin (on the default scene K = 8 is 19 % on the probes
/// and adds about 10 % to the image's error against the reference; `bench accuracy`).
pub const DEFAULT_TARGET_ERROR: f64 = 0.25;

/// What the planner is asked for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Request {
    /// Largest relative RMS error of the prefilter and K discretisation, > 0.
    pub target_error: f64,
    /// Whether the reference renderer is wanted.
    pub reference: bool,
    /// Samples per point of the reference.
    pub reference_samples: u32,
    /// Calibrate the model against traced rays where the scene calls for it (off: the seed's
    /// model as it stands, to compare).
    pub calibrate: bool,
}

impl Default for Request {
    fn default() -> Self {
        Request { target_error: DEFAULT_TARGET_ERROR, reference: false, reference_samples: 64, calibrate: true }
    }
}

/// One decision of a plan.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Choice {
    pub effect: String,
    pub decision: String,
    pub reason: String,
    /// Estimated seconds the decision costs (for the whole shot).
    pub cost_seconds: f64,
    /// For an approximation or a skip of something present: the largest relative RMS change of
    /// the image it claims against the effect fully on (None: exact, or a correction); for the
    /// sources and the light near the fur's horizon, which no setting removes, the relative
    /// mean error over hair pixels it expects against the reference, an estimate.
    pub tolerance: Option<f64>,
}

/// A plan: the decisions, and the settings that carry them out.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Plan {
    pub choices: Vec<Choice>,
    #[serde(skip)]
    pub source: Source,
    pub inner_radius: f32,
    pub specular: bool,
    pub rotation: bool,
    pub normals: u32,
    pub diffuse_map_size: usize,
    pub specular_map_size: usize,
    pub reference: bool,
    pub target_error: f64,
    /// The probe error of the chosen prefilter and K.
    pub estimated_error: f64,
    /// Whether the environment half came from a plan cache (its prefilter then cost nothing).
    pub cached: bool,
    /// The occlusion half on its own (its choices are the first of `choices`).
    #[serde(skip)]
    pub occlusion: OcclusionPlan,
    /// The shadowed lights (empty: the seed's method alone on the whole environment); the
    /// prefilter is then the residual map's.
    #[serde(skip)]
    pub lights: Vec<Light>,
    /// Which regions are lights (`Scene::light_regions` once applied).
    #[serde(skip)]
    pub regions: Regions,
    /// Their share of the environment's light, in [0, 1].
    pub light_share: f64,
    /// How their shadows through the strands are found.
    #[serde(skip)]
    pub shadows: Technique,
}

impl Plan {
    /// Applies the plan's settings to a scene (what `render` and `bake` then use).
    pub fn apply(&self, scene: &mut Scene) {
        scene.occlusion.inner_radius = self.inner_radius;
        if !self.specular {
            scene.material.specular = Vec3::ZERO;
        }
        scene.material.normals = self.normals;
        scene.prefilter.diffuse_size = self.diffuse_map_size;
        scene.prefilter.specular_size = self.specular_map_size;
        scene.lights = if self.lights.is_empty() { crate::scene::desc::LightsDesc::Off } else { crate::scene::desc::LightsDesc::On };
        scene.light_regions = self.regions;
        if !self.lights.is_empty() {
            scene.shadows = match self.shadows {
                Technique::Rays => crate::scene::desc::ShadowsDesc::Rays,
                Technique::Maps { .. } => crate::scene::desc::ShadowsDesc::Maps,
            };
        }
    }

    /// The plan's decisions on one line.
    pub fn line(&self) -> String {
        self.choices.iter().map(|c| format!("{} {}", c.effect, c.decision)).collect::<Vec<_>>().join("; ")
    }

    /// The plan as a Markdown table.
    pub fn table(&self) -> String {
        let mut out = String::from("| effect | decision | reason | est. cost | claimed error |\n|---|---|---|---|---|\n");
        for c in &self.choices {
            let tol = c.tolerance.map_or_else(|| if c.decision == NOT_ESTIMATED { NOT_ESTIMATED.to_string() } else { "exact".to_string() }, |t| format!("{:.2} %", 100.0 * t));
            out.push_str(&format!("| {} | {} | {} | {} | {} |\n", c.effect, c.decision, c.reason, seconds(c.cost_seconds), tol));
        }
        out
    }
}

fn seconds(s: f64) -> String {
    if s < 1e-3 { "< 1 ms".into() } else if s < 1.0 { format!("{:.0} ms", s * 1e3) } else { format!("{s:.1} s") }
}

/// A shading point of the probe set.
struct Probe {
    point: HairPoint,
}

/// 64 probes: tangents on a Fibonacci sphere, views and occluders from hashes; heights in
/// [0.2, 0.95] (inside the fur layer), occlusion normals within 60 degrees of the view's
/// hemisphere side (fur seen from outside).
fn probes() -> Vec<Probe> {
    let n = 64;
    let dirs = fibonacci_directions(n);
    (0..n as usize)
        .map(|i| {
            let h = |k: u64| (splitmix(i as u64 * 7919 + k) >> 11) as f32 / (1u64 << 53) as f32;
            let unit = |a: f32, b: f32| {
                let z = 1.0 - 2.0 * a;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = std::f32::consts::TAU * b;
                Vec3::new(r * phi.cos(), r * phi.sin(), z)
            };
            let view = unit(h(1), h(2));
            let n_o = (view + 0.8 * unit(h(3), h(4))).normalize_or(view);
            Probe { point: HairPoint { tangent: dirs[i], view, n_o, h_o: 0.2 + 0.75 * h(5), phase: std::f32::consts::TAU * h(6) } }
        })
        .collect()
}

/// A texel of a quadrature copy of the environment.
struct Texel {
    dir: Vec3,
    /// Radiance times solid angle.
    radiance: Vec3,
    solid_angle: f32,
}

/// The texels of a lat-long copy of the environment, row by row (`y * width + x`, as
/// `LatLong`'s), so that a kernel that vanishes outside a cone visits only the texels that can
/// fall inside it.
struct Quadrature {
    width: usize,
    height: usize,
    rotation: f32,
    texels: Vec<Texel>,
    /// The same texels by component (x, y, z, r, g, b radiance times solid angle, solid
    /// angle), for the lane sums of `phong_mean`.
    columns: [Vec<f32>; 7],
}

/// Texels `Quadrature::phong_mean` sums at once, each lane a running sum of its own.
const LANES: usize = 8;

/// `c^p` for the specular kernel: by repeated squaring for a whole exponent in [1, 256] (within
/// p/2 f32 ulps of `powf`, under 2e-5), else `powf`.
#[derive(Clone, Copy)]
enum Power {
    Whole(u32),
    Real(f32),
}

impl Power {
    fn of(exponent: f32) -> Power {
        if exponent.fract() == 0.0 && (1.0..=256.0).contains(&exponent) { Power::Whole(exponent as u32) } else { Power::Real(exponent) }
    }

    /// `c[l]^p` where `c[l] > cutoff`, else 0, lane by lane (the lanes compile to vector
    /// instructions for the whole exponent).
    #[inline(always)]
    fn kernel(self, c: [f32; LANES], cutoff: f32) -> [f32; LANES] {
        let mut k = match self {
            Power::Whole(e) => {
                let (mut out, mut base, mut e) = ([1.0f32; LANES], c, e);
                loop {
                    if e & 1 != 0 {
                        for l in 0..LANES {
                            out[l] *= base[l];
                        }
                    }
                    e >>= 1;
                    if e == 0 {
                        break out;
                    }
                    for l in 0..LANES {
                        base[l] *= base[l];
                    }
                }
            }
            Power::Real(p) => c.map(|c| c.max(0.0).powf(p)),
        };
        for l in 0..LANES {
            if !(c[l] > cutoff) {
                k[l] = 0.0;
            }
        }
        k
    }
}

impl Quadrature {
    fn new(env: &LatLong) -> Self {
        let texels = (0..env.height)
            .flat_map(|y| (0..env.width).map(move |x| (x, y)))
            .map(|(x, y)| {
                let solid_angle = env.texel_solid_angle(y);
                Texel { dir: env.texel_direction(x, y), radiance: env.texels[y * env.width + x] * solid_angle, solid_angle }
            })
            .collect::<Vec<Texel>>();
        let column = |f: fn(&Texel) -> f32| texels.iter().map(f).collect::<Vec<f32>>();
        let columns = [
            column(|t| t.dir.x),
            column(|t| t.dir.y),
            column(|t| t.dir.z),
            column(|t| t.radiance.x),
            column(|t| t.radiance.y),
            column(|t| t.radiance.z),
            column(|t| t.solid_angle),
        ];
        Quadrature { width: env.width, height: env.height, rotation: env.rotation, texels, columns }
    }

    /// `sum L k(r.w) dw / sum k(r.w) dw` with the Phong kernel `k(c) = c^p` for `c > cutoff`
    /// (0 beyond): the environment seen through the specular kernel around unit `r`,
    /// normalised by the discrete kernel sum as the prefilter is (0 where `k` is 0 everywhere).
    ///
    /// Only the texels of `environment::cone_spans` (the cone `c > cutoff`) are visited, `LANES`
    /// at a time into as many f32 running sums, added at the end: the sum over all texels, in a
    /// fixed order (so deterministic), to f32 rounding (checked against f64 in the tests).
    fn phong_mean(&self, r: Vec3, cutoff: f32, power: Power) -> Vec3 {
        let [x, y, z, red, green, blue, omega] = &self.columns;
        let mut acc = [[0.0f32; LANES]; 4];
        let mut add = |range: std::ops::Range<usize>| {
            let lanes = |v: &[f32], i: usize| -> [f32; LANES] { std::array::from_fn(|l| v.get(i + l).copied().filter(|_| i + l < range.end).unwrap_or(0.0)) };
            let mut i = range.start;
            while i < range.end {
                // A whole run of lanes from slices the compiler sees the length of; the tail
                // padded with texels of zero direction, which the cutoff (> 0) drops.
                let (cx, cy, cz, lr, lg, lb, lw) = if i + LANES <= range.end {
                    let at = |v: &[f32]| -> [f32; LANES] { v[i..i + LANES].try_into().expect("LANES texels") };
                    (at(x), at(y), at(z), at(red), at(green), at(blue), at(omega))
                } else {
                    (lanes(x, i), lanes(y, i), lanes(z, i), lanes(red, i), lanes(green, i), lanes(blue, i), lanes(omega, i))
                };
                let c: [f32; LANES] = std::array::from_fn(|l| r.x * cx[l] + r.y * cy[l] + r.z * cz[l]);
                let k = power.kernel(c, cutoff);
                for l in 0..LANES {
                    acc[0][l] += lr[l] * k[l];
                    acc[1][l] += lg[l] * k[l];
                    acc[2][l] += lb[l] * k[l];
                    acc[3][l] += lw[l] * k[l];
                }
                i += LANES;
            }
        };
        crate::environment::cone_spans(self.width, self.height, self.rotation, r.as_dvec3(), f64::from(cutoff), &mut add);
        let [sr, sg, sb, weight] = acc.map(|a| a.iter().map(|&v| f64::from(v)).sum::<f64>());
        if weight > 0.0 { (glam::DVec3::new(sr, sg, sb) / weight).as_vec3() } else { Vec3::ZERO }
    }

    /// The cosine kernel's mean `sum L max(0, n_k.w) dw / sum max(0, n_k.w) dw` for the
    /// `N = CONVERGED_NORMALS` normals
    /// `n_k = cos a_k u + sin a_k w`, `a_k = 2 pi k / N` (`u`, `w` orthonormal), all at once.
    ///
    /// A texel at azimuth `phi` about `u x w` (x = u.w_texel, y = w.w_texel) has
    /// `n_k . w = x cos a_k + y sin a_k`, positive for `phi` within a quarter turn of `a_k`. As
    /// a quarter turn is `N / 4` steps of the normals, that set is exactly the sectors
    /// `[a_j, a_j+1)` for `j` in `k - N/4 .. k + N/4`; so each texel adds `L x`, `L y`, `x dw`
    /// and `y dw` to its sector (one pass over the map, in f64), and each normal sums half of
    /// the sectors: the same sums as texel by texel, in another order, for N times less work.
    /// (A texel that rounding puts in the neighbouring sector lies within an ulp of the
    /// boundary, where its term is zero to that precision.)
    fn cosine_means_around(&self, u: Vec3, w: Vec3) -> Vec<Vec3> {
        const N: usize = CONVERGED_NORMALS;
        let step = std::f32::consts::TAU / N as f32;
        let mut sectors = vec![(glam::DVec3::ZERO, glam::DVec3::ZERO, 0.0f64, 0.0f64); N];
        // The first quadrant's sector boundaries, (cos a_j, sin a_j) for j = 0..N/4.
        let bounds: Vec<(f32, f32)> = (0..N / 4).map(|j| (step * j as f32).sin_cos()).map(|(s, c)| (c, s)).collect();
        for t in &self.texels {
            let (x, y) = (u.dot(t.dir), w.dot(t.dir));
            let j = sector(x, y, &bounds);
            let (l, a) = (t.radiance.as_dvec3(), f64::from(t.solid_angle));
            let s = &mut sectors[j];
            s.0 += l * f64::from(x);
            s.1 += l * f64::from(y);
            s.2 += a * f64::from(x);
            s.3 += a * f64::from(y);
        }
        (0..N)
            .map(|k| {
                let a = step * k as f32;
                let (c, s) = (f64::from(a.cos()), f64::from(a.sin()));
                let (mut lx, mut ly, mut ax, mut ay) = (glam::DVec3::ZERO, glam::DVec3::ZERO, 0.0, 0.0);
                for j in k + 3 * N / 4..k + 5 * N / 4 {
                    let sector = &sectors[j % N];
                    lx += sector.0;
                    ly += sector.1;
                    ax += sector.2;
                    ay += sector.3;
                }
                let weight = c * ax + s * ay;
                if weight > 0.0 { ((c * lx + s * ly) / weight).as_vec3() } else { Vec3::ZERO }
            })
            .collect()
    }
}

/// Shading normals of the converged method.
const CONVERGED_NORMALS: usize = 128;

/// The sector `j` of `N = 4 bounds.len()` equal sectors `[a_j, a_j+1)`, `a_j = 2 pi j / N`,
/// holding the azimuth `atan2(y, x)` of `(x, y)` (the origin in sector 0), where `bounds` holds
/// `(cos a_j, sin a_j)` for the first quadrant's `j`. The point is turned by whole quarter turns
/// into the first quadrant (exactly: swaps and negations), then its sector found by bisection
/// on the sign of `cross(bound_j, p)`: a few products instead of an `atan2`.
fn sector(x: f32, y: f32, bounds: &[(f32, f32)]) -> usize {
    let q = bounds.len();
    let (quadrant, px, py) = if x > 0.0 && y >= 0.0 {
        (0, x, y)
    } else if x <= 0.0 && y > 0.0 {
        (1, y, -x)
    } else if x < 0.0 && y <= 0.0 {
        (2, -x, -y)
    } else if x >= 0.0 && y < 0.0 {
        (3, -y, x)
    } else {
        return 0;
    };
    // The last j in 0..q whose bound is at or before p (bound 0 always is: py >= 0).
    let (mut lo, mut hi) = (0, q);
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        let (c, s) = bounds[mid];
        if c * py - s * px >= 0.0 { lo = mid } else { hi = mid }
    }
    quadrant * q + lo
}

/// The seed's method in its limit at each probe (diffuse and specular apart): `CONVERGED_NORMALS`
/// shading normals, visibility at each lobe centre as in `shading`, and the two kernels summed
/// exactly over the texels of `diffuse_env` and `specular_env` (normalised by the discrete
/// kernel sum, as the prefilter is) instead of looked up in cube maps.
fn converged(diffuse_env: &LatLong, specular_env: &LatLong, material: &Material, occlusion: &occlusion::Params, exponent: f32, probes: &[Probe]) -> Vec<(Vec3, Vec3)> {
    let dt = Quadrature::new(diffuse_env);
    let st = Quadrature::new(specular_env);
    let cutoff = 1e-7f32.powf(1.0 / exponent.max(1e-3));
    let want_specular = material.specular != Vec3::ZERO;
    let power = Power::of(exponent);
    probes
        .par_iter()
        .map(|p| {
            let t = p.point.tangent.normalize_or(Vec3::Z);
            let v = p.point.view.normalize_or(Vec3::Z);
            let v_t = v.dot(t);
            let v_perp = v - v_t * t;
            let v_perp_len = v_perp.length();
            let u = if v_perp_len > 1e-6 { v_perp / v_perp_len } else { t.any_orthonormal_vector() };
            let w = t.cross(u);
            let o = occlusion.occluder(p.point.n_o, p.point.h_o);
            let (mut diffuse, mut specular) = (Vec3::ZERO, Vec3::ZERO);
            let cosine_means = dt.cosine_means_around(u, w);
            for (k, &cosine_mean) in cosine_means.iter().enumerate() {
                let a = std::f32::consts::TAU * k as f32 / CONVERGED_NORMALS as f32;
                let n = a.cos() * u + a.sin() * w;
                let vis = o.visibility(n);
                if vis > 0.0 {
                    diffuse += vis * cosine_mean;
                }
                if want_specular {
                    let r = -v_t * t + v_perp_len * n;
                    let vis = o.visibility(r);
                    if vis > 0.0 {
                        specular += vis * st.phong_mean(r, cutoff, power);
                    }
                }
            }
            let inv = 1.0 / CONVERGED_NORMALS as f32;
            (material.diffuse * diffuse * inv, material.specular * specular * inv)
        })
        .collect()
}

/// Relative RMS of `values` against `exact` totals (luminance).
fn relative_rms(values: &[Vec3], exact: &[Vec3]) -> f64 {
    let n = exact.len().max(1) as f64;
    let mean = exact.iter().map(|&e| f64::from(luminance(e))).sum::<f64>() / n;
    let mse = values.iter().zip(exact).map(|(&v, &e)| (f64::from(luminance(v)) - f64::from(luminance(e))).powi(2)).sum::<f64>() / n;
    if mean > 0.0 { mse.sqrt() / mean } else { 0.0 }
}

/// Candidate shading normal counts and prefilter sizes, cheapest first.
const KS: [u32; 7] = [1, 2, 4, 8, 16, 32, 64];
const SIZES: [(usize, usize); 4] = [(8, 16), (16, 32), (32, 64), (64, 128)];

/// The error a source claims: the largest relative mean error over hair pixels against the
/// traced reference that `hairbake bench split` measured for it (20,000 and 60,000 strands;
/// the built-in sky without its sun, Grace and Pisa), rounded up. Calibrated, both sources were
/// within 2.3 % (claimed: 5 %); uncalibrated, the skin source was 14-50 % dark and the
/// ray-traced bake 17-21 % (the accuracy ladder). A sun adds the lobe-centre error on top,
/// which no source removes (issue 16).
pub fn source_error(source: Source, calibrated: bool) -> f64 {
    match (source, calibrated) {
        (_, true) => 0.05,
        (Source::Skin, false) => 0.55,
        (_, false) => 0.25,
    }
}

/// The occlusion half of a plan (all a bake needs): the source and the inner sphere.
#[derive(Clone, Debug, PartialEq)]
pub struct OcclusionPlan {
    pub source: Source,
    pub inner_radius: f32,
    /// Calibrate the model against traced rays (`bake::calibrate`).
    pub calibrate: bool,
    pub choices: Vec<Choice>,
}

/// Plans the occlusion source and the inner sphere of `scene` (cheap: one closest-point query
/// per strand root).
pub fn occlusion(scene: &Scene) -> OcclusionPlan {
    occlusion_with_skin(scene, &SkinBvh::new(&scene.skin))
}

/// `occlusion`, with `skin_bvh` the BVH of the scene's skin.
pub fn occlusion_with_skin(scene: &Scene, skin_bvh: &SkinBvh) -> OcclusionPlan {
    occlusion_with(scene, skin_bvh, true)
}

/// `occlusion`, with the calibration asked for or not (off: the seed's model as it stands).
fn occlusion_with(scene: &Scene, bvh: &SkinBvh, asked: bool) -> OcclusionPlan {
    let mut choices = Vec::new();
    let n_cp = scene.hair.n_points() as f64;
    // Skin under the hair: roots within 1 % of the skin's equivalent radius.
    let area: f64 = (0..scene.skin.triangles.len()).map(|t| f64::from(scene.skin.area(t))).sum();
    let radius = (area / (4.0 * std::f64::consts::PI)).sqrt() as f32;
    let n_strands = scene.hair.n_strands();
    let on_skin = (0..n_strands)
        .into_par_iter()
        .filter(|&s| {
            let root = scene.hair.strand(s)[0];
            bvh.within(root, 0.01 * radius.max(1e-6))
        })
        .count();
    let rooted = n_strands > 0 && on_skin * 2 >= n_strands;
    let rooted_pct = if n_strands > 0 { 100.0 * on_skin as f64 / n_strands as f64 } else { 0.0 };
    let auto = crate::bake::choose(crate::bake::Source::Auto, &scene.hair, &scene.skin);
    let (source, reason) = if rooted {
        (auto.source, auto.reason)
    } else {
        (Source::Raytrace, format!("only {rooted_pct:.0} % of the roots are on the skin: the distance to it says nothing about occlusion"))
    };
    let rays = 64.0;
    let possible = n_strands > 0 && area > 0.0;
    let calibrate = possible && asked;
    choices.push(Choice {
        effect: "occlusion source".into(),
        // `source` is resolved: skin or ray tracing.
        decision: if source == Source::Skin { "nearest skin point".into() } else { "ray-traced (64 rays per CP)".into() },
        reason,
        cost_seconds: if source == Source::Skin { n_cp * cost::SKIN_SOURCE_PER_CP } else { n_cp * rays * cost::BAKE_PER_RAY },
        tolerance: Some(source_error(source, calibrate)),
    });
    let r_scene = scene.occlusion.inner_radius;
    let inner_radius = if rooted { r_scene } else { 0.0 };
    choices.push(Choice {
        effect: "inner sphere (skin)".into(),
        decision: if inner_radius > 0.0 { format!("on, r = {inner_radius}") } else { "off".into() },
        reason: if r_scene == 0.0 {
            "the scene sets r = 0".into()
        } else if rooted {
            format!("{rooted_pct:.0} % of the roots are on the skin")
        } else {
            format!("only {rooted_pct:.0} % of the roots are on the skin: no skin under the hair to model")
        },
        cost_seconds: 0.0,
        tolerance: None,
    });
    // Calibration: wherever hair meets skin, the skin's visibility is traced, the density fitted
    // to the traced first moment (`bake::calibrate::fit_density`), and the skin source's heights
    // traced too (`calibrate`, decided above).
    let segments = scene.hair.n_points().saturating_sub(n_strands) as f64;
    let skin_rays = (scene.skin.positions.len() as f64) * f64::from(crate::bake::calibrate::SKIN_VERTEX_RAYS);
    let height_rays = if source == Source::Skin {
        (crate::bake::calibrate::HEIGHT_CPS.min(scene.hair.n_points()) as f64) * f64::from(crate::bake::calibrate::HEIGHT_RAYS)
    } else {
        0.0
    };
    // The ray-traced bake builds the hair BVH anyway (and traces the skin's rays through it);
    // the skin source builds the calibration's own.
    let (bvh, per_ray) = if source == Source::Skin { (segments * cost::FEW_RAYS_BVH_PER_SEGMENT, cost::CALIBRATION_PER_RAY) } else { (0.0, cost::BAKE_PER_RAY) };
    choices.push(Choice {
        effect: "calibration".into(),
        decision: if !calibrate {
            "off".into()
        } else if source == Source::Skin {
            "skin visibility, density and skin-source heights, traced".into()
        } else {
            "skin visibility and density, traced".into()
        },
        reason: if calibrate {
            format!(
                "rho and r alone set the skin's visibility, how the model leans{}: measured on {} rays",
                if source == Source::Skin { " and the heights' scale" } else { "" },
                (skin_rays + height_rays) as u64
            )
        } else if possible {
            "not asked for (the seed's model as it stands)".into()
        } else {
            "no hair or no skin".into()
        },
        cost_seconds: if calibrate { (skin_rays + height_rays) * per_ray + bvh + cost::DENSITY_FIT } else { 0.0 },
        tolerance: None,
    });
    OcclusionPlan { source, inner_radius, calibrate, choices }
}

/// The tessellated hair vertices of one frame of `scene` (the points the shading costs count).
pub fn shading_points(scene: &Scene) -> f64 {
    (scene.hair.n_points().saturating_sub(scene.hair.n_strands()) * scene.view.tessellation as usize + scene.hair.n_strands()) as f64
}

/// What the environment half of a plan reads: the environment, the shading inputs, the scene's
/// fixed settings, the size of the shot and the target. Nothing else, so that its result can be
/// kept under `key` (`cache`).
pub struct EnvironmentInputs<'a> {
    pub environment: &'a LatLong,
    pub material: Material,
    /// rho and the planned inner sphere.
    pub occlusion: occlusion::Params,
    /// The exponent, and the sizes when the scene fixes them.
    pub prefilter: Params,
    pub fixed: crate::scene::Fixed,
    /// Frames of the shot and tessellated vertices per frame (the shading cost a K weighs).
    pub frames: f64,
    pub vertices: f64,
    pub target_error: f64,
    /// Whether shadowed lights shade beside the seed's method (`environment` is then the
    /// residual): their glints keep the specular on.
    pub lights: bool,
}

impl<'a> EnvironmentInputs<'a> {
    /// The inputs of `scene` planned with inner sphere `inner_radius` for `request`.
    pub fn of(scene: &'a Scene, inner_radius: f32, request: &Request) -> Self {
        EnvironmentInputs {
            environment: &scene.environment,
            material: scene.material,
            occlusion: occlusion::Params { rho: scene.occlusion.rho, inner_radius },
            prefilter: scene.prefilter,
            fixed: scene.fixed,
            frames: scene.motion.as_ref().map_or(1, |m| m.n_frames()) as f64,
            vertices: shading_points(scene),
            target_error: request.target_error,
            lights: false,
        }
    }

    /// A BLAKE3 hash of every input (the environment's texels bit for bit), with the cache
    /// format's version and a hash of the planner's sources at build time (`build.rs`): equal
    /// keys, equal environment plans, whatever build made the entry.
    pub fn key(&self) -> cache::Key {
        let mut h = blake3::Hasher::new();
        let env = self.environment;
        // `Debug` prints every field, and f32/f64 in the shortest form that reads back exactly.
        let head = format!(
            "hairbake environment plan v{} sources {}\n{:?}\n{:?}\n{:?}\n{:?}\n{:?} {:?} {:?} lights {:?}\n{}x{} rotation {:?}\n",
            cache::VERSION,
            env!("HAIRBAKE_PLANNER_SOURCES"),
            self.material,
            self.occlusion,
            self.prefilter,
            self.fixed,
            self.frames,
            self.vertices,
            self.target_error,
            self.lights,
            env.width,
            env.height,
            env.rotation
        );
        h.update(head.as_bytes());
        let mut buf = Vec::with_capacity(12 * 4096);
        for chunk in env.texels.chunks(4096) {
            buf.clear();
            for t in chunk {
                for c in t.to_array() {
                    buf.extend_from_slice(&c.to_le_bytes());
                }
            }
            h.update(&buf);
        }
        *h.finalize().as_bytes()
    }
}

/// A prefilter setting and K tried on the probes, with its error.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trial {
    pub normals: u32,
    pub sizes: (usize, usize),
    pub error: f64,
}

/// The environment half of a plan: what the probes measured and the prefilter sizes and K it
/// chose. A function of its `EnvironmentInputs` alone (times aside, which are the first run's).
#[derive(Clone, Debug, PartialEq)]
pub struct EnvironmentPlan {
    /// Seconds the probes' converged sums took.
    pub probe_seconds: f64,
    /// The specular share of the radiance on the probes, in [0, 1].
    pub specular_share: f64,
    pub specular: bool,
    /// The setting chosen.
    pub chosen: Trial,
    /// The chosen prefilter's estimated seconds (`cost::PREFILTER_*_TERM`).
    pub prefilter_seconds: f64,
    /// Every setting tried, in order.
    pub evaluated: Vec<Trial>,
}

/// Plans `scene`. Returns the plan and the prefiltered environment it chose (reuse it: it is
/// what `pipeline::prefilter` would compute for the planned scene).
pub fn plan(scene: &Scene, request: &Request) -> (Plan, Prefiltered) {
    plan_with(scene, request, &cache::None)
}

/// `plan`, with the environment half taken from `cache` when it holds one for the same inputs
/// (and put there when not). The result is the same either way, `Plan::cached` aside.
pub fn plan_with(scene: &Scene, request: &Request, cache: &dyn cache::Cache) -> (Plan, Prefiltered) {
    plan_with_skin(scene, &SkinBvh::new(&scene.skin), request, cache)
}

/// `plan_with`, with `skin_bvh` the BVH of the scene's skin.
pub fn plan_with_skin(scene: &Scene, skin_bvh: &SkinBvh, request: &Request, cache: &dyn cache::Cache) -> (Plan, Prefiltered) {
    let mut choices = Vec::new();
    let n_cp = scene.hair.n_points() as f64;
    let occ = occlusion_with(scene, skin_bvh, request.calibrate);
    let (source, inner_radius) = (occ.source, occ.inner_radius);
    choices.extend(occ.choices.iter().cloned());

    let mut inputs = EnvironmentInputs::of(scene, inner_radius, request);
    let Lights { lights, residual, choice: light_choice, technique: shadows, regions, grazing: left } = self::lights(scene, skin_bvh, inner_radius, inputs.frames, inputs.vertices);
    if let Some(residual) = &residual {
        inputs.environment = residual;
        inputs.lights = true;
    }
    // No key (a hash of every texel) where nothing is cached.
    let key = if cache.enabled() { inputs.key() } else { [0; 32] };
    let (env_plan, env, cached) = match cache.get(&key) {
        Some((p, e)) => (p, e, true),
        None => {
            let (p, e) = plan_environment(&inputs);
            cache.put(&key, &p, &e);
            (p, e, false)
        }
    };
    let (frames, vertices) = (inputs.frames, inputs.vertices);
    let EnvironmentPlan { probe_seconds, specular_share: spec_share, specular, chosen, prefilter_seconds, ref evaluated } = env_plan;
    let has_specular = scene.material.specular != Vec3::ZERO;
    let met = chosen.error <= request.target_error;
    let shade_cost = frames * vertices * f64::from(chosen.normals) * if specular { cost::SHADE_PER_VERTEX_K } else { cost::SHADE_PER_VERTEX_K_DIFFUSE };
    choices.push(Choice {
        effect: "specular".into(),
        decision: if specular { "on".into() } else { "off".into() },
        reason: if !has_specular {
            "its colour is zero".into()
        } else if specular && spec_share < 0.1 * request.target_error {
            format!("the lights' glints (the residual's share on the probes is only {:.2} %)", 100.0 * spec_share)
        } else if specular {
            format!("{:.1} % of the radiance on the probes", 100.0 * spec_share)
        } else {
            format!("only {:.2} % of the radiance on the probes (under a tenth of the target)", 100.0 * spec_share)
        },
        cost_seconds: if specular { frames * vertices * f64::from(chosen.normals) * (cost::SHADE_PER_VERTEX_K - cost::SHADE_PER_VERTEX_K_DIFFUSE) } else { 0.0 },
        tolerance: if has_specular && !specular { Some(spec_share) } else { None },
    });
    choices.push(Choice {
        effect: "environment prefilter".into(),
        decision: format!("maps {}/{}", chosen.sizes.0, chosen.sizes.1),
        reason: format!(
            "{} the target {:.1} % with K = {} on 64 probes (error {:.2} %; probes took {}{})",
            if scene.fixed.maps { "set by the scene;" } else if met { "cheapest setting within" } else { "the finest setting tried; does not meet" },
            100.0 * request.target_error,
            chosen.normals,
            100.0 * chosen.error,
            seconds(probe_seconds),
            if cached { ", reused from the plan cache" } else { "" }
        ),
        cost_seconds: if cached { 0.0 } else { prefilter_seconds },
        tolerance: Some(2.0 * chosen.error),
    });
    choices.push(Choice {
        effect: "shading normals".into(),
        decision: format!("K = {}", chosen.normals),
        reason: {
            let coarser: Vec<String> = evaluated
                .iter()
                .filter(|e| e.sizes == chosen.sizes && e.normals < chosen.normals)
                .map(|e| format!("K = {}: {:.1} %", e.normals, 100.0 * e.error))
                .collect();
            if scene.fixed.normals {
                format!("set by the scene (error {:.2} %)", 100.0 * chosen.error)
            } else if coarser.is_empty() {
                format!("the fewest that meet the target ({:.2} %)", 100.0 * chosen.error)
            } else {
                format!("fewer miss the target ({})", coarser.join(", "))
            }
        },
        cost_seconds: shade_cost,
        tolerance: Some(2.0 * chosen.error),
    });

    choices.push(light_choice);
    choices.push(grazing_choice(left));

    // Rotation.
    let rotation = scene.motion.is_some();
    choices.push(Choice {
        effect: "rotation step".into(),
        decision: if rotation { "on".into() } else { "off".into() },
        reason: if rotation { format!("the skin moves over {frames} frames: N_O is rotated with it, h_O kept") } else { "a still: nothing moves".into() },
        cost_seconds: if rotation { frames * n_cp * cost::ROTATE_PER_CP } else { 0.0 },
        tolerance: None,
    });
    choices.push(Choice {
        effect: "reference".into(),
        decision: if request.reference { format!("on, {} samples per point", request.reference_samples) } else { "off".into() },
        reason: if request.reference { "asked for".into() } else { "not asked for (it is the measuring stick, not the method)".into() },
        cost_seconds: if request.reference { frames * vertices * f64::from(request.reference_samples) * cost::REFERENCE_PER_SAMPLE } else { 0.0 },
        tolerance: None,
    });
    let plan = Plan {
        choices,
        source,
        inner_radius,
        specular,
        rotation,
        normals: chosen.normals,
        diffuse_map_size: chosen.sizes.0,
        specular_map_size: chosen.sizes.1,
        reference: request.reference,
        target_error: request.target_error,
        estimated_error: chosen.error,
        cached,
        occlusion: occ,
        light_share: lights.iter().map(|l| f64::from(l.share)).sum(),
        lights,
        regions,
        shadows,
    };
    (plan, env)
}

/// The decision of a claim the planner could not make (its table says so, not "exact").
const NOT_ESTIMATED: &str = "not estimated";

/// The claim for light near the horizon of the fur the camera sees (`grazing`, as `lights`
/// found it for the map the virtual sphere shades): what the virtual sphere does not model,
/// whatever the source.
fn grazing_choice(found: Option<grazing::Grazing>) -> Choice {
    let effect = "light near the fur's horizon".to_string();
    match found {
        Some(g) => {
            let pct = |b: usize| 100.0 * grazing::BANDS[b].2;
            Choice {
                effect,
                decision: "left to the virtual sphere".into(),
                reason: format!(
                    "{:.0} % of what the light the virtual sphere shades gives the fur facing the camera arrives within 10 degrees of its horizon (about the skin normals at its roots), where the model passes more light than fur does (measured by band: {:.0} % too bright from 10 degrees below it, {:.0} % from 10 above); {:.0} % of the light is shaded by the virtual sphere",
                    100.0 * g.near_horizon(),
                    pct(1),
                    pct(2),
                    100.0 * g.shaded
                ),
                cost_seconds: 0.0,
                tolerance: Some(g.claim),
            }
        }
        None => Choice { effect, decision: NOT_ESTIMATED.into(), reason: "no skin facing the camera under the hair, or no light reaching it: nothing to estimate".into(), cost_seconds: 0.0, tolerance: None },
    }
}

/// The environment half: probes against the exact model integral, the specular decision, and
/// the cheapest prefilter sizes and K within the target.
pub fn plan_environment(inputs: &EnvironmentInputs) -> (EnvironmentPlan, Prefiltered) {
    let t = Instant::now();
    let probes = probes();
    let exponent = inputs.prefilter.exponent;
    let occlusion = inputs.occlusion;
    let diffuse_env = prefilter::downsample(inputs.environment, 256);
    let specular_env = prefilter::downsample(inputs.environment, 192);
    let exact = converged(&diffuse_env, &specular_env, &inputs.material, &occlusion, exponent, &probes);
    let exact_total: Vec<Vec3> = exact.iter().map(|(d, s)| *d + *s).collect();
    let probe_seconds = t.elapsed().as_secs_f64();

    // Specular.
    let has_specular = inputs.material.specular != Vec3::ZERO;
    let specular_share = {
        let total: f64 = exact_total.iter().map(|&e| f64::from(luminance(e))).sum();
        let spec: f64 = exact.iter().map(|(_, s)| f64::from(luminance(*s))).sum();
        if total > 0.0 { spec / total } else { 0.0 }
    };
    // The lights' glints are not in the residual's share: with lights the specular stays on.
    let specular = has_specular && (specular_share >= 0.1 * inputs.target_error || inputs.lights);
    let material = Material { specular: if specular { inputs.material.specular } else { Vec3::ZERO }, ..inputs.material };
    let exact_planned: Vec<Vec3> = exact.iter().map(|(d, s)| if specular { *d + *s } else { *d }).collect();

    // Prefilter sizes and K, cheapest total first.
    let per_k = if specular { cost::SHADE_PER_VERTEX_K } else { cost::SHADE_PER_VERTEX_K_DIFFUSE };
    let shading = |k: u32| inputs.frames * inputs.vertices * f64::from(k) * per_k;
    // (trial, its total cost, its prefilter's seconds)
    let mut best: Option<((Trial, f64, f64), Prefiltered)> = None;
    let mut evaluated: Vec<Trial> = Vec::new();
    let scene_sizes = [(inputs.prefilter.diffuse_size, inputs.prefilter.specular_size)];
    let scene_k = [inputs.material.normals];
    let sizes_list: &[(usize, usize)] = if inputs.fixed.maps { &scene_sizes } else { &SIZES };
    let ks: &[u32] = if inputs.fixed.normals { &scene_k } else { &KS };
    for &sizes in sizes_list {
        let params = Params { diffuse_size: sizes.0, specular_size: sizes.1, exponent };
        let env = prefilter::prefilter(inputs.environment, params);
        // Estimated, not measured: a plan is a function of its inputs (a measured time would make
        // the choice of the sizes tried, and so possibly of the plan, depend on the machine's load).
        let (diffuse_terms, specular_terms) = prefilter::terms(inputs.environment.width, params);
        let prefilter_cost = diffuse_terms * cost::PREFILTER_DIFFUSE_TERM + specular_terms * cost::PREFILTER_SPECULAR_TERM;
        let mut found = None;
        for &k in ks {
            let m = Material { normals: k, ..material };
            let values: Vec<Vec3> = probes.iter().map(|p| shading::shade_hair(&env, &m, &occlusion, &p.point).total()).collect();
            let trial = Trial { normals: k, sizes, error: relative_rms(&values, &exact_planned) };
            evaluated.push(trial);
            if trial.error <= inputs.target_error {
                found = Some((trial, prefilter_cost + shading(k), prefilter_cost));
                break;
            }
        }
        let better = match (&found, &best) {
            (Some(c), Some((b, _))) => c.1 < b.1,
            (Some(_), None) => true,
            _ => false,
        };
        if better {
            best = found.map(|c| (c, env));
        } else if best.is_none() && sizes == sizes_list[sizes_list.len() - 1] {
            // Nothing meets the target: the finest setting evaluated.
            let error = evaluated.last().map_or(f64::INFINITY, |e| e.error);
            let k = ks[ks.len() - 1];
            best = Some(((Trial { normals: k, sizes, error }, prefilter_cost + shading(k), prefilter_cost), env));
        }
        // A lower bound on the next size's total: its prefilter (about 5x this one's: four
        // times the texels, a wider working copy; estimated as well) and the smallest K that came within 1.5x of
        // the target here (finer maps shave the error a little; they do not replace normals).
        // Stop when even that costs more than the best plan so far.
        if let Some((b, _)) = &best {
            let k_lo = evaluated
                .iter()
                .filter(|e| e.sizes == sizes && e.error <= 1.5 * inputs.target_error)
                .map(|e| e.normals)
                .min()
                .unwrap_or(ks[ks.len() - 1]);
            if prefilter_cost * 5.0 + shading(k_lo) >= b.1 {
                break;
            }
        }
    }
    let ((chosen, _, prefilter_seconds), env) = best.expect("the finest candidate is always evaluated or something met the target");
    (EnvironmentPlan { probe_seconds, specular_share, specular, chosen, prefilter_seconds, evaluated }, env)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sum `Quadrature::phong_mean` stands for, over every texel, in f64.
    fn full_sum(q: &Quadrature, r: Vec3, kernel: impl Fn(f64) -> f64) -> glam::DVec3 {
        let (mut sum, mut weight) = (glam::DVec3::ZERO, 0.0f64);
        for t in &q.texels {
            let k = kernel(f64::from(r.dot(t.dir)));
            sum += t.radiance.as_dvec3() * k;
            weight += f64::from(t.solid_angle) * k;
        }
        if weight > 0.0 { sum / weight } else { glam::DVec3::ZERO }
    }

    #[test]
    fn culled_lane_sums_of_the_phong_kernel_are_the_full_sums() {
        // A rough, rotated map with odd sizes, so that rows, wraps, poles and runs shorter than
        // the lanes all come up; whole and fractional exponents.
        for (w, h, rotation) in [(256, 128, 0.0f32), (37, 19, 1.3), (192, 96, -2.9), (3, 2, 0.4)] {
            let mut env = LatLong::from_fn(w, h, |d| Vec3::new(1.0 + d.x, 2.0 + d.y * d.z, 1.5 - d.z).abs() + Vec3::splat(0.01));
            env.rotation = rotation;
            for (i, t) in env.texels.iter_mut().enumerate() {
                *t *= 1.0 + (splitmix(i as u64) >> 40) as f32 / (1u64 << 24) as f32;
            }
            let q = Quadrature::new(&env);
            let mut dirs = fibonacci_directions(300);
            dirs.extend([Vec3::Z, -Vec3::Z, Vec3::X, -Vec3::Y, Vec3::new(1e-4, 0.0, 1.0).normalize()]);
            for exponent in [1.0f32, 10.0, 40.0, 60.0, 400.0, 10.5] {
                let cutoff = 1e-7f32.powf(1.0 / exponent);
                let phong = |c: f64| if c > f64::from(cutoff) { c.powf(f64::from(exponent)) } else { 0.0 };
                for &r in &dirs {
                    let (got, expect) = (q.phong_mean(r, cutoff, Power::of(exponent)).as_dvec3(), full_sum(&q, r, phong));
                    // Within f32 rounding: p/2 ulps of the power, and the lanes' sums of up to
                    // 16k terms (the old scalar f32 sum was off by as much).
                    let tolerance = (3e-5 + 1.2e-7 * f64::from(exponent) / 2.0) * expect.max_element();
                    assert!((got - expect).abs().max_element() <= tolerance, "{w}x{h}, exponent {exponent}, r {r}: {got} against {expect}");
                }
            }
        }
    }

    #[test]
    fn sectors_are_those_of_the_azimuth() {
        let n = CONVERGED_NORMALS;
        let step = std::f32::consts::TAU / n as f32;
        let bounds: Vec<(f32, f32)> = (0..n / 4).map(|j| (step * j as f32).sin_cos()).map(|(s, c)| (c, s)).collect();
        let mut checked = 0;
        for i in 0..20_000u64 {
            let h = |k: u64| (splitmix(i * 13 + k) >> 40) as f32 / (1u64 << 24) as f32;
            let (x, y) = (2.0 * h(1) - 1.0, 2.0 * h(2) - 1.0);
            let by_atan = (((y.atan2(x) / step).floor() as i64).rem_euclid(n as i64)) as usize;
            let got = sector(x, y, &bounds);
            // The two may differ only within rounding of a boundary.
            let phi = f64::from(y).atan2(f64::from(x)).rem_euclid(std::f64::consts::TAU);
            let off = (phi / f64::from(step) - (phi / f64::from(step)).round()).abs();
            assert!(got == by_atan || off < 1e-5, "({x}, {y}): {got} against {by_atan}");
            checked += usize::from(got == by_atan);
        }
        assert!(checked > 19_990);
        // The axes and the origin.
        for (x, y, j) in [(1.0, 0.0, 0), (0.0, 1.0, n / 4), (-1.0, 0.0, n / 2), (0.0, -1.0, 3 * n / 4), (0.0, 0.0, 0), (1.0, -1e-30, n - 1)] {
            assert_eq!(sector(x, y, &bounds), j, "({x}, {y})");
        }
    }

    #[test]
    fn the_cosine_means_around_a_circle_are_the_full_sums() {
        // Every normal of the circle against the full sum over the texels, on rough rotated maps,
        // for frames in general position and along the axes (texels on sector boundaries).
        for (w, h, rotation) in [(256, 128, 0.0f32), (37, 19, 1.3), (64, 32, -2.9)] {
            let mut env = LatLong::from_fn(w, h, |d| Vec3::new(1.0 + d.x, 2.0 + d.y * d.z, 1.5 - d.z).abs() + Vec3::splat(0.01));
            env.rotation = rotation;
            for (i, t) in env.texels.iter_mut().enumerate() {
                *t *= 1.0 + 4.0 * (splitmix(i as u64) >> 40) as f32 / (1u64 << 24) as f32;
            }
            let q = Quadrature::new(&env);
            let mut tangents = fibonacci_directions(12);
            tangents.extend([Vec3::Z, Vec3::X, -Vec3::Y]);
            for t in tangents {
                let u = t.any_orthonormal_vector();
                let v = t.cross(u);
                let means = q.cosine_means_around(u, v);
                assert_eq!(means.len(), CONVERGED_NORMALS);
                for (k, got) in means.iter().enumerate() {
                    let a = std::f32::consts::TAU * k as f32 / CONVERGED_NORMALS as f32;
                    let n = a.cos() * u + a.sin() * v;
                    // In f64 (the f32 sum of `full_sum` is itself off by up to 1e-4 on 32k texels).
                    let (mut sum, mut weight) = (glam::DVec3::ZERO, 0.0f64);
                    for texel in &q.texels {
                        let c = f64::from(n.dot(texel.dir));
                        if c > 0.0 {
                            sum += texel.radiance.as_dvec3() * c;
                            weight += f64::from(texel.solid_angle) * c;
                        }
                    }
                    let expect = (sum / weight).as_vec3();
                    assert!((*got - expect).abs().max_element() <= 2e-6 * expect.max_element(), "{w}x{h}, t {t}, k {k}: {got} vs {expect}");
                }
            }
        }
    }
}
