//! Acceleration structures: the only module that names obvhs types.
//!
//! - `SkinBvh` answers closest-point queries on the skin mesh (the short-hair source of N_O and
//!   h_O): a best-first descent of an obvhs `Bvh2` collapsed to 4-wide nodes (`Node4`: four
//!   box distances at once; 14 % faster than the binary tree on the default groom), pruning
//!   boxes farther than the best distance so far, with the point-triangle test of Ericson, *Real-Time Collision Detection* (2005),
//!   5.1.5; and ray queries (nearest hit, any hit: obvhs's Moller-Trumbore triangle test) through
//!   the same 4-wide nodes, nearest child first, for the bake, the calibration and the lights.
//! - `HairBvh` holds the hair as capsules around the straight chords between consecutive CPs
//!   (radius half the larger of the two CP widths) in an 8-wide obvhs `CwBvh`, and visits *every*
//!   capsule a ray crosses, because hair is semitransparent.

use crate::skin::Mesh;
use glam::{Vec3, Vec3A};
use crate::strands::Hair;
use glam::UVec2;
use obvhs::{
    Boundable, BvhBuildParams, aabb::Aabb, bvh2::Bvh2, bvh2::builder::build_bvh2_from_tris, cwbvh::CwBvh,
    cwbvh::builder::build_cwbvh, ray::Ray, triangle::Triangle,
};

/// The indices of `points` in Z order (Morton code of each point quantised to 21 bits per axis
/// in the points' bounding box; ties in index order; non-finite points count as the box's lower
/// corner). Queries made in this order visit nearby BVH nodes one after another, so they find
/// them in cache: the same answers, in less time.
pub fn morton_order(points: &[Vec3]) -> Vec<u32> {
    let (lo, hi) = points
        .iter()
        .filter(|p| p.is_finite())
        .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(a, b), &p| (a.min(p), b.max(p)));
    let scale = (hi - lo).max(Vec3::splat(f32::MIN_POSITIVE));
    // The 21 low bits of v, two zero bits after each.
    let spread = |v: u32| {
        let mut x = u64::from(v) & 0x1f_ffff;
        x = (x | x << 32) & 0x001f_0000_0000_ffff;
        x = (x | x << 16) & 0x001f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        (x | x << 2) & 0x1249_2492_4924_9249
    };
    let mut keyed: Vec<(u64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let u = if p.is_finite() { ((p - lo) / scale).clamp(Vec3::ZERO, Vec3::ONE) * 2_097_151.0 } else { Vec3::ZERO };
            (spread(u.x as u32) | spread(u.y as u32) << 1 | spread(u.z as u32) << 2, i as u32)
        })
        .collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

/// The nearest skin point to a query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkinPoint {
    /// Triangle index in the mesh.
    pub triangle: u32,
    /// Barycentric weights of the triangle's three corners.
    pub bary: Vec3,
    /// The point itself.
    pub point: Vec3,
    /// Distance from the query, world units.
    pub distance: f32,
}

/// A BVH over the skin triangles.
pub struct SkinBvh {
    bvh: Bvh2,
    /// Triangles in BVH leaf order (`ordered[i]` is mesh triangle `bvh.primitive_indices[i]`), so a
    /// leaf's triangles sit together in memory.
    ordered: Vec<Triangle>,
    /// The same tree collapsed to up to four children per node (`collapse`), for point queries:
    /// the children's boxes side by side, whose distances to a point are one SIMD computation
    /// (root: node 0).
    wide: Vec<Node4>,
}

/// A node of the 4-wide tree `SkinBvh` searches for points: its children's boxes lane by lane,
/// and per child either a node index (`count` 0) or a leaf's run of `count` triangles from slot
/// `child` of `ordered`. Only the first `lanes` lanes hold children (the rest have empty boxes,
/// and are never followed).
#[derive(Clone, Copy)]
struct Node4 {
    lo: [glam::Vec4; 3],
    hi: [glam::Vec4; 3],
    child: [u32; 4],
    count: [u32; 4],
    lanes: u32,
}

impl Node4 {
    /// Where the ray `o + t d` (`inv` = 1 / d) enters each of the four children's boxes within
    /// [tmin, tmax] (the slab test), or infinity where it misses one. Only the first `lanes`
    /// lanes mean anything. Along an axis the ray does not move (`inv` infinite) the slab is the
    /// whole line or nothing, as the origin lies between the box's faces or not, faces included
    /// (a ray in a face's plane grazes the box). The far side is widened by 4 ulp so that
    /// rounding never drops a box the ray grazes (a flat box of one triangle included).
    #[inline]
    fn entries(&self, o: Vec3A, inv: Vec3A, tmin: f32, tmax: f32) -> glam::Vec4 {
        use glam::Vec4;
        let slab = |k: usize, o: f32, inv: f32| {
            let o4 = Vec4::splat(o);
            if inv.is_finite() {
                let (a, b) = ((self.lo[k] - o4) * inv, (self.hi[k] - o4) * inv);
                (a.min(b), a.max(b))
            } else {
                let inside = self.lo[k].cmple(o4) & o4.cmple(self.hi[k]);
                (Vec4::select(inside, Vec4::NEG_INFINITY, Vec4::INFINITY), Vec4::select(inside, Vec4::INFINITY, Vec4::NEG_INFINITY))
            }
        };
        let ((x0, x1), (y0, y1), (z0, z1)) = (slab(0, o.x, inv.x), slab(1, o.y, inv.y), slab(2, o.z, inv.z));
        let near = x0.max(y0).max(z0).max(glam::Vec4::splat(tmin));
        let far = x1.min(y1).min(z1);
        let far = (far + far.abs() * (4.0 * f32::EPSILON)).min(glam::Vec4::splat(tmax));
        glam::Vec4::select(near.cmple(far), near, glam::Vec4::INFINITY)
    }

    /// The children whose `keys` (a box distance, or where a ray enters the box) pass `within`,
    /// nearest last: pushed in this order, the nearest is searched first.
    #[inline]
    fn nearest_last(&self, keys: [f32; 4], within: impl Fn(f32) -> bool) -> ([(u32, u32, f32); 4], usize) {
        let mut near = [(0u32, 0u32, 0.0f32); 4];
        let mut n = 0;
        for lane in 0..self.lanes as usize {
            if within(keys[lane]) {
                let mut j = n;
                while j > 0 && near[j - 1].2 < keys[lane] {
                    near[j] = near[j - 1];
                    j -= 1;
                }
                near[j] = (self.child[lane], self.count[lane], keys[lane]);
                n += 1;
            }
        }
        (near, n)
    }

