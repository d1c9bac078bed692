//! The built-in procedural sky: a zenith-to-horizon gradient over a flat ground colour, with a
//! disc sun. Drawn into a lat-long map (each texel the mean of 4 x 4 samples, so the sun's edge
//! is anti-aliased and its energy is right at any map size).

use super::LatLong;
use glam::Vec3;

/// Parameters of the procedural sky; radiance in linear RGB.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sky {
    pub zenith: Vec3,
    pub horizon: Vec3,
    pub ground: Vec3,
    /// Unit direction towards the sun.
    pub sun_direction: Vec3,
    /// Angular radius of the sun disc, radians; 0 for no sun.
    pub sun_radius: f32,
    pub sun_radiance: Vec3,
}

impl Sky {
    /// Radiance arriving from direction `d` (unit).
    pub fn radiance(&self, d: Vec3) -> Vec3 {
        let mut l = if d.z >= 0.0 {
            // sqrt keeps the horizon band bright and narrow, as in a clear sky.
            self.horizon.lerp(self.zenith, d.z.sqrt())
        } else {
            self.ground
        };
        if self.sun_radius > 0.0 && d.dot(self.sun_direction) >= self.sun_radius.cos() {
            l += self.sun_radiance;
        }
        l
    }

    /// Draws the sky into a `width` x `height` lat-long map.
    pub fn render(&self, width: usize, height: usize) -> LatLong {
        const N: usize = 4;
        let mut map = LatLong::constant(width, height, Vec3::ZERO);
        for y in 0..height {
            for x in 0..width {
                let mut sum = Vec3::ZERO;
                for sy in 0..N {
                    for sx in 0..N {
                        let theta = std::f32::consts::PI * (y as f32 + (sy as f32 + 0.5) / N as f32) / height as f32;
                        let phi = std::f32::consts::TAU * (x as f32 + (sx as f32 + 0.5) / N as f32) / width as f32
                            - std::f32::consts::PI;
                        let (st, ct) = theta.sin_cos();
                        // Weight by sin(theta) so the texel mean is per solid angle.
                        sum += self.radiance(Vec3::new(st * phi.cos(), st * phi.sin(), ct)) * st;
                    }
                }
                let mut wsum = 0.0;
                for sy in 0..N {
                    let theta = std::f32::consts::PI * (y as f32 + (sy as f32 + 0.5) / N as f32) / height as f32;
                    wsum += theta.sin() * N as f32;
                }
                map.texels[y * width + x] = sum / wsum;
            }
        }
        map
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sun_energy_is_kept_at_any_resolution() {
        let sky = Sky {
            zenith: Vec3::ZERO,
            horizon: Vec3::ZERO,
            ground: Vec3::ZERO,
            sun_direction: Vec3::new(1.0, 0.0, 1.0).normalize(),
            sun_radius: 0.05,
            sun_radiance: Vec3::ONE,
        };
        // Power of the disc: radiance x solid angle 2 pi (1 - cos r).
        let expect = std::f32::consts::TAU * (1.0 - 0.05f32.cos());
        for (w, h) in [(256, 128), (512, 256)] {
            let map = sky.render(w, h);
            let power = map.mean().x * 4.0 * std::f32::consts::PI;
            assert!((power - expect).abs() < 0.03 * expect, "{w}x{h}: {power} vs {expect}");
        }
    }
}
