//! Writing frames: linear OpenEXR (RGBA, f32, PIZ) and an sRGB PNG preview (8-bit RGB, exposure
//! applied, values clipped to [0,1]). Both are written atomically (`fsutil`), so an interrupted
//! write never leaves a half image under the final name.
//!
//! The EXR's header has the standard attributes a compositor reads: the display window (the
//! whole frame) and the chromaticities of the linear Rec. 709 / sRGB primaries and D65 white
//! the shading is done in, `software` (`hairbake` and its version); and, where the caller
//! knows it, hairbake's own `hairbake:sceneHash` (the hex of the scene's bake hash, the one a
//! bake file records: which groom, skin and occlusion settings drew the frame).

use super::Frame;
use std::path::Path;

/// Why a frame could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
    #[error("cannot create {path}: {message}")]
    Directory { path: String, message: String },
    #[error("cannot encode the frame as {format}: {message}")]
    Encode { format: &'static str, message: String },
}

fn finish(path: &Path, result: Result<(), crate::fsutil::WriteError>) -> Result<(), OutputError> {
    result.map_err(|e| OutputError::Write { path: path.display().to_string(), message: e.message })
}

/// The frame as the bytes of a linear RGBA OpenEXR file, compressed on the calling thread (the
/// service's workers each encode their own frame).
pub fn encode_exr(frame: &Frame, scene_hash: Option<&[u8; 32]>) -> Result<Vec<u8>, OutputError> {
    encode_exr_with(frame, false, scene_hash)
}

/// The EXR `software` attribute of every frame: hairbake and its version.
pub const SOFTWARE: &str = concat!("hairbake ", env!("CARGO_PKG_VERSION"));

/// The chromaticities of linear Rec. 709 / sRGB (ITU-R BT.709 primaries, D65 white).
pub const REC709: [(f32, f32); 4] = [(0.64, 0.33), (0.30, 0.60), (0.15, 0.06), (0.3127, 0.3290)];

/// `encode_exr`, its 256 x 256 tiles compressed on a pool of the exr crate's own when
/// `parallel` (a command with the machine to itself: half the time on 2 cores). The bytes are
/// the same either way.
pub fn encode_exr_with(frame: &Frame, parallel: bool, scene_hash: Option<&[u8; 32]>) -> Result<Vec<u8>, OutputError> {
    use exr::prelude::*;
    // PIZ: lossless and several times smaller than the default RLE on noisy HDR hair.
    let channels = SpecificChannels::rgba(|Vec2(x, y): Vec2<usize>| {
        let p = frame.pixels[y * frame.width + x];
        (p[0], p[1], p[2], p[3])
    });
    // Tiles in increasing order: a parallel write then stores them as a sequential one does,
    // not in the order they finished.
    let encoding = Encoding { line_order: LineOrder::Increasing, ..Encoding::SMALL_FAST_LOSSLESS };
    // Where it came from, in the (only) header: the standard `software` attribute, and one
    // custom attribute (the writer orders custom attributes as a hash map does, so more than
    // one would make the bytes differ from run to run).
    let mut own = LayerAttributes { software_name: Some(Text::from(SOFTWARE)), ..LayerAttributes::default() };
    if let Some(hash) = scene_hash {
        let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
        own.other.insert(Text::from("hairbake:sceneHash"), AttributeValue::Text(Text::from(hex.as_str())));
    }
    let layer = Layer::new((frame.width, frame.height), own, encoding, channels);
    let mut out = std::io::Cursor::new(Vec::new());
    let mut attributes = ImageAttributes::new(IntegerBounds::from_dimensions((frame.width, frame.height)));
    let [red, green, blue, white] = REC709.map(|(x, y)| Vec2(x, y));
    attributes.chromaticities = Some(exr::meta::attribute::Chromaticities { red, green, blue, white });
    let image = Image::new(attributes, layer);
    let written = if parallel { image.write().to_buffered(&mut out) } else { image.write().non_parallel().to_buffered(&mut out) };
    written.map_err(|e| OutputError::Encode { format: "EXR", message: e.to_string() })?;
    Ok(out.into_inner())
}

/// The frame as the bytes of its sRGB PNG preview.
pub fn encode_png(frame: &Frame, exposure: f32) -> Result<Vec<u8>, OutputError> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&to_srgb8(frame, exposure), frame.width as u32, frame.height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| OutputError::Encode { format: "PNG", message: e.to_string() })?;
    Ok(out)
}

