//! Reading lat-long environments: OpenEXR through the `exr` crate (the first RGBA layer, largest
//! resolution level) and Radiance RGBE `.hdr` through the `image` crate. The format is chosen by
//! file extension. Sizes are checked from the header before pixels are allocated.

use super::LatLong;
use glam::Vec3;
use std::path::Path;

/// The largest environment accepted, in texels per side.
pub const MAX_SIDE: usize = 16384;

/// The largest radiance accepted (sums of many lookups must stay finite in f32).
pub const MAX_RADIANCE: f32 = 1e20;

/// Why an environment could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum EnvironmentError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not a readable OpenEXR image: {message}")]
    Exr { path: String, message: String },
    #[error("{path}: not a readable Radiance .hdr image: {message}")]
    Hdr { path: String, message: String },
    #[error("{path}: unknown environment format (expected .exr or .hdr)")]
    UnknownFormat { path: String },
    #[error("{path}: {width}x{height} is not a lat-long map (need 2 <= height, width = 2 x height, sides <= {MAX_SIDE})")]
    BadSize { path: String, width: usize, height: usize },
    #[error("{path}: texel ({x}, {y}) is not finite or exceeds {MAX_RADIANCE:e}")]
    NonFinite { path: String, x: usize, y: usize },
}

/// Loads a lat-long environment. Negative radiance (filter ringing in some files) is clamped to 0.
pub fn load(path: &Path) -> Result<LatLong, EnvironmentError> {
    load_named(path, &path.display().to_string())
}

/// `load`, naming the file `name` in errors (the path as a scene wrote it, not where it was
/// found: a server's errors never show its own directories).
pub fn load_named(path: &Path, name: &str) -> Result<LatLong, EnvironmentError> {
    let name = name.to_string();
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let (width, height, texels) = match ext.as_deref() {
        Some("exr") => read_exr(path, &name)?,
        Some("hdr") | Some("pic") => read_hdr(path, &name)?,
        _ => return Err(EnvironmentError::UnknownFormat { path: name }),
    };
    finish(name, width, height, texels)
}

fn check_size(path: &str, width: usize, height: usize) -> Result<(), EnvironmentError> {
    if height < 2 || width != 2 * height || width > MAX_SIDE {
        return Err(EnvironmentError::BadSize { path: path.into(), width, height });
    }
    Ok(())
}

fn finish(path: String, width: usize, height: usize, mut texels: Vec<Vec3>) -> Result<LatLong, EnvironmentError> {
    if let Some(i) = texels.iter().position(|t| !(t.is_finite() && t.max_element() <= MAX_RADIANCE)) {
        return Err(EnvironmentError::NonFinite { path, x: i % width, y: i / width });
    }
    for t in &mut texels {
        *t = t.max(Vec3::ZERO);
    }
    Ok(LatLong { width, height, texels, rotation: 0.0 })
}

type Texels = (usize, usize, Vec<Vec3>);

fn read_exr(path: &Path, name: &str) -> Result<Texels, EnvironmentError> {
    let err = |e: exr::error::Error| match e {
        exr::error::Error::Io(source) => EnvironmentError::Io { path: name.into(), source },
        other => EnvironmentError::Exr { path: name.into(), message: other.to_string() },
    };
    let meta = exr::meta::MetaData::read_from_file(path, false).map_err(err)?;
    if meta.headers.is_empty() {
        return Err(EnvironmentError::Exr { path: name.into(), message: "no layers".into() });
    }
    // The reader takes the first layer with RGB channels, which need not be the first header:
    // bound them all before it allocates one of them.
    // Its tiles and offset tables too, which a crafted header can make huge (found by fuzzing:
    // a 2 KiB file whose 16 x 8 layer declared 256 x 1,048,832 tiles took 1.8 GiB): a tile may
    // exceed its layer only up to 256 texels a side, and every chunk's offset must fit in the file.
    let file_len = std::fs::metadata(path).map_err(|source| EnvironmentError::Io { path: name.into(), source })?.len();
    let mut offsets = 0u64;
    for header in meta.headers.iter() {
        let size = header.layer_size;
        if size.width() > MAX_SIDE || size.height() > MAX_SIDE {
            return Err(EnvironmentError::BadSize { path: name.into(), width: size.width(), height: size.height() });
        }
        if let exr::meta::BlockDescription::Tiles(tiles) = &header.blocks {
            let t = tiles.tile_size;
            if t.width() > size.width().max(256) || t.height() > size.height().max(256) {
                return Err(EnvironmentError::Exr { path: name.into(), message: format!("tiles of {}x{} for a {}x{} layer", t.width(), t.height(), size.width(), size.height()) });
            }
        }
        offsets = offsets.saturating_add(8u64.saturating_mul(header.chunk_count as u64));
    }
    if offsets > file_len {
        return Err(EnvironmentError::Exr { path: name.into(), message: format!("its headers declare more chunks than its {file_len} bytes can hold") });
    }
    let image = exr::prelude::read_first_rgba_layer_from_file(
        path,
        |resolution, _| (resolution.width(), vec![Vec3::ZERO; resolution.width() * resolution.height()]),
        |(w, texels): &mut (usize, Vec<Vec3>), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
            texels[pos.y() * *w + pos.x()] = Vec3::new(r, g, b);
        },
    )
    .map_err(err)?;
    let (w, texels) = image.layer_data.channel_data.pixels;
    let h = texels.len() / w.max(1);
    check_size(name, w, h)?;
    Ok((w, h, texels))
}

