//! Cem Yuksel's `.hair` file format (cyHair), read and written exactly as its reference code lays
//! it out: a 128-byte little-endian header, then the arrays whose bits are set, in order.
//!
//! ```text
//! offset size  field
//!   0     4    signature "HAIR"
//!   4     4    u32 hair (strand) count
//!   8     4    u32 point count
//!  12     4    u32 arrays bit field: 1 segments, 2 points, 4 thickness, 8 transparency, 16 colours
//!  16     4    u32 default segment count (used when there is no segments array)
//!  20     4    f32 default thickness
//!  24     4    f32 default transparency
//!  28    12    f32 x 3 default colour
//!  40    88    file information (text, NUL padded)
//! 128          body: segments u16 x hairs, points f32 x 3 x points, thickness f32 x points,
//!              transparency f32 x points, colours f32 x 3 x points (each only if its bit is set)
//! ```
//!
//! A strand with `s` segments has `s + 1` points. The reader checks the exact file size implied
//! by the header before it allocates anything, so a lying header cannot make it allocate.
//! Thickness is read as the strand's width (diameter), as pbrt-v4 does.

use super::Hair;
use glam::Vec3;

const HEADER_LEN: usize = 128;
const BIT_SEGMENTS: u32 = 1;
const BIT_POINTS: u32 = 2;
const BIT_THICKNESS: u32 = 4;
const BIT_TRANSPARENCY: u32 = 8;
const BIT_COLORS: u32 = 16;

/// Everything a `.hair` file can say wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HairFileError {
    #[error("file is {0} bytes, shorter than the 128-byte header")]
    TruncatedHeader(usize),
    #[error("signature is {0:?}, expected \"HAIR\"")]
    BadSignature([u8; 4]),
    #[error("the points array is absent (arrays bit field {0:#x}); hairbake needs positions")]
    NoPoints(u32),
    #[error("unknown bits {0:#x} in the arrays bit field")]
    UnknownArrays(u32),
    #[error("header says {hairs} hairs and {points} points: the file should be {expected} bytes but is {actual}")]
    SizeMismatch { hairs: u32, points: u32, expected: u64, actual: u64 },
    #[error("segment counts add up to {implied} points but the header says {points}")]
    PointCountMismatch { implied: u64, points: u32 },
    #[error("point {index} of the file is not finite: {value:?}")]
    NonFinitePoint { index: usize, value: [f32; 3] },
    #[error("header says {points} points, more than the limit of {limit}")]
    TooManyPoints { points: u32, limit: u64 },
    #[error("thickness of point {index} is {value}, expected a finite value >= 0")]
    BadThickness { index: usize, value: f32 },
}

/// The file's per-point extras that hairbake does not use for shading but keeps for round trips.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HairFile {
    pub hair: Hair,
    /// Per-point transparency, if the file has the array.
    pub transparency: Option<Vec<f32>>,
    /// Per-point colour, if the file has the array.
    pub colors: Option<Vec<[f32; 3]>>,
    /// The header's 88 bytes of information text, trailing NULs removed.
    pub info: String,
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

