//! XGen's primitive data files (`.xpd`, "XGen Primitive Data", magic `XPD3`): the BakedGroom
//! Spline caches Maya's XGen writes, read as Autodesk's XPD file specification lays them out.
//! Everything is little-endian and packed (no padding: the floats may sit at odd offsets).
//!
//! ```text
//! size              field
//!   4               magic "XPD3"
//!   1               u8  file version
//!   4               u32 primitive type: 0 Point, 1 Spline, 2 Card, 3 Sphere, 4 Archive, 99 Custom
//!   1               u8  primitive version
//!   4               f32 time
//!   4               u32 CVs per primitive (n)
//!   4               u32 coordinate space: 0 World, 1 Object, 2 Local, 3 Micro, 99 Custom
//!   4               u32 blocks (B)
//!   4               u32 bytes of the block names
//!   ...             the block names, each NUL-terminated, back to back
//!   4 x B           u32 floats per primitive of each block
//!   4               u32 keys
//!   4               u32 bytes of the key names, then the key names
//!   4               u32 faces (F)
//!   4 x F           i32 face ids
//!   4 x F           u32 primitives on each face
//!   8 x F x B       u64 absolute file offset of face f's block b (at f * B + b)
//! ```
//!
//! Face f's block b holds its primitives' records back to back, each of that block's floats
//! per primitive. A Spline primitive of the `BakedGroom` block is
//! `[id, u, v, n CVs as x y z (root first), length, width, taper, taper start, width vector x y z]`.
//! The CVs are Catmull-Rom control points, as hairbake's strands are. Each CV's width is the
//! primitive's `width` tapered linearly from `taper start` (a fraction of the strand's CVs) to
//! the tip by `taper` (0: none; 1: to nothing), so `w(t) = width (1 - taper max(0, (t - start) /
//! (1 - start)))` at `t = i / (n - 1)`. Positions are taken as they are for the World and Object
//! spaces (the skin given beside the groom is in the same object's space); Local, Micro and
//! Custom spaces are refused. Every count is checked against the file's size before anything is
//! allocated for it.

use super::Hair;
use glam::Vec3;

/// The block of the baked splines.
pub const BAKED_GROOM: &str = "BakedGroom";
/// Floats of a BakedGroom record besides its CVs: id, u, v before them, length, width, taper,
/// taper start and the width vector after.
const EXTRA_FLOATS: usize = 3 + 7;
/// The most CVs per primitive read (XGen bakes a handful).
pub const MAX_CVS: u32 = 4096;

/// Everything an `.xpd` file can say wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum XpdError {
    #[error("the file ends at byte {len} inside the {field} (needs {need} bytes there)")]
    Truncated { field: &'static str, len: usize, need: u64 },
    #[error("magic is {0:?}, expected \"XPD3\"")]
    BadMagic([u8; 4]),
    #[error("primitive type {0} ({1}): only Spline (1) caches hold strands")]
    NotSplines(u32, &'static str),
    #[error("{0} CVs per primitive: a strand needs 2 to {MAX_CVS}")]
    BadCvCount(u32),
    #[error("coordinate space {0} ({1}): only World (0) and Object (1) positions are read")]
    UnsupportedSpace(u32, &'static str),
    #[error("the block names are not {blocks} NUL-terminated names")]
    BadBlockNames { blocks: u32 },
    #[error("no {BAKED_GROOM} block (its blocks: {0})")]
    NoBakedGroom(String),
    #[error("the {BAKED_GROOM} block has {floats} floats per primitive; {cvs} CVs need {need}")]
    ShortRecord { floats: u32, cvs: u32, need: usize },
    #[error("face {face}'s block starts at byte {offset} and holds {bytes} bytes, past the file's {len}")]
    BlockOutside { face: usize, offset: u64, bytes: u64, len: usize },
    #[error("the file holds {points} CVs, more than the limit of {limit}")]
    TooManyPoints { points: u64, limit: u64 },
    #[error("primitive {primitive} (face {face}) has CV {cv} not finite: {value:?}")]
    NonFinite { primitive: usize, face: usize, cv: usize, value: [f32; 3] },
    #[error("primitive {primitive} (face {face}) has width {width}, taper {taper}, taper start {start}: expected width >= 0 and both in [0, 1]")]
    BadWidth { primitive: usize, face: usize, width: f32, taper: f32, start: f32 },
}

/// The strands of an `.xpd` file and what its header says of them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct XpdFile {
    pub hair: Hair,
    /// CVs per primitive.
    pub cvs: u32,
    /// The coordinate space: 0 World or 1 Object.
    pub space: u32,
    /// The file's time.
    pub time: f32,
    /// Faces, and faces holding at least one primitive.
    pub faces: usize,
    pub faces_with_primitives: usize,
}

fn primitive_name(t: u32) -> &'static str {
    match t {
        0 => "Point",
        1 => "Spline",
        2 => "Card",
        3 => "Sphere",
        4 => "Archive",
        99 => "Custom",
        _ => "unknown",
    }
}