/// Writes the frame as a linear RGBA OpenEXR file.
pub fn write_exr(frame: &Frame, path: &Path) -> Result<(), OutputError> {
    let bytes = encode_exr(frame, None)?;
    finish(path, crate::fsutil::write_atomic(path, &bytes))
}

/// The sRGB transfer function (IEC 61966-2-1) of a linear value in [0,1].
pub fn srgb_encode(linear: f32) -> f32 {
    let v = linear.clamp(0.0, 1.0);
    if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 }
}

/// The 8-bit sRGB code of a linear value: `srgb_encode(v) * 255` rounded (NaN and values below 0
/// give 0, above 1 give 255).
pub fn srgb8(linear: f32) -> u8 {
    (srgb_encode(linear) * 255.0 + 0.5) as u8
}

/// `thresholds[k - 1]`, k in 1..=255: the least f32 whose `srgb8` is at least k. `srgb8` never
/// decreases (each step of it is monotone, rounding included), so the code of v is the number
/// of thresholds at or below v: eight comparisons instead of a `powf`, and the same byte.
fn srgb8_thresholds() -> &'static [f32; 255] {
    static TABLE: std::sync::OnceLock<[f32; 255]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0.0f32; 255];
        for (i, slot) in t.iter_mut().enumerate() {
            let k = i as u8 + 1;
            // Bisection on the bit patterns of [0, 1] (non-negative floats order as their bits).
            let (mut lo, mut hi) = (0u32, 1.0f32.to_bits());
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if srgb8(f32::from_bits(mid)) >= k { hi = mid } else { lo = mid + 1 }
            }
            *slot = f32::from_bits(lo);
        }
        t
    })
}

/// The 8-bit sRGB preview of a frame, exposure in stops: `srgb8(v 2^exposure)` per channel.
pub fn to_srgb8(frame: &Frame, exposure: f32) -> Vec<u8> {
    let scale = exposure.exp2();
    let thresholds = srgb8_thresholds();
    frame
        .pixels
        .iter()
        .flat_map(|p| [p[0], p[1], p[2]])
        .map(|v| thresholds.partition_point(|&t| t <= v * scale) as u8)
        .collect()
}

/// Writes the sRGB PNG preview.
pub fn write_png(frame: &Frame, path: &Path, exposure: f32) -> Result<(), OutputError> {
    let bytes = encode_png(frame, exposure)?;
    finish(path, crate::fsutil::write_atomic(path, &bytes))
}

/// `prefix` with `.ext` appended (`out/frame.0001` + `exr`).
pub fn with_extension(prefix: &Path, ext: &str) -> std::path::PathBuf {
    let mut name = prefix.as_os_str().to_os_string();
    name.push(".");
    name.push(ext);
    std::path::PathBuf::from(name)
}

/// Creates the directory `path` goes into.
pub fn ensure_parent(path: &Path) -> Result<(), OutputError> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir).map_err(|e| OutputError::Directory { path: dir.display().to_string(), message: e.to_string() }),
        None => Ok(()),
    }
}

