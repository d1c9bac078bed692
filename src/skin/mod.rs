//! The skin: a triangle mesh with smooth (per-vertex) normals, either the built-in torus or a
//! mesh read from OBJ (`obj`).
//!
//! Invariant: every `Mesh` has as many unit normals as positions, every triangle index is in
//! range and every position is finite; constructors check this, so the rest of the code can rely
//! on it.

pub mod deform;
pub mod obj;

use glam::Vec3;

/// A triangle mesh with unit vertex normals.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
}

/// What is wrong with a mesh handed to [`Mesh::new`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MeshError {
    #[error("the mesh has no triangles")]
    Empty,
    #[error("triangle {triangle} refers to vertex {index}, but there are only {n_vertices}")]
    IndexOutOfRange { triangle: usize, index: u32, n_vertices: usize },
    #[error("vertex {0} is not finite")]
    NonFinite(usize),
}

impl Mesh {
    /// Builds a mesh and gives it area-weighted smooth vertex normals. A vertex whose faces all
    /// have zero area gets +z, so every normal is unit length.
    pub fn new(positions: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> Result<Self, MeshError> {
        if triangles.is_empty() {
            return Err(MeshError::Empty);
        }
        if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
            return Err(MeshError::NonFinite(i));
        }
        for (t, tri) in triangles.iter().enumerate() {
            for &index in tri {
                if index as usize >= positions.len() {
                    return Err(MeshError::IndexOutOfRange { triangle: t, index, n_vertices: positions.len() });
                }
            }
        }
        let mut normals = vec![Vec3::ZERO; positions.len()];
        for tri in &triangles {
            let [a, b, c] = tri.map(|i| positions[i as usize]);
            // The unnormalised cross product weights each face by twice its area.
            let n = (b - a).cross(c - a);
            for &i in tri {
                normals[i as usize] += n;
            }
        }
        for n in &mut normals {
            *n = n.normalize_or(Vec3::Z);
        }
        Ok(Mesh { positions, normals, triangles })
    }