fn space_name(s: u32) -> &'static str {
    match s {
        0 => "World",
        1 => "Object",
        2 => "Local",
        3 => "Micro",
        99 => "Custom",
        _ => "unknown",
    }
}

/// A little-endian reader that names what it was reading when the bytes ran out.
struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: u64, field: &'static str) -> Result<&'a [u8], XpdError> {
        let left = (self.bytes.len() - self.at) as u64;
        if n > left {
            return Err(XpdError::Truncated { field, len: self.bytes.len(), need: n });
        }
        let out = &self.bytes[self.at..self.at + n as usize];
        self.at += n as usize;
        Ok(out)
    }

    fn u8(&mut self, field: &'static str) -> Result<u8, XpdError> {
        Ok(self.take(1, field)?[0])
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, XpdError> {
        Ok(u32::from_le_bytes(self.take(4, field)?.try_into().expect("4 bytes")))
    }

    fn f32(&mut self, field: &'static str) -> Result<f32, XpdError> {
        Ok(f32::from_le_bytes(self.take(4, field)?.try_into().expect("4 bytes")))
    }

    /// `count` items of `size` bytes, checked against what is left before they are read.
    fn array(&mut self, count: u64, size: u64, field: &'static str) -> Result<&'a [u8], XpdError> {
        self.take(count.saturating_mul(size), field)
    }
}

fn f32_at(bytes: &[u8], i: usize) -> f32 {
    f32::from_le_bytes(bytes[4 * i..4 * i + 4].try_into().expect("4 bytes"))
}

/// Parses an `.xpd` BakedGroom Spline cache (module doc) into strands, refusing more than
/// `max_points` CVs.
pub fn parse(bytes: &[u8], max_points: u64) -> Result<XpdFile, XpdError> {
    let mut c = Cursor { bytes, at: 0 };
    let magic: [u8; 4] = c.take(4, "magic")?.try_into().expect("4 bytes");
    if &magic != b"XPD3" {
        return Err(XpdError::BadMagic(magic));
    }
    let _file_version = c.u8("file version")?;
    let prim_type = c.u32("primitive type")?;
    if prim_type != 1 {
        return Err(XpdError::NotSplines(prim_type, primitive_name(prim_type)));
    }
    let _prim_version = c.u8("primitive version")?;
    let time = c.f32("time")?;
    let cvs = c.u32("CV count")?;
    if !(2..=MAX_CVS).contains(&cvs) {
        return Err(XpdError::BadCvCount(cvs));
    }
    let space = c.u32("coordinate space")?;
    if space > 1 {
        return Err(XpdError::UnsupportedSpace(space, space_name(space)));
    }
    let blocks = c.u32("block count")?;
    let names_len = c.u32("block names' size")?;
    let names = c.take(u64::from(names_len), "block names")?;
    let names: Vec<String> = match names.split_last() {
        Some((0, body)) => body.split(|&b| b == 0).map(|n| String::from_utf8_lossy(n).into_owned()).collect(),
        _ => return Err(XpdError::BadBlockNames { blocks }),
    };
    if names.len() as u64 != u64::from(blocks) {
        return Err(XpdError::BadBlockNames { blocks });
    }
    let sizes = c.array(u64::from(blocks), 4, "floats per primitive")?;
    let sizes: Vec<u32> = sizes.chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
    let keys = c.u32("key count")?;
    let keys_len = c.u32("key names' size")?;
    let _ = keys;
    c.take(u64::from(keys_len), "key names")?;
    let faces = c.u32("face count")? as usize;
    // Face ids, primitive counts and block offsets: 4 + 4 + 8 B bytes a face, checked at once.
    let per_face = 8u64.saturating_add(8u64.saturating_mul(u64::from(blocks)));
    if (faces as u64).saturating_mul(per_face) > (bytes.len() - c.at) as u64 {
        return Err(XpdError::Truncated { field: "face table", len: bytes.len(), need: (faces as u64).saturating_mul(per_face) });
    }
    let _face_ids = c.array(faces as u64, 4, "face ids")?;
    let counts = c.array(faces as u64, 4, "primitive counts")?;
    let counts: Vec<u32> = counts.chunks_exact(4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
    let offsets = c.array(faces as u64 * u64::from(blocks), 8, "block offsets")?;
    let offsets: Vec<u64> = offsets.chunks_exact(8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).collect();

    let Some(block) = names.iter().position(|n| n == BAKED_GROOM) else {
        return Err(XpdError::NoBakedGroom(names.iter().map(|n| format!("{n:?}")).collect::<Vec<_>>().join(", ")));
    };
    let floats = sizes[block];
    let n = cvs as usize;
    let need = EXTRA_FLOATS + 3 * n;
    if (floats as usize) < need {
        return Err(XpdError::ShortRecord { floats, cvs, need });
    }
    let primitives: u64 = counts.iter().map(|&k| u64::from(k)).sum();
    let points = primitives.saturating_mul(u64::from(cvs));
    if points > max_points {
        return Err(XpdError::TooManyPoints { points, limit: max_points });
    }
    // Every block in the file before anything is allocated for its primitives.
    let record = u64::from(floats) * 4;
    for (face, &k) in counts.iter().enumerate() {
        let offset = offsets[face * blocks as usize + block];
        let span = u64::from(k) * record;
        if offset.checked_add(span).is_none_or(|end| end > bytes.len() as u64) {
            return Err(XpdError::BlockOutside { face, offset, bytes: span, len: bytes.len() });
        }
    }
    let mut hair = Hair { points: Vec::with_capacity(points as usize), widths: Vec::with_capacity(points as usize), starts: Vec::with_capacity(primitives as usize + 1) };
    hair.starts.push(0);
    let mut primitive = 0;
    for (face, &k) in counts.iter().enumerate() {
        let offset = offsets[face * blocks as usize + block] as usize;
        for j in 0..k as usize {
            let r = &bytes[offset + j * record as usize..offset + (j + 1) * record as usize];
            for cv in 0..n {
                let p = [f32_at(r, 3 + 3 * cv), f32_at(r, 4 + 3 * cv), f32_at(r, 5 + 3 * cv)];
                if !p.iter().all(|v| v.is_finite()) {
                    return Err(XpdError::NonFinite { primitive, face, cv, value: p });
                }
                hair.points.push(Vec3::from(p));
            }
            let after = 3 + 3 * n;
            let (width, taper, start) = (f32_at(r, after + 1), f32_at(r, after + 2), f32_at(r, after + 3));
            if !(width >= 0.0 && width.is_finite() && (0.0..=1.0).contains(&taper) && (0.0..=1.0).contains(&start)) {
                return Err(XpdError::BadWidth { primitive, face, width, taper, start });
            }
            for cv in 0..n {
                let t = cv as f32 / (n - 1) as f32;
                let into = if start < 1.0 { ((t - start) / (1.0 - start)).max(0.0) } else { 0.0 };
                hair.widths.push(width * (1.0 - taper * into));
            }
            hair.starts.push(hair.points.len() as u32);
            primitive += 1;
        }
    }
    Ok(XpdFile { hair, cvs, space, time, faces, faces_with_primitives: counts.iter().filter(|&&k| k > 0).count() })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One primitive as XGen writes it: id, u, v, the CVs, length, width, taper, taper start and
    /// a width vector.
    #[derive(Clone)]
    pub(crate) struct Primitive {
        pub cvs: Vec<[f32; 3]>,
        pub width: f32,
        pub taper: f32,
        pub start: f32,
    }

    /// An `.xpd` file of Spline primitives in the BakedGroom block (and an empty second block
    /// `Extra` with 2 floats per primitive when `extra`), `faces[f]` the primitives on face f.
    pub(crate) fn write(cvs: u32, space: u32, faces: &[Vec<Primitive>], extra: bool) -> Vec<u8> {
        let names: &[&str] = if extra { &["Extra", BAKED_GROOM] } else { &[BAKED_GROOM] };
        let blocks = names.len();
        let floats = EXTRA_FLOATS as u32 + 3 * cvs;
        let mut b = b"XPD3".to_vec();
        b.push(0);
        b.extend(1u32.to_le_bytes());
        b.push(3);
        b.extend(1.0f32.to_le_bytes());
        b.extend(cvs.to_le_bytes());
        b.extend(space.to_le_bytes());
        b.extend((blocks as u32).to_le_bytes());
        let name_bytes: Vec<u8> = names.iter().flat_map(|n| n.bytes().chain([0])).collect();
        b.extend((name_bytes.len() as u32).to_le_bytes());
        b.extend(&name_bytes);
        for n in names {
            b.extend(if *n == BAKED_GROOM { floats } else { 2 }.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b.extend(0u32.to_le_bytes());
        b.extend((faces.len() as u32).to_le_bytes());
        for f in 0..faces.len() {
            b.extend((f as i32).to_le_bytes());
        }
        for f in faces {
            b.extend((f.len() as u32).to_le_bytes());
        }
        let table = b.len();
        b.extend(vec![0u8; 8 * faces.len() * blocks]);
        for (f, prims) in faces.iter().enumerate() {
            for (k, n) in names.iter().enumerate() {
                let at = b.len() as u64;
                b[table + 8 * (f * blocks + k)..table + 8 * (f * blocks + k) + 8].copy_from_slice(&at.to_le_bytes());
                for p in prims {
                    let record: Vec<f32> = if *n == BAKED_GROOM {
                        let mut r = vec![1.0, 0.5, 0.5];
                        r.extend(p.cvs.iter().flatten());
                        r.extend([1.0, p.width, p.taper, p.start, 1.0, 0.0, 0.0]);
                        r
                    } else {
                        vec![7.0, 8.0]
                    };
                    b.extend(record.iter().flat_map(|v| v.to_le_bytes()));
                }
            }
        }
        b
    }

    fn strand(x: f32, n: usize) -> Vec<[f32; 3]> {
        (0..n).map(|i| [x, 0.1 * i as f32, 1.0 + i as f32]).collect()
    }

    #[test]
    fn a_written_file_reads_back_with_tapered_widths() {
        let faces = vec![
            vec![Primitive { cvs: strand(0.0, 5), width: 0.02, taper: 0.0, start: 0.0 }],
            vec![],
            vec![Primitive { cvs: strand(1.0, 5), width: 0.04, taper: 1.0, start: 0.5 }, Primitive { cvs: strand(2.0, 5), width: 0.01, taper: 0.5, start: 0.0 }],
        ];
        for extra in [false, true] {
            let file = parse(&write(5, 1, &faces, extra), 1000).unwrap();
            assert_eq!((file.cvs, file.space, file.faces, file.faces_with_primitives), (5, 1, 3, 2));
            assert_eq!(file.hair.starts, vec![0, 5, 10, 15]);
            assert_eq!(file.hair.points[7], Vec3::new(1.0, 0.2, 3.0));
            assert_eq!(&file.hair.widths[0..5], &[0.02; 5]);
            // Full width to halfway, then down to nothing at the tip.
            assert_eq!(&file.hair.widths[5..10], &[0.04, 0.04, 0.04, 0.02, 0.0]);
            assert_eq!(&file.hair.widths[10..15], &[0.01, 0.01 * (1.0 - 0.125), 0.01 * (1.0 - 0.25), 0.01 * (1.0 - 0.375), 0.01 * (1.0 - 0.5)]);
        }
    }

    #[test]
    fn every_truncation_and_bad_field_is_an_error_naming_it() {
        let faces = vec![vec![Primitive { cvs: strand(0.0, 4), width: 0.02, taper: 0.0, start: 0.0 }]; 3];
        let good = write(4, 0, &faces, true);
        assert!(parse(&good, 100).is_ok());
        for len in 0..good.len() {
            assert!(parse(&good[..len], 100).is_err(), "cut at {len}");
        }
        let set = |at: usize, v: &[u8]| {
            let mut b = good.clone();
            b[at..at + v.len()].copy_from_slice(v);
            parse(&b, 100).unwrap_err().to_string()
        };
        assert_eq!(set(0, b"XPD2"), "magic is [88, 80, 68, 50], expected \"XPD3\"");
        assert_eq!(set(5, &2u32.to_le_bytes()), "primitive type 2 (Card): only Spline (1) caches hold strands");
        assert_eq!(set(14, &1u32.to_le_bytes()), "1 CVs per primitive: a strand needs 2 to 4096");
        assert_eq!(set(18, &2u32.to_le_bytes()), "coordinate space 2 (Local): only World (0) and Object (1) positions are read");
        assert_eq!(set(30, b"Xxtra\0BakedGroop"), "no BakedGroom block (its blocks: \"Xxtra\", \"BakedGroop\")");
        assert_eq!(parse(&good, 11).unwrap_err(), XpdError::TooManyPoints { points: 12, limit: 11 });
        // A huge face count is refused before the face table is read.
        let faces_at = 30 + "Extra\0BakedGroom\0".len() + 8 + 8;
        assert!(set(faces_at, &u32::MAX.to_le_bytes()).contains("inside the face table"));
        // A block offset past the end.
        let table = faces_at + 4 + 3 * 4 + 3 * 4;
        assert!(set(table + 8, &(good.len() as u64 - 10).to_le_bytes()).starts_with("face 0's block starts at byte"));
        // A NaN CV and a negative width, named by primitive and face.
        let mut nan = good.clone();
        let first = u64::from_le_bytes(nan[table + 8..table + 16].try_into().unwrap()) as usize;
        nan[first + 4 * 4..first + 4 * 4 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(parse(&nan, 100).unwrap_err().to_string().starts_with("primitive 0 (face 0) has CV 0 not finite"));
        let mut wide = good.clone();
        let width_at = first + 4 * (3 + 12 + 1);
        wide[width_at..width_at + 4].copy_from_slice(&(-1.0f32).to_le_bytes());
        assert_eq!(parse(&wide, 100).unwrap_err().to_string(), "primitive 0 (face 0) has width -1, taper 0, taper start 0: expected width >= 0 and both in [0, 1]");
    }
}
