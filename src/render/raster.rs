//! Tile-based rasterisation of hair segments and skin triangles into per-pixel fragment lists,
//! composited front to back (an A-buffer, Carpenter 1984, over screen tiles).
//!
//! - A hair segment covers the pixels whose centre projects inside it (parameter in [0,1), so
//!   consecutive segments of a strand do not overlap at joints); its coverage is the overlap of
//!   the strand's width with the pixel across the segment (a 1-pixel box filter), times opacity.
//! - Skin triangles are drawn into a z-buffer with 4 sub-samples per pixel (rotated grid); the
//!   skin of a pixel becomes one fragment at its nearest sub-sample depth, whose alpha is its
//!   sub-sample coverage and whose colour the mean over its sub-samples of their triangle's
//!   vertex colours, interpolated (known once the vertices a fragment that shows reads are
//!   shaded, as for hair). Depth is interpolated perspective-correctly (linearly in 1/z).
//! - Each pixel sorts its fragments by depth and composites them front to back over the
//!   background, `C += T a c, T *= 1 - a`, stopping when T < 1e-4.
//!
//! Every step is deterministic: bins are filled in segment order, fragments are pushed in bin
//! order, and sorted by pixel (counting) and then by depth (stable, so equal depths keep that
//! order).

use glam::{Vec2, Vec3};
use rayon::prelude::*;

/// Tile side in pixels.
pub const TILE: usize = 32;

/// A projected hair vertex.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HairVertex {
    /// Pixel coordinates.
    pub xy: Vec2,
    pub depth: f32,
    /// Strand width in pixels.
    pub width: f32,
    /// Opacity of the strand, [0,1].
    pub opacity: f32,
}

/// A projected skin vertex.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkinVertex {
    pub xy: Vec2,
    pub depth: f32,
}

/// What to draw.
pub struct Input<'a> {
    pub width: usize,
    pub height: usize,
    pub hair: &'a [HairVertex],
    /// Pairs of indices into `hair`.
    pub segments: &'a [[u32; 2]],
    pub skin: &'a [SkinVertex],
    /// Triples of indices into `skin`, all vertices in front of the camera.
    pub triangles: &'a [[u32; 3]],
}

/// Counts of the work done.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    pub hair_fragments: u64,
    pub skin_pixels: u64,
}

const SUBSAMPLES: [(f32, f32); 4] = [(0.375, 0.125), (0.875, 0.375), (0.125, 0.625), (0.625, 0.875)];

/// What a fragment shows: a point at `t` along hair segment `segment` (its colour the lerp of
/// the segment's vertex colours), or skin (its colour from its pixel's sub-samples, `SkinPixel`);
/// either known only once the vertices are shaded.
#[derive(Clone, Copy)]
struct Shows {
    /// Index into `Input::segments`, or `SKIN`.
    segment: u32,
    /// Hair: the parameter along the segment, [0, 1). Skin: as the float's bits (`skin_pixel`),
    /// the index of its `SkinPixel` in the tile's list (before the cut, the pixel's own index
    /// in the tile, whose sub-samples are still in the z-buffer).
    t: f32,
    alpha: f32,
}

impl Shows {
    /// The index a skin fragment carries.
    fn skin_pixel(&self) -> usize {
        self.t.to_bits() as usize
    }
}

const SKIN: u32 = u32::MAX;

/// The skin sub-samples of one pixel, in sub-sample order: the nearest triangle at each one the
/// skin covers (an index into `Input::triangles`) and its barycentric weights there. Its
/// colour is the mean of the weighted vertex colours (`colour`).
#[derive(Clone, Copy)]
struct SkinPixel {
    samples: [(u32, [f32; 3]); 4],
    n: u32,
}

impl SkinPixel {
    /// The pixel's skin colour with vertex colours `colours`.
    fn colour(&self, triangles: &[[u32; 3]], colours: &[Vec3]) -> Vec3 {
        let mut c = Vec3::ZERO;
        for &(t, [wa, wb, wc]) in &self.samples[..self.n as usize] {
            let [a, b, v] = triangles[t as usize].map(|i| colours[i as usize]);
            c += wa * a + wb * b + wc * v;
        }
        c / self.n as f32
    }
}

