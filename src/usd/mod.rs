//! USD in: a groom's `BasisCurves` prim and a skin's `Mesh` prim read from `.usda`, `.usdc` or
//! `.usdz` through the `openusd` crate (a Rust-native USD reader), in world space.
//!
//! What is read:
//! - **Curves.** `curveVertexCounts`, `points` (float or double), the prim's `type`, `basis` and
//!   `wrap`, and `widths` (constant, uniform, varying or vertex). Hairbake's strands are
//!   Catmull-Rom splines through their points, so each curve becomes points on it:
//!   - `linear`: its vertices (the spline through them bends a little where the polyline kinks);
//!   - `catmullRom`: its vertices when `pinned`; `nonperiodic` drops the first and last, which
//!     only steer the end tangents;
//!   - `bspline`: the curve at its knots, `(P[i-1] + 4 P[i] + P[i+1]) / 6` (pinned: with the
//!     ends mirrored, `2 P[0] - P[1]`);
//!   - `bezier`: each segment at t = 0, 1/3, 2/3, and the last point.
//!
//!   Vertex widths go through the same weights as the points; varying widths sit on the
//!   segments' ends, linear between; a curve without widths takes the scene's `width`.
//!   `periodic` curves and the `hermite` basis are refused.
//! - **Meshes.** `points`, `faceVertexCounts` and `faceVertexIndices` (faces fanned into
//!   triangles), and `normals` where authored per vertex (else the smooth normals hairbake
//!   computes for an OBJ).
//! - **Transforms.** The prim's and its ancestors' `xformOpOrder` (translate, scale, rotations,
//!   orient, transform, `!invert!`, `!resetXformStack!`), applied in f64; widths scale by the
//!   cube root of the transform's determinant, normals by its inverse transpose.
//! - **Time.** Values at the given time code, or the default where none is given (the first
//!   time sample where there is no default): `frames` lists a prim's sample times, so that a
//!   time-sampled skin plays like an OBJ sequence.
//!
//! Refused with an error naming the file and the prim: a prim that is missing or of another
//! type, counts that do not add up, indices out of range, points that are not finite, and any
//! composition that pulls in other layers (sublayers, references, payloads: flatten the stage
//! first, `usdcat --flatten`), so that a scene never reads files it did not name.

use crate::skin::Mesh;
use crate::strands::Hair;
use glam::{DMat3, DMat4, DVec3, Vec3};
use openusd::gf::Vec3f;
use openusd::schemas::geom::{BasisCurves, CurveBasis, CurveType, CurveWrap, Curves, Imageable, Interpolation, PointBased, Xformable};
use openusd::sdf::{self, Value};
use openusd::usd::{self, Attribute, Prim, SchemaBase, SchemaKind, Stage, TimeCode};
use std::path::Path;

pub mod layer;

/// Why a USD prim could not be read: the file as the scene names it, the prim, the reason.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{file}: {prim}: {message}")]
pub struct UsdError {
    pub file: String,
    pub prim: String,
    pub message: String,
}

/// An open stage and the names errors use.
struct Opened {
    stage: Stage,
    file: String,
    prim: String,
}

impl Opened {
    fn err(&self, message: impl Into<String>) -> UsdError {
        UsdError { file: self.file.clone(), prim: self.prim.clone(), message: message.into() }
    }
}

/// Runs `f` on the stage at `path` (named `file` in errors) for prim `prim`. The reader's own
/// panics (it has `todo!()`s for some old `.usdc` versions) become errors.
fn with_stage<T>(path: &Path, file: &str, prim: &str, f: impl FnOnce(&Opened) -> Result<T, UsdError>) -> Result<T, UsdError> {
    let fail = |message: String| UsdError { file: file.into(), prim: prim.into(), message };
    if !prim.starts_with('/') || sdf::path(prim).is_err() {
        return Err(fail("not an absolute prim path (e.g. /Groom/Fur)".into()));
    }
    let path = path.to_str().ok_or_else(|| fail("the file's path is not UTF-8".into()))?.to_string();
    let run = std::panic::AssertUnwindSafe(|| -> Result<T, UsdError> {
        let stage = usd::Stage::builder().interpolation_type(usd::InterpolationType::Held).open(&path).map_err(|e| fail(format!("cannot open: {e:#}")))?;
        let opened = Opened { stage, file: file.into(), prim: prim.into() };
        let out = f(&opened)?;
        let layers = opened.stage.layer_identifiers();
        if layers.len() > 1 {
            return Err(opened.err(format!("composition pulls in {} other layers ({}): flatten the stage first (usdcat --flatten)", layers.len() - 1, layers[1..].join(", "))));
        }
        Ok(out)
    });
    match std::panic::catch_unwind(run) {
        Ok(result) => result,
        Err(panic) => {
            let what = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "unknown".into());
            Err(fail(format!("the USD reader failed on this file ({what}): an unsupported USD version?")))
        }
    }
}