    /// Squared distances from `q` to the four children's boxes (infinite for an empty lane).
    #[inline]
    fn distances2(&self, q: Vec3A) -> glam::Vec4 {
        let axis = |k: usize, v: f32| (self.lo[k] - glam::Vec4::splat(v)).max(glam::Vec4::splat(v) - self.hi[k]).max(glam::Vec4::ZERO);
        let (dx, dy, dz) = (axis(0, q.x), axis(1, q.y), axis(2, q.z));
        dx * dx + dy * dy + dz * dz
    }
}

/// The depth-first stack of a point query or a ray through the 4-wide tree: entries (a wide
/// node, or a leaf's run of `count` triangles; its box's squared distance, or where the ray
/// enters it) on the query's own frame, spilling to the heap only past `FIXED` of them (a deep
/// tree of an uneven mesh). A query allocates nothing.
struct Stack {
    fixed: [(u32, u32, f32); Stack::FIXED],
    len: usize,
    spilled: Vec<(u32, u32, f32)>,
}

impl Stack {
    const FIXED: usize = 64;

    #[inline]
    fn new() -> Self {
        Stack { fixed: [(0, 0, 0.0); Stack::FIXED], len: 0, spilled: Vec::new() }
    }

    /// Last in, first out: while entries are spilled the fixed part is full, so the newest are
    /// always the spilled ones.
    #[inline]
    fn push(&mut self, entry: (u32, u32, f32)) {
        if self.len < Stack::FIXED {
            self.fixed[self.len] = entry;
            self.len += 1;
        } else {
            self.spilled.push(entry);
        }
    }

    #[inline]
    fn pop(&mut self) -> Option<(u32, u32, f32)> {
        if let Some(entry) = self.spilled.pop() {
            return Some(entry);
        }
        self.len = self.len.checked_sub(1)?;
        Some(self.fixed[self.len])
    }
}

/// Collapses a binary tree into `Node4`s: each node takes its binary node's two children and,
/// while it has fewer than four, splits the one that is not a leaf with the largest box into its
/// two children.
fn collapse(bvh: &Bvh2) -> Vec<Node4> {
    let nodes = &bvh.nodes;
    let mut wide: Vec<Node4> = Vec::new();
    if nodes.is_empty() {
        return wide;
    }
    let empty = Node4 { lo: [glam::Vec4::INFINITY; 3], hi: [glam::Vec4::NEG_INFINITY; 3], child: [0; 4], count: [0; 4], lanes: 0 };
    // (binary node, the wide node and lane it fills); the binary root fills the one lane of
    // wide node 0.
    wide.push(Node4 { lanes: 1, ..empty });
    let mut pending: Vec<(u32, usize, usize)> = vec![(0, 0, 0)];
    let area = |i: u32| {
        let e = nodes[i as usize].aabb().max - nodes[i as usize].aabb().min;
        e.x * e.y + e.y * e.z + e.z * e.x
    };
    while let Some((index, parent, lane)) = pending.pop() {
        let node = &nodes[index as usize];
        let b = node.aabb();
        let w = &mut wide[parent];
        for k in 0..3 {
            w.lo[k][lane] = b.min[k];
            w.hi[k][lane] = b.max[k];
        }
        if node.is_leaf() {
            (w.child[lane], w.count[lane]) = (node.first_index, node.prim_count);
            continue;
        }
        // An internal node: its children, grown to four by splitting internal ones.
        let mut children = vec![node.first_index, node.first_index + 1];
        while children.len() < 4 {
            let Some(k) = (0..children.len()).filter(|&k| !nodes[children[k] as usize].is_leaf()).max_by(|&j, &k| area(children[j]).total_cmp(&area(children[k]))) else { break };
            let c = children.remove(k);
            let first = nodes[c as usize].first_index;
            children.insert(k, first + 1);
            children.insert(k, first);
        }
        let me = wide.len();
        wide.push(Node4 { lanes: children.len() as u32, ..empty });
        (wide[parent].child[lane], wide[parent].count[lane]) = (me as u32, 0);
        for (lane, &c) in children.iter().enumerate() {
            pending.push((c, me, lane));
        }
    }
    wide
}

impl SkinBvh {
    pub fn new(mesh: &Mesh) -> Self {
        let triangles: Vec<Triangle> = (0..mesh.triangles.len())
            .map(|t| {
                let [v0, v1, v2] = mesh.corners(t).map(Vec3A::from);
                Triangle { v0, v1, v2 }
            })
            .collect();
        let mut build_time = std::time::Duration::ZERO;
        // `fast_build` does not pre-split, so each triangle sits in exactly one leaf; small leaves
        // suit point queries, whose triangle test costs more than a box test.
        let params = BvhBuildParams { max_prims_per_leaf: 2, collapse_traversal_cost: 1.0, ..BvhBuildParams::fast_build() };
        let bvh = build_bvh2_from_tris(&triangles, params, &mut build_time);
        let ordered = bvh.primitive_indices.iter().map(|&i| triangles[i as usize]).collect();
        let wide = collapse(&bvh);
        SkinBvh { bvh, ordered, wide }
    }

    /// Triangles in the tree.
    pub fn n_triangles(&self) -> usize {
        self.ordered.len()
    }

    /// Whether some point of the skin lies within `max_distance` of `p`: exactly what
    /// `closest_point(p, max_distance).is_some()` says, but the search stops at the first
    /// triangle close enough instead of looking for the nearest (the planner's roots-on-skin test).
    pub fn within(&self, p: Vec3, max_distance: f32) -> bool {
        self.search(p, max_distance, true).is_some()
    }

