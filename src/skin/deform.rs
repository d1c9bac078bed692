//! Skin animation: built-in deformers of a rest mesh, or a sequence of meshes with the rest
//! mesh's topology.
//!
//! A deformer maps a rest position p to its position at animation phase `tau = frame / (N - 1)`
//! in [0,1] (0 for a single frame). Extents are those of the rest mesh (`half` its bounding box).
//! - `twist`: rotation about z by `amplitude * tau * p.z / half.z` radians (the top of the tube
//!   turns one way, the bottom the other);
//! - `bend`: rotation about y by `amplitude * tau * p.x / half.x` radians (the ring folds);
//! - `wave`: a travelling wave along x, `p.z += amplitude * sin(2 pi (p.x / (2 half.x) - tau))`
//!   world units.
//!
//! Twist and bend start from the rest pose at frame 0; the wave is displaced at every frame.
//! Deformed meshes get recomputed smooth normals (`Mesh::new`).

use super::{Mesh, MeshError};
use glam::{Quat, Vec3};

/// A built-in deformer (in scene files and on the command line: `twist`, `bend`, `wave`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Deformer {
    Twist,
    Bend,
    Wave,
}

impl Deformer {
    pub const ALL: [Deformer; 3] = [Deformer::Twist, Deformer::Bend, Deformer::Wave];

    pub fn parse(name: &str) -> Option<Self> {
        Deformer::ALL.into_iter().find(|d| d.name() == name)
    }

    pub fn name(&self) -> &'static str {
        match self {
            Deformer::Twist => "twist",
            Deformer::Bend => "bend",
            Deformer::Wave => "wave",
        }
    }
}

/// How the skin moves over the frames of a shot.
#[derive(Clone, Debug, PartialEq)]
pub enum SkinMotion {
    /// A built-in deformer of the rest mesh.
    Deform { deformer: Deformer, amplitude: f32, frames: u32 },
    /// One mesh per frame, each with the rest mesh's topology.
    Sequence(Vec<Mesh>),
}

/// Why a mesh sequence does not animate the rest mesh.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SequenceError {
    #[error("frame {frame} has {found} vertices, the rest mesh {expected}")]
    VertexCount { frame: usize, found: usize, expected: usize },
    #[error("frame {frame} has a different face list from the rest mesh")]
    Faces { frame: usize },
    #[error("frame {frame}: {source}")]
    Mesh { frame: usize, source: MeshError },
}

impl SkinMotion {
    /// Checks that every frame of a sequence has the rest mesh's topology.
    pub fn check(&self, rest: &Mesh) -> Result<(), SequenceError> {
        if let SkinMotion::Sequence(frames) = self {
            for (frame, m) in frames.iter().enumerate() {
                if m.positions.len() != rest.positions.len() {
                    return Err(SequenceError::VertexCount { frame, found: m.positions.len(), expected: rest.positions.len() });
                }
                if m.triangles != rest.triangles {
                    return Err(SequenceError::Faces { frame });
                }
            }
        }
        Ok(())
    }

    pub fn n_frames(&self) -> u32 {
        match self {
            SkinMotion::Deform { frames, .. } => (*frames).max(1),
            SkinMotion::Sequence(frames) => frames.len() as u32,
        }
    }

    /// The skin at `frame` (clamped to the last frame).
    pub fn mesh_at(&self, rest: &Mesh, frame: u32) -> Mesh {
        match self {
            SkinMotion::Deform { deformer, amplitude, frames } => {
                let n = (*frames).max(1);
                let tau = if n > 1 { frame.min(n - 1) as f32 / (n - 1) as f32 } else { 0.0 };
                // The identity (no amplitude, or twist and bend at frame 0) is the rest mesh
                // itself, bit for bit, so that nothing downstream sees rounding as motion.
                if *amplitude == 0.0 || (tau == 0.0 && *deformer != Deformer::Wave) {
                    return rest.clone();
                }
                let (lo, hi) = rest.bounds();
                let half = ((hi - lo) * 0.5).max(Vec3::splat(1e-6));
                let centre = (hi + lo) * 0.5;
                let positions = rest.positions.iter().map(|&p| deform(*deformer, *amplitude, tau, p - centre, half) + centre).collect();
                Mesh::new(positions, rest.triangles.clone()).unwrap_or_else(|_| rest.clone())
            }
            SkinMotion::Sequence(frames) => frames[(frame as usize).min(frames.len() - 1)].clone(),
        }
    }
}

fn deform(deformer: Deformer, amplitude: f32, tau: f32, p: Vec3, half: Vec3) -> Vec3 {
    match deformer {
        Deformer::Twist => Quat::from_rotation_z(amplitude * tau * p.z / half.z) * p,
        Deformer::Bend => Quat::from_rotation_y(amplitude * tau * p.x / half.x) * p,
        Deformer::Wave => {
            let phase = std::f32::consts::TAU * (p.x / (2.0 * half.x) - tau);
            p + Vec3::Z * (amplitude * phase.sin())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn twist_and_bend_start_at_rest_and_keep_topology() {
        let rest = Mesh::torus(1.0, 0.35, 32, 12);
        for deformer in [Deformer::Twist, Deformer::Bend] {
            let motion = SkinMotion::Deform { deformer, amplitude: 0.8, frames: 10 };
            let first = motion.mesh_at(&rest, 0);
            for (a, b) in first.positions.iter().zip(&rest.positions) {
                assert!(a.distance(*b) < 1e-6);
            }
            let last = motion.mesh_at(&rest, 9);
            assert_eq!(last.triangles, rest.triangles);
            assert!(last.positions.iter().zip(&rest.positions).any(|(a, b)| a.distance(*b) > 0.05));
            // Both are rotations of each point: distances from the centre are kept.
            for (a, b) in last.positions.iter().zip(&rest.positions) {
                assert!((a.length() - b.length()).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn a_sequence_with_other_topology_is_rejected() {
        let rest = Mesh::torus(1.0, 0.35, 8, 4);
        let other = Mesh::torus(1.0, 0.35, 9, 4);
        let motion = SkinMotion::Sequence(vec![rest.clone(), other]);
        assert_eq!(motion.check(&rest), Err(SequenceError::VertexCount { frame: 1, found: 36, expected: 32 }));
        let mut flipped = rest.clone();
        flipped.triangles[0].swap(0, 1);
        assert_eq!(SkinMotion::Sequence(vec![flipped]).check(&rest), Err(SequenceError::Faces { frame: 0 }));
    }
}