/// Any prim seen as `Xformable` (the crate's own `Xform` accepts only `Xform` prims).
struct AnyXformable(Prim);

impl SchemaBase for AnyXformable {
    const KIND: SchemaKind = SchemaKind::ConcreteTyped;
    fn prim(&self) -> &Prim {
        &self.0
    }
}
impl Imageable for AnyXformable {}
impl Xformable for AnyXformable {}

/// The prim's local-to-world transform at `time` (column vectors), its ancestors' included.
fn to_world(o: &Opened, time: TimeCode) -> Result<DMat4, UsdError> {
    let mut m = DMat4::IDENTITY;
    let mut at = sdf::path(&o.prim).ok();
    while let Some(p) = at {
        if p.is_abs_root() {
            break;
        }
        let x = AnyXformable(o.stage.prim(p.clone()));
        let local = x.local_to_parent_transform(time).map_err(|e| o.err(format!("its transform at {p}: {e:#}")))?;
        // USD's row-major matrices act on row vectors: the same array read as columns is the
        // column-vector matrix.
        m = DMat4::from_cols_array(&local.0) * m;
        if x.resets_xform_stack().map_err(|e| o.err(format!("{e:#}")))? {
            break;
        }
        at = p.parent();
    }
    if !m.is_finite() {
        return Err(o.err("its transform is not finite"));
    }
    Ok(m)
}

/// The time `time`, or for `None` the default value's (the first time sample where the
/// attribute has no default).
fn time_of(attr: &Attribute, time: Option<f64>) -> Result<Option<TimeCode>, anyhow::Error> {
    Ok(match time {
        Some(t) => Some(TimeCode::new(t)),
        None if attr.get::<Value>()?.is_some() => None,
        None => attr.time_sample_times()?.first().map(|&t| TimeCode::new(t)),
    })
}

fn read_value(o: &Opened, attr: &Attribute, name: &str, time: Option<f64>) -> Result<Option<Value>, UsdError> {
    let t = time_of(attr, time).map_err(|e| o.err(format!("{name}: {e:#}")))?;
    attr.get_at::<Value>(t).map_err(|e| o.err(format!("{name}: {e:#}")))
}

fn points_of(o: &Opened, attr: &Attribute, time: Option<f64>) -> Result<Vec<DVec3>, UsdError> {
    let Some(v) = read_value(o, attr, "points", time)? else { return Err(o.err("has no points")) };
    let points: Vec<Vec3f> = v.cast().map_err(|e| o.err(format!("points: {e:#}")))?;
    let out: Vec<DVec3> = points.iter().map(|p| DVec3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))).collect();
    if let Some(i) = out.iter().position(|p| !p.is_finite()) {
        return Err(o.err(format!("point {i} is not finite: {:?}", points[i])));
    }
    Ok(out)
}

