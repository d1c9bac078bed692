//! The bake file (`.hbake`): per-CP N_O and h_O with everything needed to check that they belong
//! to the scene being rendered. The layout is documented in `proto/bake-format.md`; this module
//! encodes and decodes bytes (no I/O) and checks every field on the way in.

use super::{Attributes, Source};
use glam::Vec3;

pub const MAGIC: &[u8; 8] = b"HAIRBAKE";
/// The version written. Version 1 files (no skin bent normals) are still read.
pub const VERSION: u32 = 2;
pub const HEADER_LEN: usize = 128;
const CHECKSUM_LEN: usize = 32;
const CP_LEN: usize = 28;
/// Bytes per skin vertex: its visibility, and (since version 2) its bent normal.
const SKIN_LEN: usize = 16;

/// The header fields of a bake.
#[derive(Clone, Debug, PartialEq)]
pub struct BakeInfo {
    pub source: Source,
    /// blake3 of the bake's inputs (skin, hair, occlusion parameters and the files they name).
    pub scene_hash: [u8; 32],
    /// K rays per CP (0 for the skin source).
    pub rays: u32,
    pub rho: f32,
    pub inner_radius: f32,
    /// AO radius of the ray-traced source (infinite for none, 0 for the skin source).
    pub ao_radius: f32,
    pub opacity: f32,
    /// Layer thickness of the skin source (0 for the ray-traced source).
    pub layer_thickness: f32,
    pub mean_residual: f32,
    pub max_residual: f32,
    /// The calibration the bake was made with (`calibrate`); all zero for none.
    pub calibration: Calibration,
}

/// A bake's calibration against traced rays (`bake::calibrate`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Calibration {
    /// CPs traced for the skin source's height table (0: the seed's linear map, or a ray-traced
    /// bake, whose heights are traced anyway).
    pub height_cps: u32,
    /// Skin vertices traced for the skin visibility (0: none; the model's value is used).
    pub skin_points: u32,
    /// The area-weighted mean of their traced cosine-weighted visibilities (`Bake::skin`), in
    /// [0, 1].
    pub skin_visibility: f32,
    /// CPs the density (the header's rho) was fitted on (0: rho as the scene gave it).
    pub density_cps: u32,
    /// Their mean first moment of visibility about N_O, traced and of the model at the fitted
    /// rho, in [-1, 1].
    pub traced_moment: f32,
    pub model_moment: f32,
    /// The optical depth of the slab the skin's shading lobe models (`calibrate::skin_depth`), in
    /// [0, 16]; 0 also in a file made before it was traced (and for none): the plain diffuse map.
    pub skin_depth: f32,
}

impl Calibration {
    /// The skin visibility to shade with, if the bake measured one.
    pub fn skin(&self) -> Option<f32> {
        (self.skin_points > 0).then_some(self.skin_visibility)
    }

    /// The optical depth of the skin's slab: the traced one, or 0 (the diffuse map).
    pub fn depth(&self) -> f32 {
        if self.skin_points > 0 { self.skin_depth } else { 0.0 }
    }

    /// Whether rho was fitted to traced rays.
    pub fn fitted_density(&self) -> bool {
        self.density_cps > 0
    }
}

/// A whole bake: header, strand layout, CP positions and attributes.
#[derive(Clone, Debug, PartialEq)]
pub struct Bake {
    pub info: BakeInfo,
    /// Strand offsets, as `Hair::starts`.
    pub starts: Vec<u32>,
    pub positions: Vec<Vec3>,
    pub attributes: Attributes,
    /// The calibrated cosine-weighted visibility of each skin vertex (`calibrate`), in [0, 1];
    /// empty for none.
    pub skin: Vec<f32>,
    /// The calibrated bent normal of each skin vertex (unit, in the pose of the skin the bake was
    /// made on; `calibrate::SkinCalibration::bent`), the axis of its shading lobe; as long as
    /// `skin`, or empty (a version 1 file: the skin is shaded along its normals).
    pub skin_bent: Vec<Vec3>,
}