/// Writes `PREFIX.exr` and `PREFIX.png` (creating directories); returns their paths. The two
/// are encoded side by side, the EXR's tiles in parallel (for a command that has the machine).
pub fn write_pair(frame: &Frame, prefix: &Path, exposure: f32, scene_hash: Option<&[u8; 32]>) -> Result<(std::path::PathBuf, std::path::PathBuf), OutputError> {
    ensure_parent(prefix)?;
    let (exr, png) = (with_extension(prefix, "exr"), with_extension(prefix, "png"));
    let (exr_bytes, png_bytes) = rayon::join(|| encode_exr_with(frame, true, scene_hash), || encode_png(frame, exposure));
    finish(&exr, crate::fsutil::write_atomic(&exr, &exr_bytes?))?;
    finish(&png, crate::fsutil::write_atomic(&png, &png_bytes?))?;
    Ok((exr, png))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_srgb_table_gives_the_formulas_byte_for_every_value() {
        let table = srgb8_thresholds();
        let by_table = |v: f32| table.partition_point(|&t| t <= v) as u8;
        // Around every threshold (where an off-by-one would show), on a sweep of [0, 1.2]'s bit
        // patterns, and at the values the formula clamps.
        let mut checked = 0;
        for &t in table.iter() {
            for d in -8i32..=8 {
                let v = f32::from_bits((t.to_bits() as i32 + d).max(0) as u32);
                assert_eq!(by_table(v), srgb8(v), "{v:e} (threshold {t:e})");
                checked += 1;
            }
        }
        for bits in (0..1.2f32.to_bits()).step_by(997) {
            let v = f32::from_bits(bits);
            assert_eq!(by_table(v), srgb8(v), "{v:e}");
            checked += 1;
        }
        for v in [f32::NAN, -f32::NAN, f32::NEG_INFINITY, -1.0, -0.0, 0.0, f32::MIN_POSITIVE, 1.0, 1.0 + f32::EPSILON, 7.5, f32::INFINITY] {
            assert_eq!(by_table(v), srgb8(v), "{v:e}");
        }
        assert!(checked > 1_000_000);
        assert_eq!((srgb8(0.0), srgb8(1.0), srgb8(f32::NAN)), (0, 255, 0));
    }

    #[test]
    fn parallel_exr_bytes_are_the_sequential_ones() {
        // Several 256 x 256 tiles, partial ones at the edges, varied values.
        let (width, height) = (600, 300);
        let pixels = (0..width * height).map(|i| [(i % 977) as f32 * 0.01, (i % 13) as f32, 1.0 / (1 + i % 7) as f32, if i % 5 == 0 { 0.0 } else { 1.0 }]).collect();
        let frame = Frame { width, height, pixels };
        let sequential = encode_exr(&frame, Some(&[7; 32])).unwrap();
        assert_eq!(encode_exr_with(&frame, true, Some(&[7; 32])).unwrap(), sequential);
    }

    #[test]
    fn the_exr_header_has_the_standard_attributes_and_where_the_frame_came_from() {
        use exr::prelude::*;
        let frame = Frame { width: 6, height: 4, pixels: vec![[0.5, 0.25, 1.0, 1.0]; 24] };
        let hash: [u8; 32] = std::array::from_fn(|i| i as u8 * 7);
        let meta = exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(encode_exr(&frame, Some(&hash)).unwrap()), true).unwrap();
        let image = &meta.headers[0].shared_attributes;
        assert_eq!(image.display_window, IntegerBounds::from_dimensions((6, 4)));
        let c = image.chromaticities.expect("chromaticities");
        assert_eq!([c.red, c.green, c.blue, c.white], REC709.map(|(x, y)| Vec2(x, y)));
        let own = &meta.headers[0].own_attributes;
        let text = |name: &str| match own.other.get(&Text::from(name)) {
            Some(AttributeValue::Text(t)) => t.to_string(),
            other => panic!("{name}: {other:?}"),
        };
        assert_eq!(own.software_name.as_ref().map(|t| t.to_string()), Some(format!("hairbake {}", env!("CARGO_PKG_VERSION"))));
        let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(text("hairbake:sceneHash"), hex);
        let plain = exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(encode_exr(&frame, None).unwrap()), true).unwrap();
        assert!(!plain.headers[0].own_attributes.other.contains_key(&Text::from("hairbake:sceneHash")));
    }

    #[test]
    fn exr_and_png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let frame = Frame {
            width: 4,
            height: 2,
            pixels: (0..8).map(|i| [i as f32 * 0.1, 0.5, 2.0, 1.0 - i as f32 * 0.1]).collect(),
        };
        let exr_path = dir.path().join("f.exr");
        write_exr(&frame, &exr_path).unwrap();
        let back = exr::prelude::read_first_rgba_layer_from_file(
            &exr_path,
            |r, _| vec![[0f32; 4]; r.width() * r.height()],
            |px: &mut Vec<[f32; 4]>, pos, (r, g, b, a): (f32, f32, f32, f32)| px[pos.y() * 4 + pos.x()] = [r, g, b, a],
        )
        .unwrap();
        assert_eq!(back.layer_data.channel_data.pixels, frame.pixels);
        let png_path = dir.path().join("f.png");
        write_png(&frame, &png_path, 0.0).unwrap();
        let img = image::open(&png_path).unwrap().into_rgb8();
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(img.get_pixel(0, 0).0, [0, 188, 255]);
        // No temporary files are left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn unwritable_path_is_an_error_naming_it() {
        let frame = Frame { width: 1, height: 1, pixels: vec![[0.0; 4]] };
        let e = write_png(&frame, Path::new("/nonexistent-dir/x.png"), 0.0).unwrap_err().to_string();
        assert!(e.contains("/nonexistent-dir/x.png"), "{e}");
    }

    #[test]
    fn srgb_known_values() {
        assert_eq!(srgb_encode(0.0), 0.0);
        assert!((srgb_encode(1.0) - 1.0).abs() < 1e-6);
        assert!((srgb_encode(0.5) - 0.735_357).abs() < 1e-5);
    }
}