fn read_hdr(path: &Path, name: &str) -> Result<Texels, EnvironmentError> {
    use image::ImageDecoder;
    let file = std::fs::File::open(path).map_err(|source| EnvironmentError::Io { path: name.into(), source })?;
    let hdr_err = |e: image::ImageError| EnvironmentError::Hdr { path: name.into(), message: e.to_string() };
    let decoder = image::codecs::hdr::HdrDecoder::new(std::io::BufReader::new(file)).map_err(hdr_err)?;
    let (w, h) = decoder.dimensions();
    check_size(name, w as usize, h as usize)?;
    let img = image::DynamicImage::from_decoder(decoder).map_err(hdr_err)?.into_rgb32f();
    let texels = img.pixels().map(|p| Vec3::new(p[0], p[1], p[2])).collect();
    Ok((w as usize, h as usize, texels))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_round_trip_is_exact_in_f32() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("env.exr");
        let map = LatLong::from_fn(16, 8, |d| (d + Vec3::ONE) * 3.0);
        let m = map.clone();
        exr::prelude::write_rgba_file(&path, 16, 8, move |x, y| {
            let t = m.texels[y * 16 + x];
            (t.x, t.y, t.z, 1.0f32)
        })
        .unwrap();
        assert_eq!(load(&path).unwrap(), map);
    }

    #[test]
    fn an_exr_declaring_tiles_far_larger_than_its_layer_is_refused_before_allocating_them() {
        // A tiled 16 x 8 image whose header claims 64 x 65,536 tiles (the fuzzer's find was of
        // this shape): refused by the check, where the reader would allocate 64 MiB per channel.
        use exr::prelude::*;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiles.exr");
        let channels = SpecificChannels::rgba(|_: Vec2<usize>| (1.0f32, 1.0f32, 1.0f32, 1.0f32));
        let mut layer = Layer::new((16, 8), LayerAttributes::named("env"), Encoding::UNCOMPRESSED, channels);
        layer.encoding.blocks = Blocks::Tiles(Vec2(16, 8));
        Image::from_layer(layer).write().to_file(&path).unwrap();
        assert!(load(&path).is_ok());
        // The tile height is a u32 at a fixed place after the "tiles" attribute's name and type.
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.windows(6).position(|w| w == b"tiles\0").unwrap() + b"tiles\0tiledesc\0".len() + 4;
        bytes[at + 4..at + 8].copy_from_slice(&65_536u32.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(e.contains("tiles of 16x65536 for a 16x8 layer"), "{e}");
    }

    #[test]
    fn bad_files_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.exr");
        let e = load(&missing).unwrap_err().to_string();
        assert!(e.contains("missing.exr"), "{e}");
        let junk = dir.path().join("junk.hdr");
        std::fs::write(&junk, b"not an hdr file").unwrap();
        assert!(matches!(load(&junk), Err(EnvironmentError::Hdr { .. })));
        let junk = dir.path().join("junk.exr");
        std::fs::write(&junk, b"not an exr file").unwrap();
        assert!(matches!(load(&junk), Err(EnvironmentError::Exr { .. })));
        let other = dir.path().join("env.png");
        std::fs::write(&other, b"").unwrap();
        assert!(matches!(load(&other), Err(EnvironmentError::UnknownFormat { .. })));
        // Not 2:1.
        let square = dir.path().join("square.exr");
        exr::prelude::write_rgba_file(&square, 8, 8, |_, _| (1f32, 1f32, 1f32, 1f32)).unwrap();
        assert!(matches!(load(&square), Err(EnvironmentError::BadSize { width: 8, height: 8, .. })));
        // Infinite radiance.
        let inf = dir.path().join("inf.exr");
        exr::prelude::write_rgba_file(&inf, 8, 4, |x, y| {
            let v = if (x, y) == (3, 2) { f32::INFINITY } else { 1.0 };
            (v, 1f32, 1f32, 1f32)
        })
        .unwrap();
        assert!(matches!(load(&inf), Err(EnvironmentError::NonFinite { x: 3, y: 2, .. })));
    }

    #[test]
    #[cfg_attr(not(shared_data), ignore = "needs ../shared/data/probes/grace.hdr, absent here")]
    fn real_probe_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/probes/grace.hdr");
        let map = load(&path).unwrap();
        assert_eq!((map.width, map.height), (256, 128));
        assert!(map.mean().max_element() > 0.0);
        assert!(map.texels.iter().all(|t| t.is_finite() && t.min_element() >= 0.0));
    }
}