/// Everything a bake file can get wrong, each with its own message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BakeFileError {
    #[error("truncated: {0} bytes, shorter than the {min} bytes of header and checksum", min = HEADER_LEN + CHECKSUM_LEN)]
    TooShort(usize),
    #[error("not a hairbake bake file (bad magic)")]
    BadMagic,
    #[error("bake format version {found}, this hairbake reads versions 1 and {VERSION}")]
    WrongVersion { found: u32 },
    #[error("unknown source code {0}")]
    BadSource(u32),
    #[error("truncated or padded: header says {strands} strands, {points} points and {skin_vertices} skin vertices, so {expected} bytes, but the file has {actual}")]
    WrongLength { strands: u64, points: u64, skin_vertices: u32, expected: u64, actual: u64 },
    #[error("checksum mismatch: the file is corrupted")]
    BadChecksum,
    #[error("strand offsets are not increasing from 0 to the point count")]
    BadStarts,
    #[error("control point {0} has a non-finite or out-of-range value")]
    BadValue(usize),
    #[error("skin vertex {0}'s bent normal is not a finite unit vector")]
    BadSkinNormal(usize),
    #[error("the calibration's {0} {1} is out of its range")]
    BadCalibration(&'static str, f32),
    #[error("the header's {0} {1} is out of its range")]
    BadHeader(&'static str, f32),
    #[error("baked from a different scene (scene hash {found}, the scene's is {expected}): re-bake")]
    SceneMismatch { found: String, expected: String },
}

/// Writes `bake` as JSON: `{"scene_hash", "source", "rays", "control_points": [{"strand",
/// "index", "position", "n_o", "h_o"}, ...]}`, streamed (no copy of the bake).
pub fn write_json(bake: &Bake, out: impl std::io::Write) -> serde_json::Result<()> {
    use serde::ser::{SerializeSeq, SerializeStruct};
    struct Points<'a>(&'a Bake);
    impl serde::Serialize for Points<'_> {
        fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            #[derive(serde::Serialize)]
            struct Cp {
                strand: usize,
                index: usize,
                position: [f32; 3],
                n_o: [f32; 3],
                h_o: f32,
            }
            let b = self.0;
            let mut seq = s.serialize_seq(Some(b.positions.len()))?;
            for strand in 0..b.starts.len().saturating_sub(1) {
                for (index, k) in (b.starts[strand] as usize..b.starts[strand + 1] as usize).enumerate() {
                    let (position, n_o, h_o) = (b.positions[k].to_array(), b.attributes.n_o[k].to_array(), b.attributes.h_o[k]);
                    seq.serialize_element(&Cp { strand, index, position, n_o, h_o })?;
                }
            }
            seq.end()
        }
    }
    struct Dump<'a>(&'a Bake);
    impl serde::Serialize for Dump<'_> {
        fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            let i = &self.0.info;
            let mut st = s.serialize_struct("Bake", 4)?;
            st.serialize_field("scene_hash", &hex(&i.scene_hash))?;
            st.serialize_field("source", &i.source)?;
            st.serialize_field("rays", &i.rays)?;
            st.serialize_field("control_points", &Points(self.0))?;
            st.end()
        }
    }
    serde_json::to_writer(out, &Dump(bake))
}

impl Bake {
    /// A summary of the bake for people: source, scene hash, counts, occlusion and fit.
    pub fn summary(&self) -> String {
        let (i, n) = (&self.info, self.positions.len());
        let mean_h = self.attributes.h_o.iter().map(|&h| f64::from(h)).sum::<f64>() / n.max(1) as f64 + 0.0;
        let rays = if i.rays > 0 { format!(", {} rays per CP", i.rays) } else { String::new() };
        let mut out = format!(
            "  source        {:?}{rays}\n  scene hash    {}\n  strands       {}\n  CPs           {n}\n  occlusion     rho {}, inner radius {}\n",
            i.source,
            hex(&i.scene_hash),
            self.starts.len().saturating_sub(1),
            i.rho,
            i.inner_radius
        );
        if i.source == Source::Raytrace {
            let radius = if i.ao_radius.is_finite() { format!("{}", i.ao_radius) } else { "none".into() };
            out += &format!("  AO radius     {radius}\n  h_O fit       mean residual {:.4}, max {:.4}\n", i.mean_residual, i.max_residual);
        } else if i.calibration.height_cps > 0 {
            out += &format!("  heights       calibrated on {} traced CPs\n", i.calibration.height_cps);
        } else {
            out += &format!("  layer         thickness {:.4}\n", i.layer_thickness);
        }
        let c = &i.calibration;
        if c.fitted_density() {
            out += &format!("  density       rho fitted on {} CPs: first moment {:.4} traced, {:.4} model\n", c.density_cps, c.traced_moment, c.model_moment);
        }
        if let Some(v) = i.calibration.skin() {
            out += &format!("  skin          visibility {v:.4} (area-weighted mean of {} traced vertices), slab depth {:.3}\n", i.calibration.skin_points, i.calibration.depth());
        }
        out + &format!("  mean h_O      {mean_h:.4}")
    }
}