    /// The nearest point of the skin to `p` within `max_distance` (use `f32::INFINITY` for no
    /// bound), or `None` if nothing is that close. Ties go to the lower triangle index, so the
    /// answer does not depend on traversal order.
    pub fn closest_point(&self, p: Vec3, max_distance: f32) -> Option<SkinPoint> {
        let (slot, bary, d2) = self.search(p, max_distance, false)?;
        let tri = &self.ordered[slot as usize];
        let triangle = self.bvh.primitive_indices[slot as usize];
        let point = Vec3::from(tri.v0 * bary.x + tri.v1 * bary.y + tri.v2 * bary.z);
        Some(SkinPoint { triangle, bary, point, distance: d2.sqrt() })
    }

    /// The best-first descent of `closest_point`: the slot in `ordered`, barycentrics and squared
    /// distance of the nearest triangle within `max_distance` (ties to the lower triangle index),
    /// or with `first`, of the first one found within it.
    fn search(&self, p: Vec3, max_distance: f32, first: bool) -> Option<(u32, Vec3, f32)> {
        if self.wide.is_empty() || !p.is_finite() {
            return None;
        }
        let q = Vec3A::from(p);
        let mut best_d2 = if max_distance.is_finite() { max_distance * max_distance } else { f32::INFINITY };
        // (mesh triangle, slot in `ordered`, barycentrics)
        let mut best: Option<(u32, u32, Vec3)> = None;
        let mut stack = Stack::new();
        stack.push((0, 0, 0.0));
        'search: while let Some((index, count, d2)) = stack.pop() {
            if d2 > best_d2 {
                continue;
            }
            if count > 0 {
                for k in index..index + count {
                    let prim = self.bvh.primitive_indices[k as usize];
                    let tri = &self.ordered[k as usize];
                    let bary = closest_on_triangle(q, tri);
                    let point = tri.v0 * bary.x + tri.v1 * bary.y + tri.v2 * bary.z;
                    let d2 = point.distance_squared(q);
                    let better = match best {
                        None => d2 <= best_d2,
                        Some((bt, _, _)) => d2 < best_d2 || (d2 == best_d2 && prim < bt),
                    };
                    if better {
                        best_d2 = d2;
                        best = Some((prim, k, bary));
                        if first {
                            break 'search;
                        }
                    }
                }
                continue;
            }
            let node = &self.wide[index as usize];
            // The children within reach.
            let (near, n) = node.nearest_last(node.distances2(q).to_array(), |d2| d2 <= best_d2);
            for &entry in &near[..n] {
                stack.push(entry);
            }
        }
        best.map(|(_, slot, bary)| (slot, bary, best_d2))
    }
}

impl SkinBvh {
    /// Whether the ray `origin + t dir`, t in [tmin, tmax], meets the skin (`dir` unit).
    pub fn occluded(&self, origin: Vec3, dir: Vec3, tmin: f32, tmax: f32) -> bool {
        self.trace(origin, dir, tmin, tmax, true).is_some()
    }

    /// The nearest skin hit along the ray within [tmin, tmax]: its distance and the hit
    /// triangle's unit geometric normal.
    pub fn first_hit(&self, origin: Vec3, dir: Vec3, tmin: f32, tmax: f32) -> Option<(f32, Vec3)> {
        let (t, slot) = self.trace(origin, dir, tmin, tmax, false)?;
        let tri = &self.ordered[slot as usize];
        Some((t, Vec3::from((tri.v1 - tri.v0).cross(tri.v2 - tri.v0)).normalize_or(Vec3::Z)))
    }

    /// The ray through the 4-wide tree the point queries search (`Node4::entries`: four slab
    /// tests at once), nearest child first, each triangle by obvhs's Moller-Trumbore test: the
    /// nearest hit in [tmin, tmax) (its distance and slot in `ordered`; the first found of equal
    /// distances), or with `any`, the first hit found. The same hits as testing every triangle
    /// (tested); obvhs's traversal of the binary tree, used before, missed some of a ray along an
    /// axis from a point in the plane of a box's face.
    fn trace(&self, origin: Vec3, dir: Vec3, tmin: f32, tmax: f32, any: bool) -> Option<(f32, u32)> {
        if self.wide.is_empty() || !(tmin <= tmax) {
            return None;
        }
        let mut ray = Ray::new(origin.into(), dir.into(), tmin, tmax);
        let o = Vec3A::from(origin);
        let inv = Vec3A::ONE / Vec3A::from(dir);
        let mut best: Option<u32> = None;
        let mut stack = Stack::new();
        stack.push((0, 0, tmin));
        while let Some((index, count, near)) = stack.pop() {
            if near > ray.tmax {
                continue;
            }
            if count > 0 {
                for k in index..index + count {
                    let t = self.ordered[k as usize].intersect(&ray);
                    if t < ray.tmax {
                        best = Some(k);
                        ray.tmax = t;
                        if any {
                            return Some((t, k));
                        }
                    }
                }
                continue;
            }
            let node = &self.wide[index as usize];
            // The children the ray enters before its nearest hit so far.
            let (near, n) = node.nearest_last(node.entries(o, inv, tmin, ray.tmax).to_array(), |t| t <= ray.tmax && t < f32::INFINITY);
            for &entry in &near[..n] {
                stack.push(entry);
            }
        }
        best.map(|k| (ray.tmax, k))
    }

    /// Whether a ray leaving `origin` along `dir` meets the skin at any distance, for an origin
    /// that may lie on the skin itself (a root): a hit closer than `contact` counts only if the
    /// ray heads into the surface there; otherwise the search resumes past it.
    pub fn blocks_from(&self, origin: Vec3, dir: Vec3, contact: f32) -> bool {
        match self.first_hit(origin, dir, 0.0, f32::INFINITY) {
            None => false,
            Some((t, _)) if t > contact => true,
            Some((_, n)) if dir.dot(n) < 0.0 => true,
            Some(_) => self.occluded(origin, dir, contact, f32::INFINITY),
        }
    }
}

/// One hair segment: the capsule around the chord from CP `index` to CP `index + 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Capsule {
    pub a: Vec3A,
    pub b: Vec3A,
    pub radius: f32,
    /// The strand the segment belongs to.
    pub strand: u32,
    /// Global index of the segment's first CP.
    pub index: u32,
    /// Whether this is the last segment of its strand (it owns its far end).
    pub last: bool,
}