#[derive(Clone, Copy)]
struct Fragment {
    /// Pixel index within the tile (high 32 bits) and depth bits (low 32; positive floats order
    /// like their bits).
    key: u64,
    shows: Shows,
}

/// The fragments of one tile that show, per pixel front to back: those met while the pixel's
/// transmission is still above 1e-4 (compositing stops there).
struct TileCoverage {
    /// Pixel `p`'s fragments are `shown[starts[p]..starts[p + 1]]` (p = ly * TILE + lx).
    starts: Vec<u32>,
    shown: Vec<Shows>,
    /// The sub-samples of the skin fragments that show.
    skin: Vec<SkinPixel>,
}

/// What a frame covers before anything is shaded: per tile, the fragments that show, and which
/// hair and skin vertices they read (the others need no colour). Which fragments show depends
/// only on coverage and depth, never on colour, so shading only the needed vertices and then
/// `resolve` gives the frame that shading every vertex would.
pub struct Coverage {
    tiles: Vec<TileCoverage>,
    tiles_x: usize,
    /// Per vertex of `Input::hair`: whether a fragment that shows reads its colour.
    pub needed: Vec<bool>,
    /// Per vertex of `Input::skin`: the same.
    pub needed_skin: Vec<bool>,
    pub stats: Stats,
}

/// Rasterises and composites `input` with the colour `hair_colours[i]` at hair vertex i and
/// `skin_colours[i]` at skin vertex i; `background(x, y)` is the radiance behind pixel (x, y).
/// Returns RGBA per pixel, row-major: RGB the composite, A the coverage of hair and skin.
/// (`cover` then `resolve`.)
pub fn draw(
    input: &Input,
    hair_colours: &[Vec3],
    skin_colours: &[Vec3],
    background: &(dyn Fn(usize, usize) -> Vec3 + Sync),
    progress: &(dyn Fn(u64, u64) + Sync),
) -> (Vec<[f32; 4]>, Stats) {
    let coverage = cover(input, progress, &|| false);
    (resolve(input, &coverage, hair_colours, skin_colours, background), coverage.stats)
}

/// The first pass: every tile's fragments, sorted, cut where each pixel turns opaque.
/// `progress(done, tiles)` follows each tile covered. Once `stopped()` says so, the tiles not
/// yet begun are left empty (they show nothing, and report no progress), so a caller giving up
/// on the frame waits only for the tiles in flight, one per thread.
pub fn cover(input: &Input, progress: &(dyn Fn(u64, u64) + Sync), stopped: &(dyn Fn() -> bool + Sync)) -> Coverage {
    let tiles_x = input.width.div_ceil(TILE);
    let tiles_y = input.height.div_ceil(TILE);
    let n_tiles = tiles_x * tiles_y;
    let tile_range = |lo: Vec2, hi: Vec2| -> Option<(usize, usize, usize, usize)> {
        // Non-finite bounds (a vertex at infinity) would otherwise land in every tile.
        if !(lo.is_finite() && hi.is_finite()) || hi.x < 0.0 || hi.y < 0.0 || lo.x >= input.width as f32 || lo.y >= input.height as f32 {
            return None;
        }
        let x0 = (lo.x.max(0.0) as usize / TILE).min(tiles_x - 1);
        let y0 = (lo.y.max(0.0) as usize / TILE).min(tiles_y - 1);
        let x1 = (hi.x.min(input.width as f32 - 1.0) as usize / TILE).min(tiles_x - 1);
        let y1 = (hi.y.min(input.height as f32 - 1.0) as usize / TILE).min(tiles_y - 1);
        Some((x0, y0, x1, y1))
    };
    let segment_bounds = |s: &[u32; 2]| {
        let (a, b) = (&input.hair[s[0] as usize], &input.hair[s[1] as usize]);
        let pad = 0.5 * a.width.max(b.width) + 1.0;
        tile_range(a.xy.min(b.xy) - pad, a.xy.max(b.xy) + pad)
    };
    let triangle_bounds = |t: &[u32; 3]| {
        let [a, b, c] = t.map(|i| input.skin[i as usize].xy);
        tile_range(a.min(b).min(c) - 1.0, a.max(b).max(c) + 1.0)
    };
    let segment_bins = bin(n_tiles, tiles_x, input.segments, segment_bounds);
    let triangle_bins = bin(n_tiles, tiles_x, input.triangles, triangle_bounds);

    let done = std::sync::atomic::AtomicU64::new(0);
    let covered: Vec<(TileCoverage, Stats)> = (0..n_tiles)
        .into_par_iter()
        .map(|tile| {
            if stopped() {
                return (TileCoverage { starts: vec![0; TILE * TILE + 1], shown: Vec::new(), skin: Vec::new() }, Stats::default());
            }
            let out = cover_tile(input, tile % tiles_x, tile / tiles_x, &segment_bins[tile], &triangle_bins[tile]);
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(d, n_tiles as u64);
            out
        })
        .collect();
    let mut stats = Stats::default();
    let mut needed = vec![false; input.hair.len()];
    let mut needed_skin = vec![false; input.skin.len()];
    let mut tiles = Vec::with_capacity(n_tiles);
    for (tile, s) in covered {
        stats.hair_fragments += s.hair_fragments;
        stats.skin_pixels += s.skin_pixels;
        for f in tile.shown.iter().filter(|f| f.segment != SKIN) {
            let [a, b] = input.segments[f.segment as usize];
            needed[a as usize] = true;
            needed[b as usize] = true;
        }
        for pixel in &tile.skin {
            for &(t, _) in &pixel.samples[..pixel.n as usize] {
                for v in input.triangles[t as usize] {
                    needed_skin[v as usize] = true;
                }
            }
        }
        tiles.push(tile);
    }
    Coverage { tiles, tiles_x, needed, needed_skin, stats }
}