pub fn hex(hash: &[u8; 32]) -> String {
    hash.iter().map(|b| format!("{b:02x}")).collect()
}

/// Encodes a bake.
pub fn encode(bake: &Bake) -> Vec<u8> {
    assert!(
        bake.attributes.n_o.len() == bake.positions.len() && bake.attributes.h_o.len() == bake.positions.len(),
        "one N_O and h_O per position"
    );
    let n_points = bake.positions.len();
    let n_strands = bake.starts.len().saturating_sub(1);
    // An empty groom may come with no offsets at all; the file always holds S + 1 of them.
    let starts: &[u32] = if bake.starts.is_empty() { &[0] } else { &bake.starts };
    let mut out = Vec::with_capacity(HEADER_LEN + 4 * bake.starts.len() + CP_LEN * n_points + SKIN_LEN * bake.skin.len() + CHECKSUM_LEN);
    let i = &bake.info;
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(match i.source { Source::Skin => 0u32, Source::Raytrace => 1, Source::Auto => unreachable!("a bake holds a resolved source (bake::choose)") }).to_le_bytes());
    out.extend_from_slice(&(n_strands as u64).to_le_bytes());
    out.extend_from_slice(&(n_points as u64).to_le_bytes());
    out.extend_from_slice(&i.scene_hash);
    out.extend_from_slice(&i.rays.to_le_bytes());
    for v in [i.rho, i.inner_radius, i.ao_radius, i.opacity, i.layer_thickness, i.mean_residual, i.max_residual] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let c = &i.calibration;
    out.extend_from_slice(&c.height_cps.to_le_bytes());
    out.extend_from_slice(&c.skin_points.to_le_bytes());
    out.extend_from_slice(&c.skin_visibility.to_le_bytes());
    out.extend_from_slice(&c.density_cps.to_le_bytes());
    out.extend_from_slice(&c.traced_moment.to_le_bytes());
    out.extend_from_slice(&c.model_moment.to_le_bytes());
    out.extend_from_slice(&(bake.skin.len() as u32).to_le_bytes());
    out.extend_from_slice(&c.skin_depth.to_le_bytes());
    out.resize(HEADER_LEN, 0);
    for s in starts {
        out.extend_from_slice(&s.to_le_bytes());
    }
    for k in 0..n_points {
        let (p, n) = (bake.positions[k], bake.attributes.n_o[k]);
        for v in [p.x, p.y, p.z, n.x, n.y, n.z, bake.attributes.h_o[k]] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    for v in &bake.skin {
        out.extend_from_slice(&v.to_le_bytes());
    }
    // A bake without bent normals (read from a version 1 file) is written with their place held
    // by zeros, which read back as "none".
    assert!(bake.skin_bent.is_empty() || bake.skin_bent.len() == bake.skin.len(), "a bent normal per skin vertex, or none");
    let bent = !bake.skin_bent.is_empty();
    for k in 0..bake.skin.len() {
        let b = if bent { bake.skin_bent[k] } else { Vec3::ZERO };
        for v in [b.x, b.y, b.z] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    let sum = blake3::hash(&out);
    out.extend_from_slice(sum.as_bytes());
    out
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}
fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

/// Whether `bytes` end with the checksum of the rest (what a copy fetched from a shared store
/// is checked by before it is kept; `decode` checks everything else).
pub fn intact(bytes: &[u8]) -> bool {
    bytes.len() >= HEADER_LEN + CHECKSUM_LEN && {
        let body_end = bytes.len() - CHECKSUM_LEN;
        blake3::hash(&bytes[..body_end]).as_bytes() == &bytes[body_end..]
    }
}

/// Decodes and checks a bake; with `expected_scene`, also that it was baked from that scene.
/// Checks, in order: length, magic, version, source, the length the counts imply (for the
/// file's version), the checksum, the header's and the calibration's ranges, the strand offsets,
/// every CP value, every skin visibility and (version 2) bent normal, and the scene hash.
pub fn decode(bytes: &[u8], expected_scene: Option<&[u8; 32]>) -> Result<Bake, BakeFileError> {
    if bytes.len() < HEADER_LEN + CHECKSUM_LEN {
        return Err(BakeFileError::TooShort(bytes.len()));
    }
    if &bytes[0..8] != MAGIC {
        return Err(BakeFileError::BadMagic);
    }
    let version = u32_at(bytes, 8);
    if version != 1 && version != VERSION {
        return Err(BakeFileError::WrongVersion { found: version });
    }
    let source = match u32_at(bytes, 12) {
        0 => Source::Skin,
        1 => Source::Raytrace,
        other => return Err(BakeFileError::BadSource(other)),
    };
    let (strands, points, skin_vertices) = (u64_at(bytes, 16), u64_at(bytes, 24), u32_at(bytes, 120));
    // In u128, so absurd counts cannot overflow; compared before anything is allocated.
    let skin_len = if version == 1 { 4 } else { SKIN_LEN as u128 };
    let expected = HEADER_LEN as u128 + 4 * (u128::from(strands) + 1) + CP_LEN as u128 * u128::from(points) + skin_len * u128::from(skin_vertices) + CHECKSUM_LEN as u128;
    if expected != bytes.len() as u128 {
        return Err(BakeFileError::WrongLength {
            strands,
            points,
            skin_vertices,
            expected: expected.min(u128::from(u64::MAX)) as u64,
            actual: bytes.len() as u64,
        });
    }
    let body_end = bytes.len() - CHECKSUM_LEN;
    if blake3::hash(&bytes[..body_end]).as_bytes() != &bytes[body_end..] {
        return Err(BakeFileError::BadChecksum);
    }
    let mut scene_hash = [0u8; 32];
    scene_hash.copy_from_slice(&bytes[32..64]);
    let info = BakeInfo {
        source,
        scene_hash,
        rays: u32_at(bytes, 64),
        rho: f32_at(bytes, 68),
        inner_radius: f32_at(bytes, 72),
        ao_radius: f32_at(bytes, 76),
        opacity: f32_at(bytes, 80),
        layer_thickness: f32_at(bytes, 84),
        mean_residual: f32_at(bytes, 88),
        max_residual: f32_at(bytes, 92),
        calibration: Calibration {
            height_cps: u32_at(bytes, 96),
            skin_points: u32_at(bytes, 100),
            skin_visibility: f32_at(bytes, 104),
            density_cps: u32_at(bytes, 108),
            traced_moment: f32_at(bytes, 112),
            model_moment: f32_at(bytes, 116),
            // Reserved (zero) in version 1: the diffuse map.
            skin_depth: if version == 1 { 0.0 } else { f32_at(bytes, 124) },
        },
    };
    // The header's numbers within the ranges a bake can have (a crafted file with a NaN density
    // would otherwise shade with it).
    let i = &info;
    for (what, v, ok) in [
        ("rho", i.rho, i.rho >= 0.0 && i.rho <= 1e6),
        ("inner radius", i.inner_radius, (0.0..=1.0).contains(&i.inner_radius)),
        ("AO radius", i.ao_radius, i.ao_radius >= 0.0),
        ("opacity", i.opacity, (0.0..=1.0).contains(&i.opacity)),
        ("layer thickness", i.layer_thickness, i.layer_thickness >= 0.0 && i.layer_thickness.is_finite()),
        ("mean residual", i.mean_residual, i.mean_residual >= 0.0 && i.mean_residual.is_finite()),
        ("largest residual", i.max_residual, i.max_residual >= 0.0 && i.max_residual.is_finite()),
    ] {
        if !ok {
            return Err(BakeFileError::BadHeader(what, v));
        }
    }
    let c = &info.calibration;
    for (what, v, range) in [("skin visibility", c.skin_visibility, 0.0..=1.0), ("traced first moment", c.traced_moment, -1.0..=1.0), ("model first moment", c.model_moment, -1.0..=1.0)] {
        if !range.contains(&v) {
            return Err(BakeFileError::BadCalibration(what, v));
        }
    }
    if !(0.0..=super::calibrate::MAX_SKIN_DEPTH).contains(&c.skin_depth) {
        return Err(BakeFileError::BadCalibration("skin depth", c.skin_depth));
    }
    let (n_strands, n_points) = (strands as usize, points as usize);
    let mut at = HEADER_LEN;
    let starts: Vec<u32> = (0..=n_strands).map(|k| u32_at(bytes, at + 4 * k)).collect();
    at += 4 * (n_strands + 1);
    if starts[0] != 0 || starts.windows(2).any(|w| w[1] < w[0]) || starts[n_strands] as u64 != points {
        return Err(BakeFileError::BadStarts);
    }
    let mut bake = Bake {
        info,
        starts,
        positions: Vec::with_capacity(n_points),
        attributes: Attributes { n_o: Vec::with_capacity(n_points), h_o: Vec::with_capacity(n_points) },
        skin: Vec::with_capacity(skin_vertices as usize),
        skin_bent: Vec::new(),
    };
    for k in 0..n_points {
        let v: [f32; 7] = std::array::from_fn(|j| f32_at(bytes, at + 4 * j));
        at += CP_LEN;
        let (p, n, h) = (Vec3::new(v[0], v[1], v[2]), Vec3::new(v[3], v[4], v[5]), v[6]);
        if !(p.is_finite() && n.is_finite() && (n.length() - 1.0).abs() < 1e-3 && (0.0..=1.0).contains(&h)) {
            return Err(BakeFileError::BadValue(k));
        }
        bake.positions.push(p);
        bake.attributes.n_o.push(n);
        bake.attributes.h_o.push(h);
    }
    for _ in 0..skin_vertices {
        let v = f32_at(bytes, at);
        at += 4;
        if !(0.0..=1.0).contains(&v) {
            return Err(BakeFileError::BadCalibration("skin vertex visibility", v));
        }
        bake.skin.push(v);
    }
    if version >= 2 {
        let bent: Vec<Vec3> = (0..skin_vertices as usize).map(|k| Vec3::from_array(std::array::from_fn(|j| f32_at(bytes, at + 12 * k + 4 * j)))).collect();
        // All zero: written without them. Otherwise every one finite and of unit length.
        if bent.iter().any(|&b| b != Vec3::ZERO) {
            if let Some(k) = bent.iter().position(|b| !(b.is_finite() && (b.length() - 1.0).abs() < 1e-3)) {
                return Err(BakeFileError::BadSkinNormal(k));
            }
            bake.skin_bent = bent;
        }
    }
    if let Some(expected) = expected_scene {
        if expected != &bake.info.scene_hash {
            return Err(BakeFileError::SceneMismatch { found: hex(&bake.info.scene_hash), expected: hex(expected) });
        }
    }
    Ok(bake)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Bake {
        Bake {
            info: BakeInfo {
                source: Source::Raytrace,
                scene_hash: [7; 32],
                rays: 64,
                rho: 2.0,
                inner_radius: 0.4,
                ao_radius: f32::INFINITY,
                opacity: 0.85,
                layer_thickness: 0.0,
                mean_residual: 0.01,
                max_residual: 0.2,
                calibration: Calibration { height_cps: 1536, skin_points: 256, skin_visibility: 0.4, density_cps: 1536, traced_moment: 0.12, model_moment: 0.121, skin_depth: 0.25 },
            },
            starts: vec![0, 2, 3],
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            attributes: Attributes { n_o: vec![Vec3::Z, Vec3::X, Vec3::NEG_Y], h_o: vec![0.4, 0.7, 1.0] },
            skin: vec![0.25, 0.5],
            skin_bent: vec![Vec3::Z, Vec3::new(0.6, 0.0, 0.8)],
        }
    }

    /// `bytes` (a version 2 file of `skin_vertices` skin vertices) as version 1 wrote them: no
    /// bent normals, the checksum of what is left.
    fn as_version_1(bytes: &[u8], skin_vertices: usize) -> Vec<u8> {
        let mut v1 = bytes[..bytes.len() - CHECKSUM_LEN - 12 * skin_vertices].to_vec();
        v1[8..12].copy_from_slice(&1u32.to_le_bytes());
        // Reserved in version 1, and written as zero.
        v1[124..128].fill(0);
        let sum = blake3::hash(&v1);
        v1.extend_from_slice(sum.as_bytes());
        v1
    }

    #[test]
    fn round_trip() {
        let b = sample();
        let bytes = encode(&b);
        assert_eq!(bytes.len(), 128 + 12 + 3 * 28 + 2 * 16 + 32);
        assert_eq!(decode(&bytes, Some(&[7; 32])).unwrap(), b);
        assert_eq!(decode(&bytes, None).unwrap(), b);
        // Without bent normals: written as zeros, read back as none.
        let none = Bake { skin_bent: vec![], ..sample() };
        assert_eq!(decode(&encode(&none), None).unwrap(), none);
    }

    #[test]
    fn a_version_1_file_reads_without_bent_normals() {
        let v1 = as_version_1(&encode(&sample()), 2);
        assert_eq!(v1.len(), 128 + 12 + 3 * 28 + 2 * 4 + 32);
        let mut expect = Bake { skin_bent: vec![], ..sample() };
        expect.info.calibration.skin_depth = 0.0;
        assert_eq!(decode(&v1, None).unwrap(), expect);
        // Whatever a version 1 file holds in its reserved bytes, it is shaded with the diffuse map.
        let mut odd = v1[..v1.len() - CHECKSUM_LEN].to_vec();
        odd[124..128].copy_from_slice(&0.5f32.to_le_bytes());
        let sum = blake3::hash(&odd);
        odd.extend_from_slice(sum.as_bytes());
        assert_eq!(decode(&odd, None).unwrap().info.calibration.depth(), 0.0);
        // Its length is checked as version 1's: the bent normals' bytes are no part of it.
        let padded = encode(&sample());
        let mut b = padded.clone();
        b[8..12].copy_from_slice(&1u32.to_le_bytes());
        assert!(matches!(decode(&b, None), Err(BakeFileError::WrongLength { .. })));
    }

    #[test]
    fn a_bent_normal_that_is_not_a_unit_vector_is_refused_naming_its_vertex() {
        for b in [Vec3::new(0.0, 0.0, 2.0), Vec3::new(f32::NAN, 0.0, 1.0), Vec3::new(0.1, 0.0, 0.0)] {
            let mut bad = sample();
            bad.skin_bent[1] = b;
            let e = decode(&encode(&bad), None).unwrap_err();
            assert_eq!(e, BakeFileError::BadSkinNormal(1), "{b}");
            assert!(e.to_string().contains("skin vertex 1"), "{e}");
        }
    }

    #[test]
    fn the_calibration_round_trips_and_old_files_read_as_uncalibrated() {
        let mut b = Bake { skin: vec![], skin_bent: vec![], ..sample() };
        b.info.calibration = Calibration::default();
        let bytes = encode(&b);
        // Files from before the calibration fields hold zeros there: uncalibrated.
        assert!(bytes[96..128].iter().all(|&x| x == 0));
        assert_eq!(decode(&bytes, None).unwrap().info.calibration.skin(), None);
        // A calibrated file from before the skin's slab (0 there) shades with the diffuse map.
        let mut old = sample();
        old.info.calibration.skin_depth = 0.0;
        let back = decode(&encode(&old), None).unwrap().info.calibration;
        assert_eq!((back.skin(), back.depth()), (Some(0.4), 0.0));
        assert_eq!(decode(&encode(&sample()), None).unwrap().info.calibration.depth(), 0.25);
        for depth in [16.5, f32::NAN, -0.1, f32::INFINITY] {
            let mut bad = sample();
            bad.info.calibration.skin_depth = depth;
            match decode(&encode(&bad), None) {
                Err(BakeFileError::BadCalibration("skin depth", v)) => assert!(v.to_bits() == depth.to_bits()),
                other => panic!("depth {depth}: {other:?}"),
            }
        }
        b.info.calibration.skin_visibility = 1.5;
        b.info.calibration.skin_points = 8;
        assert_eq!(decode(&encode(&b), None), Err(BakeFileError::BadCalibration("skin visibility", 1.5)));
        // Header numbers out of their ranges (NaN included) are refused, naming the field.
        for (field, value) in [("rho", f32::NAN), ("rho", -1.0), ("inner radius", 1.5), ("AO radius", -1.0), ("opacity", f32::INFINITY), ("mean residual", f32::NAN)] {
            let mut h = sample();
            match field {
                "rho" => h.info.rho = value,
                "inner radius" => h.info.inner_radius = value,
                "AO radius" => h.info.ao_radius = value,
                "opacity" => h.info.opacity = value,
                _ => h.info.mean_residual = value,
            }
            let e = decode(&encode(&h), None).unwrap_err();
            assert!(matches!(e, BakeFileError::BadHeader(f, _) if f == field), "{field} {value}: {e}");
            assert!(e.to_string().contains(field), "{e}");
        }
        b.info.calibration.skin_visibility = 0.5;
        b.info.calibration.model_moment = f32::NAN;
        let e = decode(&encode(&b), None).unwrap_err();
        assert!(e.to_string().contains("model first moment NaN"), "{e}");
        // A calibrated sample round-trips whole, its summary naming the fit.
        let c = sample();
        assert_eq!(decode(&encode(&c), None).unwrap().info.calibration, c.info.calibration);
        assert!(c.summary().contains("rho fitted on 1536 CPs: first moment 0.1200 traced, 0.1210 model"), "{}", c.summary());
        // The skin's per-vertex visibility: out of range is refused, with what it was.
        let mut d = sample();
        d.skin[1] = 1.25;
        assert_eq!(decode(&encode(&d), None), Err(BakeFileError::BadCalibration("skin vertex visibility", 1.25)));
        let e = decode(&encode(&sample())[..200], None).unwrap_err();
        assert!(e.to_string().contains("2 skin vertices"), "{e}");
    }

    #[test]
    fn an_empty_bake_summarises_without_negative_zeros() {
        let b = Bake { starts: vec![0], positions: vec![], attributes: Attributes::default(), ..sample() };
        let text = b.summary();
        assert!(text.contains("mean h_O      0.0000") && !text.contains("-0"), "{text}");
    }

    #[test]
    fn every_corruption_has_its_own_message() {
        let good = encode(&sample());
        assert_eq!(decode(&good[..100], None), Err(BakeFileError::TooShort(100)));
        assert!(matches!(decode(&good[..good.len() - 1], None), Err(BakeFileError::WrongLength { .. })));
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(decode(&b, None), Err(BakeFileError::BadMagic));
        let mut b = good.clone();
        b[8..12].copy_from_slice(&3u32.to_le_bytes());
        assert_eq!(decode(&b, None), Err(BakeFileError::WrongVersion { found: 3 }));
        let mut b = good.clone();
        b[8..12].copy_from_slice(&0u32.to_le_bytes());
        assert_eq!(decode(&b, None), Err(BakeFileError::WrongVersion { found: 0 }));
        let mut b = good.clone();
        b[12..16].copy_from_slice(&9u32.to_le_bytes());
        assert_eq!(decode(&b, None), Err(BakeFileError::BadSource(9)));
        // Any flipped byte in header fields or body.
        for at in [70, 130, 200, good.len() - 40, good.len() - 1] {
            let mut b = good.clone();
            b[at] ^= 0x10;
            assert_eq!(decode(&b, None), Err(BakeFileError::BadChecksum), "byte {at}");
        }
        // A huge point count is a length error, not an allocation.
        let mut b = good.clone();
        b[24..32].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(decode(&b, None), Err(BakeFileError::WrongLength { .. })));
        let e = decode(&good, Some(&[8; 32])).unwrap_err();
        assert!(matches!(e, BakeFileError::SceneMismatch { .. }));
        assert!(e.to_string().contains("re-bake"), "{e}");
        // Values that pass the checksum but not the checks (a writer's bug).
        let mut bad = sample();
        bad.attributes.h_o[1] = 1.5;
        assert_eq!(decode(&encode(&bad), None), Err(BakeFileError::BadValue(1)));
        let mut bad = sample();
        bad.starts = vec![0, 3, 2];
        assert_eq!(decode(&encode(&bad), None), Err(BakeFileError::BadStarts));
    }
}