impl Boundable for Capsule {
    fn aabb(&self) -> Aabb {
        let r = Vec3A::splat(self.radius);
        Aabb::new(self.a.min(self.b) - r, self.a.max(self.b) + r)
    }
}

impl Capsule {
    /// Ray parameter of the closest approach of the ray (unit `dir`, t in [tmin, tmax]) to the
    /// segment, if it passes within the radius. A ray through the joint of a straight strand is
    /// counted once: the segment owns closest points with segment parameter in [0, 1), the last
    /// one also 1. (At a bent joint a ray inside the bend can count both segments: a known
    /// over-count of at most one crossing per joint.)
    #[inline]
    pub fn crossing(&self, origin: Vec3A, dir: Vec3A, tmin: f32, tmax: f32) -> Option<f32> {
        if !(tmin <= tmax) {
            return None;
        }
        let e = self.b - self.a;
        let w0 = origin - self.a;
        let (b, c, d, ee) = (dir.dot(e), e.dot(e), dir.dot(w0), e.dot(w0));
        let (t, s) = if c <= f32::MIN_POSITIVE {
            // A point-like segment (coincident CPs) is covered by its neighbour's end, unless it is
            // the strand's last: then the closest approach to its point.
            if !self.last {
                return None;
            }
            ((-d).clamp(tmin, tmax), 0.0)
        } else {
            let denom = c - b * b;
            // Line-line closest points, then clamp s, then t, then s again (Ericson 5.1.9).
            let s = if denom > 1e-7 * c { ((ee - d * b) / denom).clamp(0.0, 1.0) } else { 0.0 };
            let t = (s * b - d).clamp(tmin, tmax);
            (t, ((ee + t * b) / c).clamp(0.0, 1.0))
        };
        if s >= 1.0 && !self.last {
            return None;
        }
        let gap = w0 + dir * t - e * s;
        (gap.length_squared() <= self.radius * self.radius).then_some(t)
    }
}

/// Segments per chain of `HairBvh::for_few_rays`.
pub const FEW_RAYS_CHAIN: usize = 3;

/// An 8-wide BVH (obvhs `CwBvh`) over every hair segment, its leaves holding *chains*: runs of
/// up to `chain` consecutive segments of one strand, boxed together.
///
/// - For many rays (a bake, `new`): chains of one, medium build quality.
/// - For a few rays (a calibration, `for_few_rays`): chains of `FEW_RAYS_CHAIN`, the fastest
///   build. At the default 540,000 segments it builds in about 130 ms instead of 350 ms, and a
///   ray costs some 20 % more. (A binary tree of 4-segment chains built in 55 ms, but its scalar
///   traversal made a calibration ray 2.5 times as dear: 0.92 core-seconds for the default
///   groom's 81k calibration rays and build, against 0.55. A uniform grid of the segments, two
///   cells per segment, walked cell by cell along the ray, found exactly the same crossings but
///   did no better: side by side in one process it built in 180-230 ms against this tree's
///   210-340 ms, and its rays cost 0.9 to 1.5 times as much (some 10,000 instructions a ray, as
///   many as the bake's medium-quality tree, with more cache misses).)
///
/// Either way a traversal visits every crossed segment, so the crossings found, and every
/// transmittance, are the same whatever the tree.
pub struct HairBvh {
    bvh: CwBvh,
    /// Segments in BVH order: BVH primitive `p` is the chain `ordered[starts[p]..starts[p + 1]]`.
    ordered: Vec<Capsule>,
    starts: Vec<u32>,
}

/// A chain of segments as one BVH primitive (its box the union of theirs).
struct Chain<'a>(&'a [Capsule]);

impl Boundable for Chain<'_> {
    fn aabb(&self) -> Aabb {
        self.0.iter().fold(Aabb::empty(), |b, c| b.union(&c.aabb()))
    }
}

impl HairBvh {
    /// The BVH for many rays (a bake).
    pub fn new(hair: &Hair) -> Self {
        Self::build(hair, BvhBuildParams::medium_build(), 1)
    }

    /// The BVH for a few rays (a calibration). Results equal `new`'s; only the speed differs.
    pub fn for_few_rays(hair: &Hair) -> Self {
        Self::build(hair, BvhBuildParams::fastest_build(), FEW_RAYS_CHAIN)
    }

    fn build(hair: &Hair, params: BvhBuildParams, chain: usize) -> Self {
        let chain = chain.max(1);
        let mut capsules = Vec::with_capacity(hair.n_points());
        let mut chains = Vec::with_capacity(hair.n_points() / chain + hair.n_strands() + 1);
        for s in 0..hair.n_strands() {
            let range = hair.range(s);
            for i in range.start..range.end.saturating_sub(1) {
                if (i - range.start) % chain == 0 {
                    chains.push(capsules.len());
                }
                capsules.push(Capsule {
                    a: hair.points[i].into(),
                    b: hair.points[i + 1].into(),
                    radius: 0.5 * hair.widths[i].max(hair.widths[i + 1]),
                    strand: s as u32,
                    index: i as u32,
                    last: i + 2 == range.end,
                });
            }
        }
        if capsules.is_empty() {
            return HairBvh { bvh: CwBvh::default(), ordered: Vec::new(), starts: vec![0] };
        }
        chains.push(capsules.len());
        let prims: Vec<Chain> = chains.windows(2).map(|w| Chain(&capsules[w[0]..w[1]])).collect();
        let mut build_time = std::time::Duration::ZERO;
        let bvh = build_cwbvh(&prims, params, &mut build_time);
        let order = bvh.primitive_indices.clone();
        let mut ordered = Vec::with_capacity(capsules.len());
        let mut starts = Vec::with_capacity(prims.len() + 1);
        for &p in &order {
            starts.push(ordered.len() as u32);
            ordered.extend_from_slice(prims[p as usize].0);
        }
        starts.push(ordered.len() as u32);
        HairBvh { bvh, ordered, starts }
    }

    pub fn n_segments(&self) -> usize {
        self.ordered.len()
    }