fn ints_of(o: &Opened, attr: &Attribute, name: &str, time: Option<f64>) -> Result<Option<Vec<i32>>, UsdError> {
    match read_value(o, attr, name, time)? {
        None => Ok(None),
        Some(Value::IntVec(v)) => Ok(Some(v)),
        Some(other) => Err(o.err(format!("{name}: expected int[], got {}", <&'static str>::from(&other)))),
    }
}

fn floats_of(o: &Opened, attr: &Attribute, name: &str, time: Option<f64>) -> Result<Option<Vec<f32>>, UsdError> {
    match read_value(o, attr, name, time)? {
        None => Ok(None),
        Some(v) => v.cast::<Vec<f32>>().map(Some).map_err(|e| o.err(format!("{name}: {e:#}"))),
    }
}

fn world_points(m: &DMat4, points: &[DVec3]) -> Vec<Vec3> {
    points.iter().map(|&p| m.transform_point3(p).as_vec3()).collect()
}

/// How a curve's points (and vertex widths) become points on it: per output point, the
/// weighted CVs (index, weight).
fn resample(basis: Option<CurveBasis>, wrap: CurveWrap, n: usize) -> Result<Vec<Vec<(usize, f64)>>, String> {
    let one = |i: usize| vec![(i, 1.0)];
    match basis {
        None => Ok((0..n).map(one).collect()),
        Some(CurveBasis::CatmullRom) => match wrap {
            CurveWrap::Pinned => Ok((0..n).map(one).collect()),
            _ if n < 4 => Err(format!("a nonperiodic Catmull-Rom curve of {n} vertices (it needs 4)")),
            _ => Ok((1..n - 1).map(one).collect()),
        },
        Some(CurveBasis::Bspline) => {
            // The uniform cubic B-spline at its knots; pinned mirrors the ends.
            let knot = |i: usize| -> Vec<(usize, f64)> {
                let (a, b) = (i.checked_sub(1), (i + 1 < n).then_some(i + 1));
                match (a, b) {
                    (Some(a), Some(b)) => vec![(a, 1.0 / 6.0), (i, 4.0 / 6.0), (b, 1.0 / 6.0)],
                    // P[-1] = 2 P[0] - P[1]: (2P0 - P1 + 4P0 + P1) / 6 = P0.
                    _ => one(i),
                }
            };
            match wrap {
                CurveWrap::Pinned => Ok((0..n).map(knot).collect()),
                _ if n < 4 => Err(format!("a nonperiodic B-spline of {n} vertices (it needs 4)")),
                _ => Ok((1..n - 1).map(knot).collect()),
            }
        }
        Some(CurveBasis::Bezier) => {
            if n < 4 || (n - 1) % 3 != 0 {
                return Err(format!("a cubic Bezier curve of {n} vertices (it needs 3k + 1, k >= 1)"));
            }
            let mut out = Vec::new();
            for s in 0..(n - 1) / 3 {
                for t in [0.0, 1.0 / 3.0, 2.0 / 3.0] {
                    let u = 1.0 - t;
                    out.push((0..4).map(|k| (3 * s + k, [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t][k])).collect());
                }
            }
            out.push(one(n - 1));
            Ok(out)
        }
        Some(CurveBasis::Hermite) => Err("the hermite basis is not read".into()),
    }
}

/// The `BasisCurves` prim of `o`, its basis (`None` for linear curves) and its wrap; periodic
/// curves refused.
fn curves_of(o: &Opened) -> Result<(BasisCurves, Option<CurveBasis>, CurveWrap), UsdError> {
    let curves = match BasisCurves::get(&o.stage, o.prim.as_str()).map_err(|e| o.err(format!("{e:#}")))? {
        Some(c) => c,
        None => return Err(not_of_type(o, "BasisCurves")),
    };
    let kind: CurveType = curves.type_attr().get().map_err(|e| o.err(format!("type: {e:#}")))?.unwrap_or_default();
    let basis: CurveBasis = curves.basis_attr().get().map_err(|e| o.err(format!("basis: {e:#}")))?.unwrap_or_default();
    let wrap: CurveWrap = curves.wrap_attr().get().map_err(|e| o.err(format!("wrap: {e:#}")))?.unwrap_or_default();
    if wrap == CurveWrap::Periodic {
        return Err(o.err("periodic curves are not strands (their wrap is periodic)"));
    }
    Ok((curves, (kind == CurveType::Cubic).then_some(basis), wrap))
}

/// The `BasisCurves` prim `prim` of the USD file at `path` (named `file` in errors) at `time`,
/// as strands in world space; `width` for curves without widths; at most `max_points` points.
pub fn read_curves(path: &Path, file: &str, prim: &str, time: Option<f64>, width: f32, max_points: u64) -> Result<Hair, UsdError> {
    with_stage(path, file, prim, |o| {
        let (curves, basis, wrap) = curves_of(o)?;
        let counts = ints_of(o, &curves.curve_vertex_counts_attr(), "curveVertexCounts", time)?.ok_or_else(|| o.err("has no curveVertexCounts"))?;
        let points = points_of(o, &curves.points_attr(), time)?;
        if let Some(i) = counts.iter().position(|&c| c < 2) {
            return Err(o.err(format!("curve {i} has {} vertices (a strand needs 2)", counts[i])));
        }
        let total: u64 = counts.iter().map(|&c| c as u64).sum();
        if total != points.len() as u64 {
            return Err(o.err(format!("curveVertexCounts add up to {total} but there are {} points", points.len())));
        }
        if total > max_points {
            return Err(o.err(format!("{total} points, more than the limit of {max_points}")));
        }
        let widths_attr = curves.widths_attr();
        let widths = floats_of(o, &widths_attr, "widths", time)?;
        let interpolation: Interpolation = widths_attr.get_metadata::<Interpolation>("interpolation").map_err(|e| o.err(format!("widths: {e:#}")))?.unwrap_or(Interpolation::Vertex);
        let m = to_world(o, time.map_or(TimeCode::EARLIEST, TimeCode::new))?;
        let width_scale = m.determinant().abs().cbrt();
        let world = world_points(&m, &points);
        // Per curve: its first vertex and, for varying widths, its first segment end.
        let mut hair = Hair { starts: vec![0], ..Default::default() };
        let (mut first, mut first_end) = (0usize, 0usize);
        let mut plans = Vec::with_capacity(counts.len());
        for (i, &c) in counts.iter().enumerate() {
            let weights = resample(basis, wrap, c as usize).map_err(|m| o.err(format!("curve {i}: {m}")))?;
            plans.push(weights);
        }
        let ends: usize = plans.iter().zip(&counts).map(|(w, &c)| segment_ends(basis, c as usize, w.len())).sum();
        if let Some(w) = &widths {
            let expect = match interpolation {
                Interpolation::Constant => 1,
                Interpolation::Uniform => counts.len(),
                Interpolation::Varying | Interpolation::FaceVarying => ends,
                Interpolation::Vertex => points.len(),
            };
            if w.len() != expect {
                return Err(o.err(format!("{} widths for {:?} interpolation, which needs {expect}", w.len(), interpolation)));
            }
            if let Some(i) = w.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(o.err(format!("width {i} is {}: expected a finite value >= 0", w[i])));
            }
        }
        for (i, (weights, &c)) in plans.iter().zip(&counts).enumerate() {
            let n_ends = segment_ends(basis, c as usize, weights.len());
            for (k, wk) in weights.iter().enumerate() {
                let p: DVec3 = wk.iter().map(|&(j, w)| world[first + j].as_dvec3() * w).sum();
                // Varying: the segment ends are the points kept, or for a Bezier curve every
                // third one, with its thirds between linear.
                let along = |values: &[f32]| -> f64 {
                    let (a, t) = if basis == Some(CurveBasis::Bezier) { (k / 3, (k % 3) as f64 / 3.0) } else { (k, 0.0) };
                    let b = (a + 1).min(n_ends - 1);
                    f64::from(values[first_end + a]) * (1.0 - t) + f64::from(values[first_end + b]) * t
                };
                let w = match (&widths, interpolation) {
                    (None, _) => f64::from(width),
                    (Some(v), Interpolation::Constant) => f64::from(v[0]) * width_scale,
                    (Some(v), Interpolation::Uniform) => f64::from(v[i]) * width_scale,
                    (Some(v), Interpolation::Varying | Interpolation::FaceVarying) => along(v) * width_scale,
                    (Some(v), Interpolation::Vertex) => wk.iter().map(|&(j, w)| f64::from(v[first + j]) * w).sum::<f64>() * width_scale,
                };
                hair.points.push(p.as_vec3());
                hair.widths.push(w.max(0.0) as f32);
            }
            hair.starts.push(hair.points.len() as u32);
            first += c as usize;
            first_end += n_ends;
        }
        if let Some(i) = hair.points.iter().position(|p| !p.is_finite()) {
            return Err(o.err(format!("point {i} is not finite in world space")));
        }
        Ok(hair)
    })
}

/// A curve's segment ends (the count varying values take): linear n; cubic nonperiodic
/// Catmull-Rom and B-spline n - 2 and pinned n (the points `resample` keeps); Bezier
/// (n - 1) / 3 + 1.
fn segment_ends(basis: Option<CurveBasis>, n: usize, resampled: usize) -> usize {
    match basis {
        Some(CurveBasis::Bezier) => (n - 1) / 3 + 1,
        _ => resampled,
    }
}

fn not_of_type(o: &Opened, expected: &str) -> UsdError {
    let found = o.stage.prim(o.prim.as_str());
    match found.is_valid() {
        Ok(true) => {
            let ty = found.type_name().ok().flatten().map(|t| t.as_str().to_string()).unwrap_or_else(|| "no type".into());
            o.err(format!("is a {ty}, not a {expected}"))
        }
        _ => o.err("no such prim"),
    }
}

/// The `Mesh` prim `prim` of the USD file at `path` (named `file` in errors) at `time`, in
/// world space, faces fanned into triangles.
pub fn read_mesh(path: &Path, file: &str, prim: &str, time: Option<f64>) -> Result<Mesh, UsdError> {
    with_stage(path, file, prim, |o| {
        let mesh = match openusd::schemas::geom::Mesh::get(&o.stage, prim).map_err(|e| o.err(format!("{e:#}")))? {
            Some(m) => m,
            None => return Err(not_of_type(o, "Mesh")),
        };
        let points = points_of(o, &mesh.points_attr(), time)?;
        let counts = ints_of(o, &mesh.face_vertex_counts_attr(), "faceVertexCounts", time)?.ok_or_else(|| o.err("has no faceVertexCounts"))?;
        let indices = ints_of(o, &mesh.face_vertex_indices_attr(), "faceVertexIndices", time)?.ok_or_else(|| o.err("has no faceVertexIndices"))?;
        let total: i64 = counts.iter().map(|&c| i64::from(c)).sum();
        if counts.iter().any(|&c| c < 0) || total != indices.len() as i64 {
            return Err(o.err(format!("faceVertexCounts add up to {total} but there are {} faceVertexIndices", indices.len())));
        }
        if let Some(i) = indices.iter().position(|&v| v < 0 || v as usize >= points.len()) {
            return Err(o.err(format!("faceVertexIndices[{i}] = {} is not one of its {} points", indices[i], points.len())));
        }
        let mut triangles = Vec::new();
        let mut at = 0usize;
        for (f, &c) in counts.iter().enumerate() {
            let face = &indices[at..at + c as usize];
            if c < 3 {
                return Err(o.err(format!("face {f} has {c} vertices")));
            }
            for k in 1..face.len() - 1 {
                triangles.push([face[0] as u32, face[k] as u32, face[k + 1] as u32]);
            }
            at += c as usize;
        }
        let m = to_world(o, time.map_or(TimeCode::EARLIEST, TimeCode::new))?;
        let positions = world_points(&m, &points);
        let mut out = Mesh::new(positions, triangles).map_err(|e| o.err(e.to_string()))?;
        // Authored per-vertex normals replace the computed ones.
        let normals_attr = mesh.normals_attr();
        let interpolation: Interpolation = normals_attr.get_metadata::<Interpolation>("interpolation").map_err(|e| o.err(format!("normals: {e:#}")))?.unwrap_or(Interpolation::Vertex);
        if let Some(v) = read_value(o, &normals_attr, "normals", time)? {
            let normals: Vec<Vec3f> = v.cast().map_err(|e| o.err(format!("normals: {e:#}")))?;
            if matches!(interpolation, Interpolation::Vertex | Interpolation::Varying) && normals.len() == points.len() {
                let inverse_transpose = DMat3::from_mat4(m).inverse().transpose();
                for (slot, n) in out.normals.iter_mut().zip(&normals) {
                    let w = inverse_transpose * DVec3::new(f64::from(n.x), f64::from(n.y), f64::from(n.z));
                    if w.is_finite() && w.length() > 0.0 {
                        *slot = w.normalize().as_vec3();
                    }
                }
            }
        }
        Ok(out)
    })
}

/// For each vertex of the `BasisCurves` prim `prim` (in its order), the index of the strand
/// point `read_curves` made of it: its own where a curve keeps one point per vertex, the
/// nearest kept one for the end vertices a nonperiodic Catmull-Rom curve or B-spline drops. So
/// a per-point value of the strands (a bake's N_O and h_O) becomes a vertex primvar of the prim.
pub fn vertex_map(path: &Path, file: &str, prim: &str) -> Result<Vec<u32>, UsdError> {
    with_stage(path, file, prim, |o| {
        let (curves, basis, wrap) = curves_of(o)?;
        let counts = ints_of(o, &curves.curve_vertex_counts_attr(), "curveVertexCounts", None)?.ok_or_else(|| o.err("has no curveVertexCounts"))?;
        let mut out = Vec::new();
        let mut first = 0u32;
        for (i, &c) in counts.iter().enumerate() {
            let n = c.max(0) as usize;
            let kept = resample(basis, wrap, n).map_err(|m| o.err(format!("curve {i}: {m}")))?.len();
            let dropped = usize::from(kept < n);
            out.extend((0..n).map(|v| first + v.saturating_sub(dropped).min(kept.saturating_sub(1)) as u32));
            first += kept as u32;
        }
        Ok(out)
    })
}

/// The time samples of the `points` of prim `prim` (sorted; empty for a prim without them).
pub fn frames(path: &Path, file: &str, prim: &str) -> Result<Vec<f64>, UsdError> {
    with_stage(path, file, prim, |o| {
        let p = o.stage.prim(prim);
        if !p.is_valid().unwrap_or(false) {
            return Err(o.err("no such prim"));
        }
        p.attribute("points").time_sample_times().map_err(|e| o.err(format!("points: {e:#}")))
    })
}