/// The second pass: composites each pixel's fragments that show, front to back over the
/// background, `C += T a c, T *= 1 - a`, with hair colours from `hair_colours` and skin colours
/// from `skin_colours` (read only at `coverage.needed` and `coverage.needed_skin` vertices).
pub fn resolve(input: &Input, coverage: &Coverage, hair_colours: &[Vec3], skin_colours: &[Vec3], background: &(dyn Fn(usize, usize) -> Vec3 + Sync)) -> Vec<[f32; 4]> {
    let tiles_x = coverage.tiles_x;
    let pixels: Vec<Vec<[f32; 4]>> = coverage
        .tiles
        .par_iter()
        .enumerate()
        .map(|(tile, cov)| {
            let (x0, y0) = (tile % tiles_x * TILE, tile / tiles_x * TILE);
            let (w, h) = (TILE.min(input.width - x0), TILE.min(input.height - y0));
            let mut out = vec![[0.0; 4]; w * h];
            for ly in 0..h {
                for lx in 0..w {
                    let pixel = ly * TILE + lx;
                    let (mut c, mut transmit) = (Vec3::ZERO, 1.0f32);
                    for f in &cov.shown[cov.starts[pixel] as usize..cov.starts[pixel + 1] as usize] {
                        let colour = if f.segment == SKIN {
                            cov.skin[f.skin_pixel()].colour(input.triangles, skin_colours)
                        } else {
                            let [a, b] = input.segments[f.segment as usize];
                            hair_colours[a as usize].lerp(hair_colours[b as usize], f.t)
                        };
                        c += transmit * f.alpha * colour;
                        transmit *= 1.0 - f.alpha;
                    }
                    // Behind an opaque fragment the background adds exactly nothing.
                    if transmit > 0.0 {
                        c += transmit * background(x0 + lx, y0 + ly);
                    }
                    out[ly * w + lx] = [c.x, c.y, c.z, 1.0 - transmit];
                }
            }
            out
        })
        .collect();
    let mut image = vec![[0.0; 4]; input.width * input.height];
    for (tile, tile_pixels) in pixels.into_iter().enumerate() {
        let (tx, ty) = (tile % tiles_x * TILE, tile / tiles_x * TILE);
        let w = TILE.min(input.width - tx);
        for (ly, row) in tile_pixels.chunks(w).enumerate() {
            image[(ty + ly) * input.width + tx..(ty + ly) * input.width + tx + w].copy_from_slice(row);
        }
    }
    image
}