/// Parses a `.hair` file held in memory. `default_width` applies when the file has neither a
/// thickness array nor a positive default thickness; files of more than `max_points` points are
/// rejected from the header, before anything is allocated.
pub fn parse(bytes: &[u8], default_width: f32, max_points: u64) -> Result<HairFile, HairFileError> {
    if bytes.len() < HEADER_LEN {
        return Err(HairFileError::TruncatedHeader(bytes.len()));
    }
    let sig: [u8; 4] = bytes[0..4].try_into().unwrap();
    if &sig != b"HAIR" {
        return Err(HairFileError::BadSignature(sig));
    }
    let hairs = u32_at(bytes, 4);
    let points = u32_at(bytes, 8);
    let arrays = u32_at(bytes, 12);
    let d_segments = u32_at(bytes, 16);
    let d_thickness = f32_at(bytes, 20);
    let info_raw = &bytes[40..128];
    let info_end = info_raw.iter().position(|&c| c == 0).unwrap_or(info_raw.len());
    let info = String::from_utf8_lossy(&info_raw[..info_end]).into_owned();

    if arrays & !(BIT_SEGMENTS | BIT_POINTS | BIT_THICKNESS | BIT_TRANSPARENCY | BIT_COLORS) != 0 {
        return Err(HairFileError::UnknownArrays(arrays));
    }
    if arrays & BIT_POINTS == 0 {
        return Err(HairFileError::NoPoints(arrays));
    }
    if u64::from(points) > max_points {
        return Err(HairFileError::TooManyPoints { points, limit: max_points });
    }
    // The size check in u64 comes before any allocation.
    let (h, p) = (u64::from(hairs), u64::from(points));
    let mut expected = HEADER_LEN as u64;
    if arrays & BIT_SEGMENTS != 0 {
        expected += 2 * h;
    }
    expected += 12 * p;
    if arrays & BIT_THICKNESS != 0 {
        expected += 4 * p;
    }
    if arrays & BIT_TRANSPARENCY != 0 {
        expected += 4 * p;
    }
    if arrays & BIT_COLORS != 0 {
        expected += 12 * p;
    }
    if expected != bytes.len() as u64 {
        return Err(HairFileError::SizeMismatch {
            hairs,
            points,
            expected,
            actual: bytes.len() as u64,
        });
    }

    let mut at = HEADER_LEN;
    let mut counts = Vec::new();
    if arrays & BIT_SEGMENTS != 0 {
        counts.reserve_exact(hairs as usize);
        for i in 0..hairs as usize {
            counts.push(u32::from(u16::from_le_bytes([bytes[at + 2 * i], bytes[at + 2 * i + 1]])) + 1);
        }
        at += 2 * hairs as usize;
    } else {
        // Without a segments array nothing bounds the hair count but the point count: check the
        // product before allocating one count per hair.
        let implied = h * (u64::from(d_segments) + 1);
        if implied != p {
            return Err(HairFileError::PointCountMismatch { implied, points });
        }
        counts.resize(hairs as usize, d_segments.saturating_add(1));
    }
    let implied: u64 = counts.iter().map(|&c| u64::from(c)).sum();
    if implied != p {
        return Err(HairFileError::PointCountMismatch { implied, points });
    }

    let mut pts = Vec::with_capacity(points as usize);
    for i in 0..points as usize {
        let v = [f32_at(bytes, at), f32_at(bytes, at + 4), f32_at(bytes, at + 8)];
        if !v.iter().all(|c| c.is_finite()) {
            return Err(HairFileError::NonFinitePoint { index: i, value: v });
        }
        pts.push(Vec3::from_array(v));
        at += 12;
    }
    let widths = if arrays & BIT_THICKNESS != 0 {
        let mut w = Vec::with_capacity(points as usize);
        for i in 0..points as usize {
            let value = f32_at(bytes, at);
            if !(value.is_finite() && value >= 0.0) {
                return Err(HairFileError::BadThickness { index: i, value });
            }
            w.push(value);
            at += 4;
        }
        w
    } else {
        let d = if d_thickness.is_finite() && d_thickness > 0.0 { d_thickness } else { default_width };
        vec![d; points as usize]
    };
    let transparency = (arrays & BIT_TRANSPARENCY != 0).then(|| {
        let t: Vec<f32> = (0..points as usize).map(|i| f32_at(bytes, at + 4 * i)).collect();
        at += 4 * points as usize;
        t
    });
    let colors = (arrays & BIT_COLORS != 0).then(|| {
        (0..points as usize)
            .map(|i| {
                let o = at + 12 * i;
                [f32_at(bytes, o), f32_at(bytes, o + 4), f32_at(bytes, o + 8)]
            })
            .collect()
    });

    let mut starts = Vec::with_capacity(counts.len() + 1);
    starts.push(0u32);
    let mut total = 0u32;
    for c in counts {
        total += c;
        starts.push(total);
    }
    Ok(HairFile { hair: Hair { points: pts, widths, starts }, transparency, colors, info })
}

/// Why a groom cannot be written as `.hair`.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HairWriteError {
    #[error("strand {strand} has {points} points; a .hair strand needs 1 to 65536")]
    StrandLength { strand: usize, points: usize },
    #[error("the groom has {0} points, more than a .hair file can count")]
    TooManyPoints(usize),
}