    /// The built-in torus around the z axis, centred at the origin: major radius `major` (centre
    /// of the tube), minor radius `minor` (the tube), `segments_u` around z and `segments_v`
    /// around the tube. Normals are the analytic ones.
    pub fn torus(major: f32, minor: f32, segments_u: u32, segments_v: u32) -> Self {
        let (nu, nv) = (segments_u.max(3), segments_v.max(3));
        let mut positions = Vec::with_capacity((nu * nv) as usize);
        let mut normals = Vec::with_capacity((nu * nv) as usize);
        for i in 0..nu {
            let u = std::f32::consts::TAU * i as f32 / nu as f32;
            for j in 0..nv {
                let v = std::f32::consts::TAU * j as f32 / nv as f32;
                let n = Vec3::new(v.cos() * u.cos(), v.cos() * u.sin(), v.sin());
                positions.push(Vec3::new(major * u.cos(), major * u.sin(), 0.0) + minor * n);
                normals.push(n);
            }
        }
        let index = |i: u32, j: u32| (i % nu) * nv + (j % nv);
        let mut triangles = Vec::with_capacity((2 * nu * nv) as usize);
        for i in 0..nu {
            for j in 0..nv {
                let (a, b, c, d) = (index(i, j), index(i + 1, j), index(i + 1, j + 1), index(i, j + 1));
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
        Mesh { positions, normals, triangles }
    }

    /// A UV sphere of the given radius at the origin with analytic normals (test fixture and
    /// simple skin).
    pub fn sphere(radius: f32, segments_u: u32, segments_v: u32) -> Self {
        let (nu, nv) = (segments_u.max(3), segments_v.max(2));
        let mut positions = vec![Vec3::Z * radius];
        let mut normals = vec![Vec3::Z];
        for j in 1..nv {
            let theta = std::f32::consts::PI * j as f32 / nv as f32;
            for i in 0..nu {
                let phi = std::f32::consts::TAU * i as f32 / nu as f32;
                let n = Vec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
                positions.push(n * radius);
                normals.push(n);
            }
        }
        positions.push(Vec3::NEG_Z * radius);
        normals.push(Vec3::NEG_Z);
        let south = positions.len() as u32 - 1;
        let ring = |j: u32, i: u32| 1 + (j - 1) * nu + (i % nu);
        let mut triangles = Vec::new();
        for i in 0..nu {
            triangles.push([0, ring(1, i), ring(1, i + 1)]);
            for j in 1..nv - 1 {
                let (a, b, c, d) = (ring(j, i), ring(j + 1, i), ring(j + 1, i + 1), ring(j, i + 1));
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
            triangles.push([ring(nv - 1, i), south, ring(nv - 1, i + 1)]);
        }
        Mesh { positions, normals, triangles }
    }

    /// The corner positions of triangle `t`.
    pub fn corners(&self, t: usize) -> [Vec3; 3] {
        self.triangles[t].map(|i| self.positions[i as usize])
    }

    /// Unit geometric normal of triangle `t` (counter-clockwise winding), +z if degenerate.
    pub fn face_normal(&self, t: usize) -> Vec3 {
        let [a, b, c] = self.corners(t);
        (b - a).cross(c - a).normalize_or(Vec3::Z)
    }

    /// Area of triangle `t`.
    /// Bytes of its positions, normals and triangles.
    pub fn approximate_bytes(&self) -> u64 {
        let v3 = std::mem::size_of::<Vec3>() as u64;
        (self.positions.len() + self.normals.len()) as u64 * v3 + self.triangles.len() as u64 * 12
    }

    pub fn area(&self, t: usize) -> f32 {
        let [a, b, c] = self.corners(t);
        0.5 * (b - a).cross(c - a).length()
    }

    /// The smooth normal at barycentric coordinates `bary` (weights of the three corners) of
    /// triangle `t`: the renormalised blend of the vertex normals, falling back to the face normal
    /// where the blend vanishes.
    pub fn smooth_normal(&self, t: usize, bary: Vec3) -> Vec3 {
        let [a, b, c] = self.triangles[t].map(|i| self.normals[i as usize]);
        let n = (a * bary.x + b * bary.y + c * bary.z).normalize_or_zero();
        if n == Vec3::ZERO { self.face_normal(t) } else { n }
    }

    /// The point at barycentric coordinates `bary` of triangle `t`.
    pub fn point(&self, t: usize, bary: Vec3) -> Vec3 {
        let [a, b, c] = self.corners(t);
        a * bary.x + b * bary.y + c * bary.z
    }

    /// Axis-aligned bounds of the vertices.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let first = self.positions[0];
        self.positions.iter().fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn torus_vertices_lie_on_the_torus_with_outward_normals() {
        let m = Mesh::torus(1.0, 0.35, 32, 16);
        for (p, n) in m.positions.iter().zip(&m.normals) {
            let ring = Vec3::new(p.x, p.y, 0.0).normalize() * 1.0;
            assert!(((*p - ring).length() - 0.35).abs() < 1e-5);
            assert!((*p - ring).normalize().distance(*n) < 1e-5);
        }
        // Winding agrees with the analytic normals.
        for t in 0..m.triangles.len() {
            let c = m.corners(t);
            let centroid = (c[0] + c[1] + c[2]) / 3.0;
            let ring = Vec3::new(centroid.x, centroid.y, 0.0).normalize();
            assert!(m.face_normal(t).dot(centroid - ring) > 0.0, "triangle {t}");
        }
    }

    #[test]
    fn sphere_winding_points_outward() {
        let m = Mesh::sphere(2.0, 16, 8);
        for t in 0..m.triangles.len() {
            let c = m.corners(t);
            assert!(m.face_normal(t).dot(c[0] + c[1] + c[2]) > 0.0, "triangle {t}");
        }
    }

    #[test]
    fn computed_normals_are_unit_even_for_degenerate_faces() {
        let p = vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::X * 2.0];
        let m = Mesh::new(p, vec![[0, 1, 2], [0, 1, 3]]).unwrap();
        for n in &m.normals {
            assert!((n.length() - 1.0).abs() < 1e-6);
        }
        assert_eq!(m.normals[3], Vec3::Z);
    }

    #[test]
    fn bad_meshes_are_rejected() {
        assert_eq!(Mesh::new(vec![Vec3::ZERO], vec![]), Err(MeshError::Empty));
        assert_eq!(
            Mesh::new(vec![Vec3::ZERO; 3], vec![[0, 1, 3]]),
            Err(MeshError::IndexOutOfRange { triangle: 0, index: 3, n_vertices: 3 })
        );
        assert_eq!(
            Mesh::new(vec![Vec3::ZERO, Vec3::NAN, Vec3::X], vec![[0, 1, 2]]),
            Err(MeshError::NonFinite(1))
        );
    }
}
