//! A look-at pinhole camera and its projection to pixel coordinates.
//!
//! Pixel (x, y) covers [x, x+1) x [y, y+1), row 0 at the top; the camera looks along
//! `target - eye` with `up` projected to the image's vertical; `fov_y` is the full vertical field
//! of view. Depth is the distance along the viewing axis.

use glam::Vec3;

/// Nearest depth drawn, world units.
pub const NEAR: f32 = 1e-3;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: Vec3,
    pub target: Vec3,
    pub up: Vec3,
    /// Vertical field of view, radians, in (0, pi).
    pub fov_y: f32,
}

/// A camera fixed to an image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub eye: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    pub forward: Vec3,
    /// Focal length in pixels.
    pub focal: f32,
    pub width: usize,
    pub height: usize,
}

impl Camera {
    /// The projection for a `width` x `height` image. The scene validator guarantees a non-zero
    /// viewing direction and an `up` not parallel to it; degenerate inputs still give a finite
    /// frame (any perpendicular `up`).
    pub fn projection(&self, width: usize, height: usize) -> Projection {
        let forward = (self.target - self.eye).normalize_or(Vec3::Y);
        let right = forward.cross(self.up).normalize_or(forward.any_orthonormal_vector());
        let up = right.cross(forward);
        let focal = 0.5 * height as f32 / (0.5 * self.fov_y).tan();
        Projection { eye: self.eye, right, up, forward, focal, width, height }
    }
}

impl Projection {
    /// Pixel coordinates and depth of `p`, or `None` in front of the near plane.
    #[inline]
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let d = p - self.eye;
        let z = d.dot(self.forward);
        if !(z > NEAR) {
            return None;
        }
        let x = 0.5 * self.width as f32 + self.focal * d.dot(self.right) / z;
        let y = 0.5 * self.height as f32 - self.focal * d.dot(self.up) / z;
        Some((x, y, z))
    }

    /// Unit direction of the ray through image point (x, y).
    pub fn ray(&self, x: f32, y: f32) -> Vec3 {
        let dx = (x - 0.5 * self.width as f32) / self.focal;
        let dy = (0.5 * self.height as f32 - y) / self.focal;
        (self.forward + dx * self.right + dy * self.up).normalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_and_ray_agree() {
        let cam = Camera { eye: Vec3::new(0.0, -3.0, 1.0), target: Vec3::ZERO, up: Vec3::Z, fov_y: 0.7 };
        let proj = cam.projection(640, 480);
        let (x, y, z) = proj.project(Vec3::ZERO).unwrap();
        assert!((x - 320.0).abs() < 1e-3 && (y - 240.0).abs() < 1e-3);
        assert!((z - 10f32.sqrt()).abs() < 1e-5);
        let p = Vec3::new(0.3, 0.2, 0.4);
        let (x, y, _) = proj.project(p).unwrap();
        let r = proj.ray(x, y);
        assert!(r.dot((p - cam.eye).normalize()) > 1.0 - 1e-6);
        // Up in the world is up in the image; +x is to the right when looking along +y.
        assert!(proj.project(Vec3::new(0.0, 0.0, 0.5)).unwrap().1 < 240.0);
        assert!(proj.project(Vec3::new(0.5, 0.0, 0.0)).unwrap().0 > 320.0);
        assert!(proj.project(Vec3::new(0.0, -4.0, 1.0)).is_none());
    }
}