/// Encodes a groom as a `.hair` file with segments, points and thickness arrays (plus
/// transparency and colours when given).
pub fn encode(file: &HairFile) -> Result<Vec<u8>, HairWriteError> {
    let hair = &file.hair;
    let n_points = u32::try_from(hair.n_points()).map_err(|_| HairWriteError::TooManyPoints(hair.n_points()))?;
    let mut arrays = BIT_SEGMENTS | BIT_POINTS | BIT_THICKNESS;
    if file.transparency.is_some() {
        arrays |= BIT_TRANSPARENCY;
    }
    if file.colors.is_some() {
        arrays |= BIT_COLORS;
    }
    let mut out = Vec::with_capacity(HEADER_LEN + hair.n_strands() * 2 + hair.n_points() * 16);
    out.extend_from_slice(b"HAIR");
    out.extend_from_slice(&(hair.n_strands() as u32).to_le_bytes());
    out.extend_from_slice(&n_points.to_le_bytes());
    out.extend_from_slice(&arrays.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&0f32.to_le_bytes());
    out.extend_from_slice(&0f32.to_le_bytes());
    for _ in 0..3 {
        out.extend_from_slice(&1f32.to_le_bytes());
    }
    let mut info = [0u8; 88];
    let text = file.info.as_bytes();
    let n = text.len().min(87);
    info[..n].copy_from_slice(&text[..n]);
    out.extend_from_slice(&info);
    for i in 0..hair.n_strands() {
        let len = hair.range(i).len();
        if !(1..=65536).contains(&len) {
            return Err(HairWriteError::StrandLength { strand: i, points: len });
        }
        out.extend_from_slice(&((len - 1) as u16).to_le_bytes());
    }
    for p in &hair.points {
        for c in p.to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    for w in &hair.widths {
        out.extend_from_slice(&w.to_le_bytes());
    }
    if let Some(t) = &file.transparency {
        for v in t {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    if let Some(c) = &file.colors {
        for v in c.iter().flatten() {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> HairFile {
        let hair = Hair {
            points: vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Z, Vec3::ONE],
            widths: vec![0.1, 0.2, 0.3, 0.4, 0.5],
            starts: vec![0, 3, 5],
        };
        HairFile { hair, transparency: None, colors: None, info: "test groom".into() }
    }

    #[test]
    fn round_trip() {
        let f = sample();
        let bytes = encode(&f).unwrap();
        assert_eq!(bytes.len(), 128 + 2 * 2 + 5 * 12 + 5 * 4);
        assert_eq!(parse(&bytes, 0.01, u64::MAX).unwrap(), f);
        let mut g = sample();
        g.transparency = Some(vec![0.5; 5]);
        g.colors = Some(vec![[0.1, 0.2, 0.3]; 5]);
        assert_eq!(parse(&encode(&g).unwrap(), 0.01, u64::MAX).unwrap(), g);
    }

    #[test]
    fn default_segments_and_thickness() {
        // Two strands of the default 2 segments, no segments or thickness array.
        let mut b = Vec::new();
        b.extend_from_slice(b"HAIR");
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&6u32.to_le_bytes());
        b.extend_from_slice(&BIT_POINTS.to_le_bytes());
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&0.25f32.to_le_bytes());
        b.extend_from_slice(&[0u8; 4 + 12 + 88]);
        for i in 0..18 {
            b.extend_from_slice(&(i as f32).to_le_bytes());
        }
        let f = parse(&b, 0.01, u64::MAX).unwrap();
        assert_eq!(f.hair.starts, vec![0, 3, 6]);
        assert_eq!(f.hair.widths, vec![0.25; 6]);
        assert_eq!(f.hair.points[5], Vec3::new(15.0, 16.0, 17.0));
    }

    #[test]
    fn rejects_bad_files_with_their_reason() {
        let good = encode(&sample()).unwrap();
        assert_eq!(parse(&good[..100], 0.01, u64::MAX), Err(HairFileError::TruncatedHeader(100)));
        assert!(matches!(parse(&good[..good.len() - 1], 0.01, u64::MAX), Err(HairFileError::SizeMismatch { .. })));
        let mut bad = good.clone();
        bad[0] = b'X';
        assert_eq!(parse(&bad, 0.01, u64::MAX), Err(HairFileError::BadSignature(*b"XAIR")));
        // A header claiming 2^32-1 points must fail on size, not try to allocate.
        let mut huge = good.clone();
        huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(parse(&huge, 0.01, u64::MAX), Err(HairFileError::SizeMismatch { .. })));
        let mut huge = good.clone();
        huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(parse(&huge, 0.01, u64::MAX), Err(HairFileError::SizeMismatch { .. })));
        // Segment counts that disagree with the point count.
        let mut seg = good.clone();
        seg[128..130].copy_from_slice(&3u16.to_le_bytes());
        assert!(matches!(parse(&seg, 0.01, u64::MAX), Err(HairFileError::PointCountMismatch { implied: 6, points: 5 })));
        // A NaN coordinate.
        let mut nan = good.clone();
        nan[132 + 12..132 + 16].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(parse(&nan, 0.01, u64::MAX), Err(HairFileError::NonFinitePoint { index: 1, .. })));
        let mut neg = good.clone();
        let at = 132 + 60;
        neg[at..at + 4].copy_from_slice(&(-1.0f32).to_le_bytes());
        assert!(matches!(parse(&neg, 0.01, u64::MAX), Err(HairFileError::BadThickness { index: 0, .. })));
        // No segments array and a hair count of 2^32-1 over zero points: rejected before allocating.
        let mut b = good[..128].to_vec();
        b[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        b[8..12].copy_from_slice(&0u32.to_le_bytes());
        b[12..16].copy_from_slice(&BIT_POINTS.to_le_bytes());
        assert!(matches!(parse(&b, 0.01, u64::MAX), Err(HairFileError::PointCountMismatch { .. })));
        assert_eq!(parse(&good, 0.01, 4), Err(HairFileError::TooManyPoints { points: 5, limit: 4 }));
        let mut nopts = good.clone();
        nopts[12..16].copy_from_slice(&BIT_SEGMENTS.to_le_bytes());
        assert!(matches!(parse(&nopts, 0.01, u64::MAX), Err(HairFileError::NoPoints(_))));
        let mut unknown = good;
        unknown[12..16].copy_from_slice(&(0x40 | BIT_POINTS).to_le_bytes());
        assert!(matches!(parse(&unknown, 0.01, u64::MAX), Err(HairFileError::UnknownArrays(_))));
    }
}