    /// Calls `visit(capsule, t)` for every segment the ray (unit `dir`, t in [tmin, tmax])
    /// crosses, in no particular order, until `visit` returns false.
    pub fn for_each_crossing(&self, origin: Vec3, dir: Vec3, tmin: f32, tmax: f32, mut visit: impl FnMut(&Capsule, f32) -> bool) {
        if self.ordered.is_empty() {
            return;
        }
        // `+ 0.0` turns a -0.0 component into +0.0: obvhs's 8-wide box test takes the side of a
        // zero component from `< 0.0` but its inverse from `signum`, so a ray written as
        // (-1, -0, -0) missed every box.
        let (o, d) = (Vec3A::from(origin), Vec3A::from(dir) + Vec3A::ZERO);
        let ray = Ray::new(o, d, tmin, tmax);
        // Visits the crossings of primitive (chain) `p`; false once `visit` asked to stop.
        let mut chain = |p: usize| {
            for capsule in &self.ordered[self.starts[p] as usize..self.starts[p + 1] as usize] {
                if let Some(t) = capsule.crossing(o, d, tmin, tmax) {
                    if !visit(capsule, t) {
                        return false;
                    }
                }
            }
            true
        };
        let bvh = &self.bvh;
        let mut state = bvh.new_traversal(ray.direction);
        let mut node;
        // The traverse! macro's own loop ignores a plain `break`: leave through the label.
        'traversal: {
            obvhs::traverse!(bvh, node, state, node.intersect_ray(&ray, state.oct_inv4), {
                if !chain(state.primitive_id as usize) {
                    break 'traversal;
                }
            });
        }
    }

    /// The nearest crossing along the ray, skipping segments `skip` rejects: a plain closest-hit
    /// traversal of the same BVH (for comparison with the all-crossings traversal).
    pub fn first_crossing(&self, origin: Vec3, dir: Vec3, tmin: f32, tmax: f32, skip: impl Fn(&Capsule) -> bool) -> Option<f32> {
        if self.ordered.is_empty() {
            return None;
        }
        let (o, d) = (Vec3A::from(origin), Vec3A::from(dir) + Vec3A::ZERO);
        let ray = Ray::new(o, d, tmin, tmax);
        let mut hit = obvhs::ray::RayHit::none();
        let nearest = |ray: &Ray, p: usize| {
            self.ordered[self.starts[p] as usize..self.starts[p + 1] as usize]
                .iter()
                .filter(|c| !skip(c))
                .filter_map(|c| c.crossing(o, d, ray.tmin, ray.tmax))
                .fold(f32::INFINITY, f32::min)
        };
        self.bvh.ray_traverse(ray, &mut hit, nearest).then_some(hit.t)
    }
}

/// Barycentric weights of the point of triangle `tri` nearest to `p` (Ericson 5.1.5), valid for
/// degenerate triangles too (they reduce to their longest edge or a point).
fn closest_on_triangle(p: Vec3A, tri: &Triangle) -> Vec3 {
    let (a, b, c) = (tri.v0, tri.v1, tri.v2);
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return Vec3::X;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return Vec3::Y;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return Vec3::new(1.0 - v, v, 0.0);
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return Vec3::Z;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return Vec3::new(1.0 - w, 0.0, w);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return Vec3::new(0.0, 1.0 - w, w);
    }
    let denom = va + vb + vc;
    if !(denom > 0.0) || !denom.is_finite() {
        // Degenerate (zero-area) triangle that reached the face region: take the best edge.
        return nearest_on_edges(p, a, b, c);
    }
    let (v, w) = (vb / denom, vc / denom);
    Vec3::new(1.0 - v - w, v, w)
}

