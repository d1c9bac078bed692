//! The seed's animation rule: "compute h_O and N_O values for only one representative frame, and
//! then keep the former fixed while rotating the latter based on the skin deformation at each
//! frame".
//!
//! Each strand is bound once, at the rest pose, to the skin triangle nearest its root (triangle
//! index and barycentric coordinates). A triangle's local frame is orthonormal:
//! - normal `n`: the unit geometric normal (the blend of its vertex normals if it has no area);
//! - tangent `t`: its longest edge with the normal component removed (any unit vector orthogonal
//!   to `n` if that vanishes), so thin triangles, whose short edges are noise, stay stable;
//! - bitangent `b = n x t`.
//!
//! At frame f the strand moves rigidly with its root: `p_f = root_f + R_f (p_rest - root_rest)`,
//! `R_f = F_f F_rest^T` for the frames F as matrices of columns (t, b, n). N_O follows the same
//! rotations: `N_O(f) = R_f R_b^T N_O(b)` for attributes baked at frame b; h_O is unchanged. Where
//! a frame equals the bake frame's bit for bit, N_O is left exactly as baked.
//!
//! A `Shot` holds attributes baked at one frame and poses them for any other (`Shot::pose`); it
//! never modifies the bake, and rotations are always from the bake frame, never accumulated.

use crate::accel::SkinBvh;
use crate::bake::Attributes;
use crate::skin::Mesh;
use crate::skin::deform::SkinMotion;
use crate::strands::Hair;
use glam::{Mat3, Vec3};
use rayon::prelude::*;
use std::borrow::Cow;
use std::time::{Duration, Instant};

/// Where each strand's root sits on the rest skin.
#[derive(Clone, Debug, PartialEq)]
pub struct Binding {
    /// Per strand: the triangle under the root and the root's barycentric coordinates in it.
    pub roots: Vec<(u32, Vec3)>,
}

/// Binds every strand to the rest skin (whose BVH is `bvh`) by the closest point to its root.
/// Strands without CPs bind to triangle 0.
pub fn bind(hair: &Hair, bvh: &SkinBvh) -> Binding {
    let roots = (0..hair.n_strands())
        .into_par_iter()
        .map(|s| {
            hair.strand(s)
                .first()
                .and_then(|&root| bvh.closest_point(root, f32::INFINITY))
                .map(|hit| (hit.triangle, hit.bary))
                .unwrap_or((0, Vec3::new(1.0, 0.0, 0.0)))
        })
        .collect();
    Binding { roots }
}

/// The orthonormal local frame (columns tangent, bitangent, normal) of triangle `t`.
pub fn triangle_frame(mesh: &Mesh, t: usize) -> Mat3 {
    let [a, b, c] = mesh.corners(t);
    let cross = (b - a).cross(c - a);
    let n = cross.try_normalize().unwrap_or_else(|| {
        let [na, nb, nc] = mesh.triangles[t].map(|i| mesh.normals[i as usize]);
        (na + nb + nc).normalize_or(Vec3::Z)
    });
    let edges = [b - a, c - b, a - c];
    let longest = edges.iter().copied().max_by(|x, y| x.length_squared().total_cmp(&y.length_squared())).unwrap();
    let tangent = (longest - longest.dot(n) * n).try_normalize().unwrap_or_else(|| n.any_orthonormal_vector());
    Mat3::from_cols(tangent, n.cross(tangent), n)
}

/// The motion of every strand between two skin poses: per strand, the rotation and the root
/// positions at both poses.
#[derive(Clone, Debug)]
pub struct StrandMotion {
    rotation: Vec<Option<Mat3>>,
    from_root: Vec<Vec3>,
    to_root: Vec<Vec3>,
}

impl StrandMotion {
    /// The motion taking each bound strand from pose `from` to pose `to` (same topology).
    pub fn between(binding: &Binding, from: &Mesh, to: &Mesh) -> Self {
        let per: Vec<(Option<Mat3>, Vec3, Vec3)> = binding
            .roots
            .par_iter()
            .map(|&(t, bary)| {
                let t = t as usize;
                let (fa, fb) = (triangle_frame(from, t), triangle_frame(to, t));
                // Bit-identical frames: no rotation at all, so N_O stays exactly as baked.
                let r = if fa == fb { None } else { Some(fb * fa.transpose()) };
                (r, from.point(t, bary), to.point(t, bary))
            })
            .collect();
        StrandMotion {
            rotation: per.iter().map(|p| p.0).collect(),
            from_root: per.iter().map(|p| p.1).collect(),
            to_root: per.iter().map(|p| p.2).collect(),
        }
    }

    /// Moves the strands of `hair` (posed at `from`) to the `to` pose.
    pub fn move_hair(&self, hair: &Hair) -> Hair {
        let mut out = hair.clone();
        for s in 0..hair.n_strands() {
            let (r, a, b) = (self.rotation[s], self.from_root[s], self.to_root[s]);
            if r.is_none() && a == b {
                // Not moved at all: keep the points bit for bit.
                continue;
            }
            for i in hair.range(s) {
                let offset = hair.points[i] - a;
                out.points[i] = b + r.map_or(offset, |r| r * offset);
            }
        }
        out
    }

