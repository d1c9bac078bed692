//! Cube maps for the prefiltered environment: a lookup is a major-axis choice, one division and a
//! bilinear fetch, several times cheaper than the two arctangents of a lat-long lookup, which
//! matters because every hair sample makes 2K of them.
//!
//! Face `f` covers the directions whose largest component is axis `f / 2` with sign `+` for even
//! `f`; face coordinates (s, t) in [-1, 1]^2 map to the direction `n + s e_u + t e_v` (normalised)
//! with the face's basis from `FACES`. Each face stores `(size + 2)^2` texels: its `size x size`
//! grid with centres at `s = -1 + (i + 1/2) 2/size`, and a one-texel border continuing that grid
//! past the edge. Border texels are filtered at their own directions like any other, so bilinear
//! lookups are continuous across face edges without reading a neighbouring face.

use glam::Vec3;

/// (normal, e_u, e_v) of each face: +x, -x, +y, -y, +z, -z.
pub const FACES: [(Vec3, Vec3, Vec3); 6] = [
    (Vec3::X, Vec3::Y, Vec3::Z),
    (Vec3::NEG_X, Vec3::NEG_Y, Vec3::Z),
    (Vec3::Y, Vec3::NEG_X, Vec3::Z),
    (Vec3::NEG_Y, Vec3::X, Vec3::Z),
    (Vec3::Z, Vec3::X, Vec3::Y),
    (Vec3::NEG_Z, Vec3::X, Vec3::NEG_Y),
];

/// A cube map of radiance with one-texel borders.
#[derive(Clone, Debug, PartialEq)]
pub struct CubeMap {
    /// Texels per face side, without the border.
    pub size: usize,
    /// Six faces of `(size + 2)^2` texels, row-major, border included.
    pub texels: Vec<Vec3>,
}

impl CubeMap {
    /// Texels per stored row (the face side plus the two border texels).
    pub fn stride(&self) -> usize {
        self.size + 2
    }

    /// Unit direction at the centre of stored texel (i, j) of `face`, i and j in 0..size + 2
    /// (0 and size + 1 are the border).
    pub fn texel_direction(size: usize, face: usize, i: usize, j: usize) -> Vec3 {
        let step = 2.0 / size as f32;
        let s = -1.0 + (i as f32 - 0.5) * step;
        let t = -1.0 + (j as f32 - 0.5) * step;
        let (n, u, v) = FACES[face];
        (n + s * u + t * v).normalize()
    }

    /// Builds a map whose stored texels are `f(direction)`.
    pub fn from_fn(size: usize, f: impl Fn(Vec3) -> Vec3) -> Self {
        let stride = size + 2;
        let mut texels = Vec::with_capacity(6 * stride * stride);
        for face in 0..6 {
            for j in 0..stride {
                for i in 0..stride {
                    texels.push(f(Self::texel_direction(size, face, i, j)));
                }
            }
        }
        CubeMap { size, texels }
    }

    /// The stored texel (i, j) of `face`.
    pub fn texel(&self, face: usize, i: usize, j: usize) -> Vec3 {
        let stride = self.stride();
        self.texels[(face * stride + j) * stride + i]
    }

    /// Bilinear radiance along `dir` (any vector; zero or non-finite looks up +z). Inlined into
    /// the shading loop (2K calls per hair sample).
    #[inline(always)]
    pub fn lookup(&self, dir: Vec3) -> Vec3 {
        let d = if dir.is_finite() && dir != Vec3::ZERO { dir } else { Vec3::Z };
        let a = d.abs();
        // Face and in-face coordinates, straight from the components (see FACES).
        let (face, s, t, m) = if a.x >= a.y && a.x >= a.z {
            if d.x >= 0.0 { (0, d.y, d.z, a.x) } else { (1, -d.y, d.z, a.x) }
        } else if a.y >= a.z {
            if d.y >= 0.0 { (2, -d.x, d.z, a.y) } else { (3, d.x, d.z, a.y) }
        } else if d.z >= 0.0 {
            (4, d.x, d.y, a.z)
        } else {
            (5, d.x, -d.y, a.z)
        };
        let inv = 1.0 / m;
        let half = 0.5 * self.size as f32;
        // Stored coordinates: texel i has its centre at (s + 1) size/2 = i - 1/2, so s in [-1, 1]
        // spans [1/2, size + 1/2] and the fetch reads texels up to size + 1 (the border). The
        // clamp only guards against rounding.
        let max = self.size as f32 + 0.5;
        // `max`/`min`, not `clamp` (which checks its bounds on every call); the values are
        // finite here, so the result is the same.
        let fx = ((s * inv + 1.0) * half + 0.5).max(0.0).min(max);
        let fy = ((t * inv + 1.0) * half + 0.5).max(0.0).min(max);
        // Non-negative, so truncation is floor; through i32, one instruction, where a cast to
        // usize costs a dozen (the u64 conversion's range checks).
        let (x0, y0) = (fx as i32 as usize, fy as i32 as usize);
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let stride = self.stride();
        let base = (face * stride + y0) * stride + x0;
        let top = self.texels[base].lerp(self.texels[base + 1], tx);
        let bottom = self.texels[base + stride].lerp(self.texels[base + stride + 1], tx);
        top.lerp(bottom, ty)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lookup_at_texel_centres_returns_the_texel() {
        let map = CubeMap::from_fn(8, |d| d + Vec3::splat(2.0));
        for face in 0..6 {
            for j in 1..=8 {
                for i in 1..=8 {
                    let d = CubeMap::texel_direction(8, face, i, j);
                    let got = map.lookup(d);
                    assert!(got.distance(map.texel(face, i, j)) < 1e-5, "face {face} ({i},{j}): {got}");
                }
            }
        }
    }

    #[test]
    fn lookup_of_a_smooth_field_is_continuous_across_edges() {
        // f(d) = d is smooth; bilinear error on a 16-texel face is below 5e-3 everywhere (3e-2 if the border is not read),
        // including along edges and at corners.
        let map = CubeMap::from_fn(16, |d| d);
        let mut worst = 0.0f32;
        for i in 0..20_000 {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / 20_000.0;
            let a = i as f32 * 2.399_963;
            let d = Vec3::new((1.0 - z * z).sqrt() * a.cos(), (1.0 - z * z).sqrt() * a.sin(), z);
            worst = worst.max(map.lookup(d).distance(d));
        }
        for d in [Vec3::ONE.normalize(), Vec3::new(1.0, 1.0, 0.0).normalize(), Vec3::new(-1.0, 1.0, -1.0).normalize()] {
            worst = worst.max(map.lookup(d).distance(d));
        }
        assert!(worst < 5e-3, "worst {worst}");
        assert_eq!(map.lookup(Vec3::ZERO), map.lookup(Vec3::Z));
        assert_eq!(map.lookup(Vec3::NAN), map.lookup(Vec3::Z));
    }
}