fn nearest_on_edges(p: Vec3A, a: Vec3A, b: Vec3A, c: Vec3A) -> Vec3 {
    let on = |x: Vec3A, y: Vec3A| {
        let e = y - x;
        let len2 = e.length_squared();
        let t = if len2 > 0.0 { ((p - x).dot(e) / len2).clamp(0.0, 1.0) } else { 0.0 };
        (t, (x + e * t).distance_squared(p))
    };
    let (tab, dab) = on(a, b);
    let (tbc, dbc) = on(b, c);
    let (tca, dca) = on(c, a);
    if dab <= dbc && dab <= dca {
        Vec3::new(1.0 - tab, tab, 0.0)
    } else if dbc <= dca {
        Vec3::new(0.0, 1.0 - tbc, tbc)
    } else {
        Vec3::new(tca, 0.0, 1.0 - tca)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_order_interleaves_x_then_y_then_z() {
        // The corners of a cube in index order z, y, x (binary zyx), listed shuffled: Z order is
        // their binary order. Non-finite points go first, as the lower corner, in index order.
        let corners: Vec<Vec3> = (0..8).map(|c| Vec3::new((c & 1) as f32, ((c >> 1) & 1) as f32, (c >> 2) as f32)).collect();
        let shuffled = [5usize, 2, 7, 0, 3, 6, 1, 4];
        let mut points: Vec<Vec3> = shuffled.iter().map(|&c| corners[c]).collect();
        let order: Vec<usize> = morton_order(&points).into_iter().map(|i| shuffled[i as usize]).collect();
        assert_eq!(order, (0..8).collect::<Vec<_>>());
        // Finer: x = 0.5 (quantised to 2^20 - 1, all of x's bits below 20) comes after x = 0 but
        // before y = 0.5, whose bits interleave one place higher.
        points = vec![Vec3::new(0.0, 0.5, 0.0), Vec3::new(0.5, 0.0, 0.0), Vec3::ZERO, Vec3::ONE];
        assert_eq!(morton_order(&points), vec![2, 1, 0, 3]);
        points.extend([Vec3::NAN, Vec3::new(f32::INFINITY, 0.0, 0.0)]);
        assert_eq!(morton_order(&points), vec![2, 4, 5, 1, 0, 3]);
        assert!(morton_order(&[]).is_empty());
        assert_eq!(morton_order(&[Vec3::NAN]), vec![0]);
    }

    #[test]
    fn within_says_what_the_closest_point_search_says() {
        let mesh = Mesh::torus(1.0, 0.3, 24, 12);
        let bvh = SkinBvh::new(&mesh);
        let mut agree = (0, 0);
        for i in 0..4000u64 {
            let h = |k: u64| (crate::sampling::splitmix(i * 31 + k) >> 40) as f32 / (1u64 << 24) as f32;
            let p = Vec3::new(3.0 * h(1) - 1.5, 3.0 * h(2) - 1.5, h(3) - 0.5);
            for d in [0.0, 1e-3, 0.01, 0.05, 0.2, 1.0, f32::INFINITY, f32::NAN, -0.05] {
                let within = bvh.within(p, d);
                assert_eq!(within, bvh.closest_point(p, d).is_some(), "{p} within {d}");
                if within { agree.0 += 1 } else { agree.1 += 1 }
            }
        }
        assert!(agree.0 > 1000 && agree.1 > 1000, "both answers come up: {agree:?}");
        assert!(!bvh.within(Vec3::NAN, 1.0));
        assert!(!SkinBvh::new(&Mesh { positions: vec![], normals: vec![], triangles: vec![] }).within(Vec3::ZERO, 1.0));
    }

    /// The distance from `p` to the mesh, in f64 and without `closest_on_triangle`: per
    /// triangle, the foot of the perpendicular on its plane when it falls inside (same side of
    /// all three edges), else the nearest of its three edges.
    fn brute_force(mesh: &Mesh, p: Vec3) -> f32 {
        use glam::DVec3;
        let p = p.as_dvec3();
        let segment = |a: DVec3, b: DVec3| {
            let e = b - a;
            let t = if e.length_squared() > 0.0 { ((p - a).dot(e) / e.length_squared()).clamp(0.0, 1.0) } else { 0.0 };
            (a + e * t).distance(p)
        };
        (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c] = mesh.corners(t).map(|v| v.as_dvec3());
                let n = (b - a).cross(c - a);
                let edges = segment(a, b).min(segment(b, c)).min(segment(c, a));
                if n.length_squared() == 0.0 {
                    return edges;
                }
                let q = p - n * ((p - a).dot(n) / n.length_squared());
                let inside = [(a, b), (b, c), (c, a)].iter().all(|&(x, y)| (y - x).cross(q - x).dot(n) >= 0.0);
                if inside { q.distance(p).min(edges) } else { edges }
            })
            .fold(f64::INFINITY, f64::min) as f32
    }

    /// Squared distance from `p` to mesh triangle `t` by the closest-point test alone.
    fn triangle_distance2(mesh: &Mesh, t: usize, p: Vec3) -> f32 {
        let q = Vec3A::from(p);
        let [a, b, c] = mesh.corners(t).map(Vec3A::from);
        let w = closest_on_triangle(q, &Triangle { v0: a, v1: b, v2: c });
        (a * w.x + b * w.y + c * w.z).distance_squared(q)
    }

    /// The triangle every triangle's own test finds nearest to `p`, ties to the lowest index.
    fn nearest_by_every_triangle(mesh: &Mesh, p: Vec3) -> usize {
        let d2 = |t: usize| triangle_distance2(mesh, t, p);
        (0..mesh.triangles.len()).fold(0, |best, t| if d2(t) < d2(best) { t } else { best })
    }

    #[test]
    fn closest_point_matches_brute_force() {
        let mesh = Mesh::torus(1.0, 0.35, 24, 12);
        let bvh = SkinBvh::new(&mesh);
        let mut seed = 12345u64;
        for _ in 0..300 {
            let mut next = || {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((seed >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            };
            let p = Vec3::new(next(), next(), next() * 0.5);
            let hit = bvh.closest_point(p, f32::INFINITY).unwrap();
            let expect = brute_force(&mesh, p);
            assert!((hit.distance - expect).abs() < 1e-5, "{p}: {} vs {expect}", hit.distance);
            // The same triangle as every triangle's own test, ties to the lowest index.
            let argmin = nearest_by_every_triangle(&mesh, p);
            assert_eq!(hit.triangle as usize, argmin, "{p}");
            assert!((mesh.point(hit.triangle as usize, hit.bary).distance(p) - expect).abs() < 1e-5);
        }
    }

    #[test]
    fn bounded_query_finds_nothing_beyond_its_bound() {
        let mesh = Mesh::sphere(1.0, 16, 8);
        let bvh = SkinBvh::new(&mesh);
        assert!(bvh.closest_point(Vec3::new(0.0, 0.0, 3.0), 1.5).is_none());
        let hit = bvh.closest_point(Vec3::new(0.0, 0.0, 3.0), 2.5).unwrap();
        assert!((hit.distance - 2.0).abs() < 1e-5);
        assert!(bvh.closest_point(Vec3::NAN, 1.0).is_none());
        // A tree that is one leaf; and ties to the lower triangle: two copies of a triangle.
        let one = Mesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], normals: vec![Vec3::Z; 3], triangles: vec![[0, 1, 2]] };
        let hit = SkinBvh::new(&one).closest_point(Vec3::new(0.25, 0.25, 2.0), f32::INFINITY).unwrap();
        assert_eq!((hit.triangle, hit.distance), (0, 2.0));
        let twice = Mesh { triangles: vec![[0, 1, 2], [0, 1, 2], [0, 1, 2]], ..one.clone() };
        assert_eq!(SkinBvh::new(&twice).closest_point(Vec3::new(0.25, 0.25, -1.0), f32::INFINITY).unwrap().triangle, 0);
        // A point so far that every squared distance overflows: still an answer, and no endless
        // descent (the search must never follow a node's unused lanes).
        let far = Vec3::new(1e20, 0.0, 0.0);
        assert!(bvh.closest_point(far, f32::INFINITY).is_some());
        assert!(SkinBvh::new(&one).closest_point(far, f32::INFINITY).is_some());
    }

    #[test]
    fn skin_rays_hit_what_brute_force_hits() {
        // A torus (self-occluding, curved) and a flat grid (axis-aligned, flat boxes), rays from
        // inside and around them and from points on them, some along the axes (zero and
        // negative-zero components, origins in the planes of box faces): every nearest hit
        // distance and every occlusion answer is brute force's, bit for bit. (obvhs's traversal
        // of the binary tree, used before, missed 15 of these rays' hits and put 4 a bit off.)
        let n = 8u32;
        let grid_points = (0..=n).flat_map(|y| (0..=n).map(move |x| Vec3::new(x as f32 / n as f32 - 0.5, y as f32 / n as f32 - 0.5, 0.0))).collect();
        let grid_triangles = (0..n).flat_map(|y| (0..n).flat_map(move |x| {
            let v = y * (n + 1) + x;
            [[v, v + 1, v + n + 2], [v, v + n + 2, v + n + 1]]
        })).collect();
        for mesh in [Mesh::torus(1.0, 0.35, 96, 48), Mesh::new(grid_points, grid_triangles).unwrap()] {
            let bvh = SkinBvh::new(&mesh);
            let (mut hits, mut occluded) = (0, 0);
            for i in 0..20_000u64 {
                let r = crate::sampling::uniforms(i, 0);
                let origin = if i % 3 == 0 {
                    // On the surface, as the bake's roots and the lights' skin rays start.
                    mesh.point((i as usize / 3) % mesh.triangles.len(), Vec3::new(r[6], r[7], 1.0 - r[6] - r[7]).max(Vec3::ZERO) / (r[6] + r[7]).max(1.0))
                } else {
                    Vec3::new(r[0], r[1], r[2]) * 3.0 - 1.5
                };
                let dir = match i % 7 {
                    0 => [Vec3::X, Vec3::NEG_Y, Vec3::Z, Vec3::new(-0.0, -0.0, -1.0)][(i / 7) as usize % 4],
                    _ => (Vec3::new(r[3], r[4], r[5]) * 2.0 - 1.0).normalize_or(Vec3::Z),
                };
                let (tmin, tmax) = if i % 5 == 0 { (0.0, f32::INFINITY) } else { (r[8] * 0.2, 0.2 + r[9] * 3.0) };
                let wide = bvh.first_hit(origin, dir, tmin, tmax);
                // Brute force: obvhs's triangle test on every triangle.
                let ray = Ray::new(origin.into(), dir.into(), tmin, tmax);
                let brute = bvh.ordered.iter().map(|t| t.intersect(&ray)).fold(f32::INFINITY, f32::min);
                let brute = (brute < tmax).then_some(brute);
                assert_eq!(wide.map(|h| h.0), brute, "ray {i} from {origin} along {dir}");
                assert_eq!(bvh.occluded(origin, dir, tmin, tmax), brute.is_some(), "ray {i}");
                hits += usize::from(wide.is_some());
                occluded += usize::from(bvh.occluded(origin, dir, tmin, tmax));
            }
            assert!(hits > 1000 && occluded == hits, "{hits} hits, {occluded} occluded");
        }
    }

    #[test]
    fn hair_rays_cross_what_brute_force_crosses_also_along_the_axes() {
        // Strands of a small groom; rays from CPs and from points in the planes of CPs, along
        // the axes (zero and negative-zero components) and in random directions: the crossings
        // every tree visits are brute force's over all capsules.
        let mesh = Mesh::torus(1.0, 0.35, 32, 16);
        let hair = crate::strands::groom::grow(&mesh, &crate::strands::groom::GroomParams { strands: 300, cps_per_strand: 6, length: 0.3, length_variation: 0.2, tilt: 0.5, comb: Vec3::NEG_Z, gravity: 0.5, curl_radius: 0.0, curl_turns: 0.0, root_width: 0.02, tip_width: 0.01, seed: 3 });
        let capsules: Vec<Capsule> = (0..hair.n_strands()).flat_map(|s| {
            let r = hair.range(s);
            let hair = &hair;
            (r.start..r.end - 1).map(move |i| Capsule { a: hair.points[i].into(), b: hair.points[i + 1].into(), radius: 0.5 * hair.widths[i].max(hair.widths[i + 1]), strand: s as u32, index: i as u32, last: i + 2 == r.end })
        }).collect();
        let axes = [Vec3::X, Vec3::NEG_X, Vec3::Y, Vec3::NEG_Y, Vec3::Z, Vec3::NEG_Z, Vec3::new(-0.0, -0.0, -1.0), Vec3::new(1.0, -0.0, 0.0)];
        for bvh in [HairBvh::new(&hair), HairBvh::for_few_rays(&hair)] {
            let mut total = 0;
            for i in 0..4000u64 {
                let r = crate::sampling::uniforms(i, 0);
                let p = hair.points[(i as usize * 7) % hair.n_points()];
                // A CP itself, or a point sharing one of its coordinates (the plane of a box face).
                let origin = match i % 3 {
                    0 => p,
                    1 => Vec3::new(p.x, r[0] * 3.0 - 1.5, r[1] * 3.0 - 1.5),
                    _ => Vec3::new(r[0] * 3.0 - 1.5, r[1] * 3.0 - 1.5, p.z),
                };
                let dir = if i % 2 == 0 { axes[(i / 2) as usize % axes.len()] } else { (Vec3::new(r[2], r[3], r[4]) * 2.0 - 1.0).normalize_or(Vec3::Z) };
                let (tmin, tmax) = (0.001, 5.0);
                let mut seen: Vec<u32> = Vec::new();
                bvh.for_each_crossing(origin, dir, tmin, tmax, |c, _| {
                    seen.push(c.index);
                    true
                });
                seen.sort_unstable();
                let (o, d) = (Vec3A::from(origin), Vec3A::from(dir) + Vec3A::ZERO);
                let mut brute: Vec<u32> = capsules.iter().filter(|c| c.crossing(o, d, tmin, tmax).is_some()).map(|c| c.index).collect();
                brute.sort_unstable();
                assert_eq!(seen, brute, "ray {i} from {origin} along {dir}");
                total += brute.len();
            }
            assert!(total > 1000, "{total} crossings");
        }
    }

    #[test]
    fn skin_rays_hit_the_sphere_where_expected() {
        let bvh = SkinBvh::new(&Mesh::sphere(1.0, 64, 32));
        let (t, n) = bvh.first_hit(Vec3::new(0.0, 0.0, 3.0), Vec3::NEG_Z, 0.0, 10.0).unwrap();
        assert!((t - 2.0).abs() < 1e-3 && n.z > 0.99, "{t} {n}");
        // From a point on the surface: into the sphere is blocked, out of it is not.
        let on = Vec3::new(0.0, 0.0, 1.0);
        assert!(bvh.blocks_from(on, Vec3::new(0.3, 0.0, -1.0).normalize(), 1e-4));
        assert!(!bvh.blocks_from(on, Vec3::new(0.3, 0.0, 1.0).normalize(), 1e-4));
        assert!(bvh.occluded(Vec3::new(0.0, 0.0, 3.0), Vec3::NEG_Z, 0.0, 10.0));
        assert!(!bvh.occluded(Vec3::new(0.0, 0.0, 3.0), Vec3::NEG_Z, 0.0, 1.5));
        assert!(!bvh.occluded(Vec3::new(0.0, 0.0, 3.0), Vec3::Z, 0.0, 10.0));
    }

    #[test]
    fn every_crossing_is_visited_once() {
        // Ten parallel strands of 4 segments along x, spaced along y; a ray along y crosses each
        // once, also through the joints at x = 1 (not twice).
        let strands: Vec<Vec<Vec3>> = (0..10)
            .map(|k| (0..5).map(|i| Vec3::new(i as f32 * 0.5, k as f32 * 0.1, 0.0)).collect())
            .collect();
        let hair = Hair::from_strands(&strands, 0.02);
        // The same answers from the bake's tree and the calibration's chains.
        for bvh in [HairBvh::new(&hair), HairBvh::for_few_rays(&hair)] {
            assert_eq!(bvh.n_segments(), 40);
            for x in [0.25f32, 1.0, 1.5] {
                let mut hits = Vec::new();
                bvh.for_each_crossing(Vec3::new(x, -1.0, 0.0), Vec3::Y, 0.0, 10.0, |c, t| {
                    hits.push((c.strand, t));
                    true
                });
                hits.sort_by(|a, b| a.0.cmp(&b.0));
                assert_eq!(hits.iter().map(|h| h.0).collect::<Vec<_>>(), (0..10).collect::<Vec<u32>>(), "x = {x}");
                for (k, t) in hits {
                    assert!((t - (1.0 + 0.1 * k as f32)).abs() < 1e-4);
                }
            }
            // The same along -y written with negative zeros, (-0, -1, -0), from the other side.
            let mut back = Vec::new();
            bvh.for_each_crossing(Vec3::new(1.0, 2.0, 0.0), -Vec3::Y, 0.0, 10.0, |c, _| {
                back.push(c.strand);
                true
            });
            back.sort_unstable();
            assert_eq!(back, (0..10).collect::<Vec<u32>>());
            assert!(bvh.first_crossing(Vec3::new(1.0, 2.0, 0.0), -Vec3::Y, 0.0, 10.0, |_| false).is_some());
            // Stopping early visits fewer.
            let mut n = 0;
            bvh.for_each_crossing(Vec3::new(0.25, -1.0, 0.0), Vec3::Y, 0.0, 10.0, |_, _| {
                n += 1;
                n < 3
            });
            assert_eq!(n, 3);
            // A ray range that stops short, and one that misses.
            let mut n = 0;
            bvh.for_each_crossing(Vec3::new(0.25, -1.0, 0.0), Vec3::Y, 0.0, 1.25, |_, _| {
                n += 1;
                true
            });
            assert_eq!(n, 3);
            let first = bvh.first_crossing(Vec3::new(0.25, -1.0, 0.0), Vec3::Y, 0.0, 10.0, |c| c.strand == 0).unwrap();
            assert!((first - 1.1).abs() < 1e-4, "{first}");
            assert!(bvh.first_crossing(Vec3::new(0.25, -1.0, 0.5), Vec3::Y, 0.0, 10.0, |_| false).is_none());
        }
    }

    #[test]
    fn hostile_meshes_and_points_give_the_brute_force_triangle() {
        // Random soups of 1-60 triangles at scales from 1e-6 to 1e15 (degenerate ones among
        // them), queried from points at those scales: the search names the triangle every
        // triangle's own test names (ties to the lowest index), bounded or not. At 1e20, where
        // squared distances overflow to infinity (and some to NaN), it still ends.
        let mut seed = 99u64;
        let mut next = move || {
            seed = crate::sampling::splitmix(seed);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..300 {
            let scale = [1e-6f32, 1.0, 1e3, 1e15, 1e20][case % 5];
            let coordinate = |next: &mut dyn FnMut() -> f64| ((next() * 2.0 - 1.0) as f32) * scale * if next() < 0.1 { 0.0 } else { 1.0 };
            let n = 1 + case % 60;
            let positions: Vec<Vec3> = (0..3 * n).map(|_| Vec3::new(coordinate(&mut next), coordinate(&mut next), coordinate(&mut next))).collect();
            let triangles: Vec<[u32; 3]> = (0..n as u32).map(|t| [3 * t, 3 * t + 1, if next() < 0.1 { 3 * t } else { 3 * t + 2 }]).collect();
            let mesh = Mesh { normals: vec![Vec3::Z; positions.len()], positions, triangles };
            let bvh = SkinBvh::new(&mesh);
            for _ in 0..8 {
                let p = Vec3::new(coordinate(&mut next), coordinate(&mut next), coordinate(&mut next)) * 2.0;
                if scale > 1e15 {
                    let _ = bvh.closest_point(p, f32::INFINITY);
                    continue;
                }
                let argmin = nearest_by_every_triangle(&mesh, p);
                let hit = bvh.closest_point(p, f32::INFINITY).expect("a finite point always has a nearest triangle");
                assert_eq!(hit.triangle as usize, argmin, "case {case}, {p}");
                let bound = triangle_distance2(&mesh, argmin, p).sqrt();
                if bound.is_finite() {
                    assert_eq!(bvh.closest_point(p, bound * 1.001).map(|h| h.triangle as usize), Some(argmin), "case {case}, {p}");
                }
            }
        }
    }

    #[test]
    fn degenerate_triangles_give_finite_weights() {
        let z = Vec3A::ZERO;
        for tri in [
            Triangle { v0: z, v1: z, v2: z },
            Triangle { v0: z, v1: Vec3A::X, v2: Vec3A::X * 2.0 },
            Triangle { v0: z, v1: Vec3A::X, v2: z },
        ] {
            for p in [Vec3A::new(0.5, 1.0, 0.0), Vec3A::new(3.0, 0.0, 0.0), Vec3A::new(-1.0, -1.0, 1.0)] {
                let b = closest_on_triangle(p, &tri);
                assert!(b.is_finite() && (b.x + b.y + b.z - 1.0).abs() < 1e-5, "{b}");
            }
        }
    }
}