/// Lists, per tile, the items whose bounds touch it, in item order (a counting sort).
fn bin<T: Sync>(
    n_tiles: usize,
    tiles_x: usize,
    items: &[T],
    bounds: impl Fn(&T) -> Option<(usize, usize, usize, usize)> + Sync,
) -> Vec<Vec<u32>> {
    let ranges: Vec<Option<(usize, usize, usize, usize)>> = items.par_iter().map(&bounds).collect();
    let mut counts = vec![0usize; n_tiles];
    for (x0, y0, x1, y1) in ranges.iter().flatten() {
        for ty in *y0..=*y1 {
            for tx in *x0..=*x1 {
                counts[ty * tiles_x + tx] += 1;
            }
        }
    }
    let mut bins: Vec<Vec<u32>> = counts.iter().map(|&c| Vec::with_capacity(c)).collect();
    for (i, r) in ranges.iter().enumerate() {
        if let Some((x0, y0, x1, y1)) = *r {
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    bins[ty * tiles_x + tx].push(i as u32);
                }
            }
        }
    }
    bins
}

/// The pixels of the tile at (x0, y0), size w x h, whose area meets the box [lo, hi].
fn pixel_span(lo: Vec2, hi: Vec2, x0: usize, y0: usize, w: usize, h: usize) -> Option<(std::ops::RangeInclusive<usize>, std::ops::RangeInclusive<usize>)> {
    let px0 = lo.x.floor().max(x0 as f32) as usize;
    let py0 = lo.y.floor().max(y0 as f32) as usize;
    let px1 = (hi.x.ceil() as isize).min((x0 + w) as isize - 1);
    let py1 = (hi.y.ceil() as isize).min((y0 + h) as isize - 1);
    if px1 < px0 as isize || py1 < py0 as isize {
        return None;
    }
    Some((px0..=px1 as usize, py0..=py1 as usize))
}

/// The barycentric weights of `p` in the triangle `[a, b, c]` of signed doubled area `area`
/// (`cross2(b - a, c - a)`).
#[inline]
fn barycentric([a, b, c]: [Vec2; 3], area: f32, p: Vec2) -> [f32; 3] {
    let wa = cross2(b - p, c - p) / area;
    let wb = cross2(c - p, a - p) / area;
    [wa, wb, 1.0 - wa - wb]
}

#[inline]
fn cross2(a: Vec2, b: Vec2) -> f32 {
    a.x * b.y - a.y * b.x
}