    /// Rotates N_O with the strands; h_O is kept.
    pub fn rotate(&self, hair: &Hair, attributes: &Attributes) -> Attributes {
        let mut out = attributes.clone();
        for s in 0..hair.n_strands() {
            if let Some(r) = self.rotation[s] {
                for i in hair.range(s) {
                    // A rotation keeps length up to rounding; renormalise so that long sequences
                    // (each from the bake frame, never accumulated) stay unit.
                    out.n_o[i] = (r * attributes.n_o[i]).normalize_or(attributes.n_o[i]);
                }
            }
        }
        out
    }
}

/// The skin at `frame` of `motion` (the rest skin for `None` or a still).
pub fn skin_at(motion: Option<&SkinMotion>, rest: &Mesh, frame: Option<u32>) -> Mesh {
    match (motion, frame) {
        (Some(m), Some(f)) => m.mesh_at(rest, f),
        _ => rest.clone(),
    }
}

/// The skin and the strands posed at `frame`, the strands moved from the rest pose by `binding`
/// (what a bake at that frame sees).
pub fn posed(motion: Option<&SkinMotion>, rest_skin: &Mesh, rest_hair: &Hair, binding: &Binding, frame: Option<u32>) -> (Mesh, Hair) {
    let skin = skin_at(motion, rest_skin, frame);
    let hair = StrandMotion::between(binding, rest_skin, &skin).move_hair(rest_hair);
    (skin, hair)
}

/// Skin, strands and attributes at one frame: borrowed where nothing moved.
#[derive(Clone, Debug)]
pub struct Pose<'a> {
    pub skin: Cow<'a, Mesh>,
    pub hair: Cow<'a, Hair>,
    pub attributes: Cow<'a, Attributes>,
}

/// Where the time of posing a frame went.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseTimings {
    /// Posing the skin and computing each strand's rotation.
    pub deform: Duration,
    /// Moving the strands and rotating N_O.
    pub rotate: Duration,
}

/// Attributes baked at one frame of an animated skin, posed for every frame by the seed's rule
/// (h_O kept, N_O rotated with the skin).
#[derive(Clone, Debug)]
pub struct Shot {
    binding: Binding,
    bake_frame: Option<u32>,
    /// Skin and strands at the bake frame.
    bake_skin: Mesh,
    bake_hair: Hair,
}

impl Shot {
    /// The bytes of its copies of the skin and strands at the bake frame and of its binding.
    pub fn approximate_bytes(&self) -> u64 {
        let v3 = std::mem::size_of::<glam::Vec3>() as u64;
        self.bake_skin.approximate_bytes() + self.bake_hair.approximate_bytes() + self.binding.roots.len() as u64 * (4 + v3)
    }

    /// A shot of attributes baked at `bake_frame` (`None`: the rest pose) of `motion`, with the
    /// strands bound to the rest skin by `binding`.
    pub fn new(motion: Option<&SkinMotion>, rest_skin: &Mesh, rest_hair: &Hair, binding: Binding, bake_frame: Option<u32>) -> Shot {
        let (bake_skin, bake_hair) = posed(motion, rest_skin, rest_hair, &binding, bake_frame);
        Shot { binding, bake_frame, bake_skin, bake_hair }
    }

    /// The skin at the bake frame.
    pub fn bake_skin(&self) -> &Mesh {
        &self.bake_skin
    }

    /// The pose at `frame` of the `attributes` baked at the shot's bake frame. The bake frame
    /// itself is returned as baked, borrowed (moving by the identity leaves it bit for bit).
    pub fn pose<'a>(&'a self, motion: Option<&SkinMotion>, rest_skin: &Mesh, attributes: &'a Attributes, frame: Option<u32>) -> (Pose<'a>, PoseTimings) {
        if frame == self.bake_frame {
            let pose = Pose { skin: Cow::Borrowed(&self.bake_skin), hair: Cow::Borrowed(&self.bake_hair), attributes: Cow::Borrowed(attributes) };
            return (pose, PoseTimings::default());
        }
        let t = Instant::now();
        let skin = skin_at(motion, rest_skin, frame);
        let motion = StrandMotion::between(&self.binding, &self.bake_skin, &skin);
        let deform = t.elapsed();
        let t = Instant::now();
        let hair = motion.move_hair(&self.bake_hair);
        let attributes = motion.rotate(&self.bake_hair, attributes);
        let rotate = t.elapsed();
        let pose = Pose { skin: Cow::Owned(skin), hair: Cow::Owned(hair), attributes: Cow::Owned(attributes) };
        (pose, PoseTimings { deform, rotate })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triangle_frames_are_orthonormal_even_when_degenerate() {
        let mesh = Mesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::X * 2.0, Vec3::new(1e-9, 0.0, 0.0)],
            vec![[0, 1, 2], [0, 1, 3], [0, 4, 1], [0, 0, 0]],
        )
        .unwrap();
        for t in 0..mesh.triangles.len() {
            let f = triangle_frame(&mesh, t);
            assert!(f.is_finite(), "triangle {t}");
            let should_be_identity = f.transpose() * f;
            assert!(should_be_identity.abs_diff_eq(Mat3::IDENTITY, 1e-5), "triangle {t}: {f}");
            assert!(f.determinant() > 0.99, "triangle {t}: right-handed");
        }
        assert!(triangle_frame(&mesh, 0).z_axis.distance(Vec3::Z) < 1e-6);
    }
}