fn cover_tile(input: &Input, tx: usize, ty: usize, segments: &[u32], triangles: &[u32]) -> (TileCoverage, Stats) {
    let (x0, y0) = (tx * TILE, ty * TILE);
    let (w, h) = (TILE.min(input.width - x0), TILE.min(input.height - y0));
    let mut stats = Stats::default();

    // Skin: a 4-sample z-buffer, with the nearest triangle at each sub-sample (none in a tile
    // no triangle meets); its weights there are found again for the pixels that show.
    let samples = if triangles.is_empty() { 0 } else { TILE * TILE * 4 };
    let mut depth = vec![f32::INFINITY; samples];
    let mut hit = vec![0u32; samples];
    for &t in triangles {
        let [a, b, c] = input.triangles[t as usize].map(|i| input.skin[i as usize]);
        let area = cross2(b.xy - a.xy, c.xy - a.xy);
        if !(area.abs() > 1e-12) {
            continue;
        }
        let Some((xs, ys)) = pixel_span(a.xy.min(b.xy).min(c.xy), a.xy.max(b.xy).max(c.xy), x0, y0, w, h) else {
            continue;
        };
        for py in ys {
            for px in xs.clone() {
                for (s, &(ox, oy)) in SUBSAMPLES.iter().enumerate() {
                    let [wa, wb, wc] = barycentric([a.xy, b.xy, c.xy], area, Vec2::new(px as f32 + ox, py as f32 + oy));
                    if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                        continue;
                    }
                    let z = 1.0 / (wa / a.depth + wb / b.depth + wc / c.depth);
                    let i = ((py - y0) * TILE + (px - x0)) * 4 + s;
                    if z < depth[i] {
                        depth[i] = z;
                        hit[i] = t;
                    }
                }
            }
        }
    }

    // Hair fragments.
    let mut frags: Vec<Fragment> = Vec::new();
    for &s in segments {
        let [ia, ib] = input.segments[s as usize];
        let (a, b) = (&input.hair[ia as usize], &input.hair[ib as usize]);
        let e = b.xy - a.xy;
        let len2 = e.length_squared();
        if !(len2 > 1e-12) {
            continue;
        }
        let inv_len = len2.sqrt().recip();
        // A pixel is drawn only if its centre is within half a pixel plus the widest half-width
        // of the segment; `pixel_span` takes every pixel whose area meets the box, so a pad of
        // the half-width plus half a pixel holds every such centre. Every pixel of the box is
        // tested (a per-row interval of the segment's band, with the margins its rounding
        // needs, measured slower: the test is cheaper than the interval's setup).
        let pad = 0.5 * a.width.max(b.width) + 0.5;
        let Some((xs, ys)) = pixel_span(a.xy.min(b.xy) - pad, a.xy.max(b.xy) + pad, x0, y0, w, h) else {
            continue;
        };
        for py in ys {
            for px in xs.clone() {
                let c = Vec2::new(px as f32 + 0.5, py as f32 + 0.5) - a.xy;
                let t = c.dot(e) / len2;
                if !(0.0..1.0).contains(&t) {
                    continue;
                }
                let d = cross2(c, e).abs() * inv_len;
                let half = 0.5 * (a.width + (b.width - a.width) * t);
                let cover = ((d + half).min(0.5) - (d - half).max(-0.5)).max(0.0);
                let alpha = (cover * (a.opacity + (b.opacity - a.opacity) * t)).min(1.0);
                if alpha <= 0.0 {
                    continue;
                }
                // Depth is not linear in screen space; its reciprocal is.
                let z = 1.0 / (1.0 / a.depth + (1.0 / b.depth - 1.0 / a.depth) * t);
                let pixel = ((py - y0) * TILE + (px - x0)) as u64;
                frags.push(Fragment { key: pixel << 32 | u64::from(z.max(0.0).to_bits()), shows: Shows { segment: s, t, alpha } });
            }
        }
    }
    stats.hair_fragments = frags.len() as u64;

    // Skin fragments: one per covered pixel (its sub-samples are read from the z-buffer for
    // the fragments that show, below).
    let skin_rows = if samples > 0 { h } else { 0 };
    for ly in 0..skin_rows {
        for lx in 0..w {
            let base = (ly * TILE + lx) * 4;
            let mut n = 0;
            let mut z = f32::INFINITY;
            for s in 0..4 {
                if depth[base + s].is_finite() {
                    n += 1;
                    // The nearest sub-sample: at a silhouette the samples may lie on two
                    // surfaces, and their mean depth would lie on neither.
                    z = z.min(depth[base + s]);
                }
            }
            if n > 0 {
                stats.skin_pixels += 1;
                let pixel = (ly * TILE + lx) as u64;
                frags.push(Fragment { key: pixel << 32 | u64::from(z.max(0.0).to_bits()), shows: Shows { segment: SKIN, t: f32::from_bits(pixel as u32), alpha: n as f32 / 4.0 } });
            }
        }
    }
    // By pixel first (a counting sort: each pixel's fragments in push order), then each pixel's
    // few by depth with a stable sort, so that fragments with equal keys keep the deterministic
    // order they were pushed in.
    let mut starts = vec![0usize; TILE * TILE + 1];
    for f in &frags {
        starts[(f.key >> 32) as usize + 1] += 1;
    }
    for i in 1..starts.len() {
        starts[i] += starts[i - 1];
    }
    let mut next = starts.clone();
    let empty = Fragment { key: 0, shows: Shows { segment: SKIN, t: 0.0, alpha: 0.0 } };
    let mut sorted = vec![empty; frags.len()];
    for f in frags {
        let slot = &mut next[(f.key >> 32) as usize];
        sorted[*slot] = f;
        *slot += 1;
    }

    // Front to back, each pixel's fragments until its transmission falls to 1e-4.
    let mut cov = TileCoverage { starts: Vec::with_capacity(TILE * TILE + 1), shown: Vec::new(), skin: Vec::with_capacity(stats.skin_pixels as usize) };
    for pixel in 0..TILE * TILE {
        cov.starts.push(cov.shown.len() as u32);
        let list = &mut sorted[starts[pixel]..starts[pixel + 1]];
        list.sort_by_key(|f| f.key);
        let mut transmit = 1.0f32;
        for f in list.iter() {
            if !(transmit > 1e-4) {
                break;
            }
            let mut shows = f.shows;
            if shows.segment == SKIN {
                let local = shows.skin_pixel();
                let (px, py) = (x0 + local % TILE, y0 + local / TILE);
                let base = local * 4;
                let mut pixel = SkinPixel { samples: [(0, [0.0; 3]); 4], n: 0 };
                for (s, &(ox, oy)) in SUBSAMPLES.iter().enumerate() {
                    if depth[base + s].is_finite() {
                        // The weights the z-buffer found, by the same arithmetic.
                        let t = hit[base + s];
                        let [a, b, c] = input.triangles[t as usize].map(|i| input.skin[i as usize].xy);
                        let w = barycentric([a, b, c], cross2(b - a, c - a), Vec2::new(px as f32 + ox, py as f32 + oy));
                        pixel.samples[pixel.n as usize] = (t, w);
                        pixel.n += 1;
                    }
                }
                shows.t = f32::from_bits(cov.skin.len() as u32);
                cov.skin.push(pixel);
            }
            cov.shown.push(shows);
            transmit *= 1.0 - f.shows.alpha;
        }
    }
    cov.starts.push(cov.shown.len() as u32);
    (cov, stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vertex(x: f32, y: f32, depth: f32, colour: Vec3) -> (HairVertex, Vec3) {
        (HairVertex { xy: Vec2::new(x, y), depth, width: 1.0, opacity: 1.0 }, colour)
    }

    /// Draws `hair` and `skin` (vertices with their colours) over `background`.
    fn draw_coloured(hair: &[(HairVertex, Vec3)], segments: &[[u32; 2]], skin: &[(SkinVertex, Vec3)], triangles: &[[u32; 3]], w: usize, h: usize, background: Vec3) -> (Vec<[f32; 4]>, Stats) {
        let (vertices, colours): (Vec<HairVertex>, Vec<Vec3>) = hair.iter().copied().unzip();
        let (skin, skin_colours): (Vec<SkinVertex>, Vec<Vec3>) = skin.iter().copied().unzip();
        let input = Input { width: w, height: h, hair: &vertices, segments, skin: &skin, triangles };
        draw(&input, &colours, &skin_colours, &|_, _| background, &|_, _| {})
    }

    #[test]
    fn nearer_hair_covers_farther_hair() {
        let red = Vec3::X;
        let green = Vec3::Y;
        let hair = [
            vertex(0.0, 10.5, 2.0, red),
            vertex(40.0, 10.5, 2.0, red),
            vertex(10.5, 0.0, 1.0, green),
            vertex(10.5, 40.0, 1.0, green),
        ];
        let (img, stats) = draw_coloured(&hair, &[[0, 1], [2, 3]], &[], &[], 40, 40, Vec3::ZERO);
        // At the crossing, the nearer (green) strand wins completely.
        assert_eq!(img[10 * 40 + 10], [0.0, 1.0, 0.0, 1.0]);
        assert_eq!(img[10 * 40 + 30], [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(img[30 * 40 + 30], [0.0, 0.0, 0.0, 0.0]);
        assert!(stats.hair_fragments >= 80);
    }

    #[test]
    fn fragments_at_equal_depth_composite_in_segment_order() {
        // Two half-opaque strands on the same row at the same depth: the first listed is in front.
        let half = |x, colour| {
            let (v, c) = vertex(x, 5.5, 2.0, colour);
            (HairVertex { opacity: 0.5, ..v }, c)
        };
        let hair = [half(0.0, Vec3::X), half(40.0, Vec3::X), half(0.0, Vec3::Y), half(40.0, Vec3::Y)];
        for (segments, front, back) in [([[0, 1], [2, 3]], 0, 1), ([[2, 3], [0, 1]], 1, 0)] {
            let (img, _) = draw_coloured(&hair, &segments, &[], &[], 40, 10, Vec3::ZERO);
            let p = img[5 * 40 + 20];
            assert_eq!((p[front], p[back], p[3]), (0.5, 0.25, 0.75), "{segments:?}: {p:?}");
        }
    }

    #[test]
    fn only_the_vertices_of_fragments_that_show_are_needed_and_the_rest_are_never_read() {
        // An opaque skin triangle over the left half at depth 1.5; strand 0 (vertices 0, 1)
        // behind it at depth 2, strand 1 (2, 3) in front of it, strand 2 (4, 5) behind it but
        // beyond its edge, where it shows.
        let skin = [
            SkinVertex { xy: Vec2::new(-1.0, -1.0), depth: 1.5 },
            SkinVertex { xy: Vec2::new(20.0, -1.0), depth: 1.5 },
            SkinVertex { xy: Vec2::new(-1.0, 80.0), depth: 1.5 },
            // A second triangle inside the first one's outline but behind it: hidden, so its
            // own vertex (3) is never read.
            SkinVertex { xy: Vec2::new(10.0, 30.0), depth: 3.0 },
        ];
        let v = |x: f32, y: f32, depth: f32| HairVertex { xy: Vec2::new(x, y), depth, width: 1.0, opacity: 1.0 };
        let hair = [v(2.0, 3.5, 2.0), v(8.0, 3.5, 2.0), v(2.0, 6.5, 1.0), v(8.0, 6.5, 1.0), v(30.0, 3.5, 2.0), v(38.0, 3.5, 2.0)];
        let segments = [[0, 1], [2, 3], [4, 5]];
        let input = Input { width: 40, height: 40, hair: &hair, segments: &segments, skin: &skin, triangles: &[[0, 1, 2], [0, 1, 3]] };
        let coverage = cover(&input, &|_, _| {}, &|| false);
        assert_eq!(coverage.needed, [false, false, true, true, true, true]);
        assert_eq!(coverage.needed_skin, [true, true, true, false]);
        // Colours at vertices nobody needs are never read: NaN there changes nothing.
        let colours = [Vec3::NAN, Vec3::NAN, Vec3::X, Vec3::X, Vec3::Y, Vec3::Y];
        let image = resolve(&input, &coverage, &colours, &[Vec3::Z, Vec3::Z, Vec3::Z, Vec3::NAN], &|_, _| Vec3::ZERO);
        assert!(image.iter().flatten().all(|c| c.is_finite()));
        let all = resolve(&input, &coverage, &[Vec3::ONE, Vec3::ONE, Vec3::X, Vec3::X, Vec3::Y, Vec3::Y], &[Vec3::Z; 4], &|_, _| Vec3::ZERO);
        assert_eq!(image, all);
        assert_eq!(image[3 * 40 + 5], [0.0, 0.0, 1.0, 1.0], "the skin hides strand 0");
        assert_eq!(image[3 * 40 + 34], [0.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn thin_hair_covers_in_proportion_to_width_and_joints_do_not_double() {
        let mut hair = Vec::new();
        for i in 0..=10 {
            let (v, c) = vertex(i as f32 * 4.0, 5.5, 1.0, Vec3::ONE);
            hair.push((HairVertex { width: 0.25, ..v }, c));
        }
        let segments: Vec<[u32; 2]> = (0..10).map(|i| [i, i + 1]).collect();
        let (img, _) = draw_coloured(&hair, &segments, &[], &[], 40, 10, Vec3::ZERO);
        for x in 0..40 {
            let a = img[5 * 40 + x][3];
            assert!((a - 0.25).abs() < 1e-6, "pixel {x}: {a}");
        }
    }

    #[test]
    fn vertices_at_infinity_are_skipped_not_binned_everywhere() {
        let hair = [
            vertex(f32::INFINITY, 5.0, 1.0, Vec3::ONE),
            vertex(f32::NAN, 5.0, 1.0, Vec3::ONE),
            (HairVertex { width: f32::INFINITY, ..vertex(3.0, 3.0, 1.0, Vec3::ONE).0 }, Vec3::ONE),
            vertex(6.0, 6.0, 1.0, Vec3::ONE),
        ];
        let (img, stats) = draw_coloured(&hair, &[[0, 3], [1, 3], [2, 3]], &[], &[], 64, 64, Vec3::ZERO);
        assert_eq!(stats.hair_fragments, 0);
        assert!(img.iter().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn skin_hides_hair_behind_it_and_shows_hair_in_front() {
        let skin = [
            (SkinVertex { xy: Vec2::new(0.0, 0.0), depth: 1.5 }, Vec3::Z),
            (SkinVertex { xy: Vec2::new(64.0, 0.0), depth: 1.5 }, Vec3::Z),
            (SkinVertex { xy: Vec2::new(0.0, 64.0), depth: 1.5 }, Vec3::Z),
        ];
        let hair = [
            vertex(0.0, 5.5, 2.0, Vec3::X),
            vertex(20.0, 5.5, 2.0, Vec3::X),
            vertex(0.0, 8.5, 1.0, Vec3::Y),
            vertex(20.0, 8.5, 1.0, Vec3::Y),
        ];
        let (img, stats) = draw_coloured(&hair, &[[0, 1], [2, 3]], &skin, &[[0, 1, 2]], 40, 40, Vec3::ONE);
        assert_eq!(img[5 * 40 + 3], [0.0, 0.0, 1.0, 1.0]);
        assert_eq!(img[8 * 40 + 3], [0.0, 1.0, 0.0, 1.0]);
        // Outside the triangle, the background shows.
        assert_eq!(img[39 * 40 + 39], [1.0, 1.0, 1.0, 0.0]);
        assert!(stats.skin_pixels > 0);
    }

    #[test]
    fn a_stopped_cover_leaves_the_tiles_not_begun_empty() {
        // One horizontal strand through every row of tiles of a 256 x 256 frame (64 tiles).
        let hair: Vec<HairVertex> = (0..8).flat_map(|r| [(2.0, 16.0 + 32.0 * r as f32), (254.0, 16.0 + 32.0 * r as f32)]).map(|(x, y)| HairVertex { xy: Vec2::new(x, y), depth: 1.0, width: 2.0, opacity: 0.5 }).collect();
        let segments: Vec<[u32; 2]> = (0..8).map(|r| [2 * r, 2 * r + 1]).collect();
        let input = Input { width: 256, height: 256, hair: &hair, segments: &segments, skin: &[], triangles: &[] };
        let reports = std::sync::atomic::AtomicU64::new(0);
        let count = |_: u64, _: u64| {
            reports.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        };
        let full = cover(&input, &count, &|| false);
        assert_eq!(reports.swap(0, std::sync::atomic::Ordering::Relaxed), 64);
        assert!(full.stats.hair_fragments >= 8 * 250, "{:?}", full.stats);
        // Stopped after the first tile, on two threads: only the tiles already under way (one
        // per thread) run, and a tile holds at most 64 of these fragments (two rows of 32).
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let stopped = pool.install(|| cover(&input, &count, &|| reports.load(std::sync::atomic::Ordering::Relaxed) >= 1));
        let covered = reports.load(std::sync::atomic::Ordering::Relaxed);
        assert!((1..=2).contains(&covered), "{covered} tiles covered after the stop");
        assert!(stopped.stats.hair_fragments <= covered * 64 && full.stats.hair_fragments > 8 * 64, "{:?} of {:?}", stopped.stats, full.stats);
        // What it holds is still a frame: it resolves, the tiles left empty to the background.
        let image = resolve(&input, &stopped, &vec![Vec3::ONE; hair.len()], &[], &|_, _| Vec3::ZERO);
        assert_eq!(image.len(), 256 * 256);
        assert!(image.iter().flatten().all(|v| v.is_finite()));
        let stopped_before = cover(&input, &|_, _| panic!("no tile after a stop"), &|| true);
        assert_eq!(stopped_before.stats.hair_fragments, 0);
        assert!(stopped_before.needed.iter().all(|&n| !n));
    }
}
