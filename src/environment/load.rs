//! Reading lat-long environments: OpenEXR through the `exr` crate and Radiance RGBE `.hdr`
//! through the `image` crate. The format is chosen by file extension. Sizes are checked from the
//! header before pixels are allocated.
//!
//! An OpenEXR file may hold several RGB layers, as DCCs save them: parts (multi-part files, each
//! part's `name`), and channel names with layer prefixes (`Image.R`, `Combined.R`,
//! `View Layer.Combined.R`, Blender's multilayer files). A layer is a part's channels `P.R`,
//! `P.G`, `P.B` sharing a prefix `P` (none: plain `R`, `G`, `B`), named by the part's name and
//! the prefix joined by a dot (`View Layer.Combined`; `""` for plain channels of an unnamed
//! part). Half, float and uint samples are read, at the largest resolution level; deep parts and
//! subsampled channels are refused. The layer is the scene's `environment.file.layer`; without
//! one, the file's only layer, or its unnamed one; else the error lists the layers to choose from.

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
    #[error("{path}: no layer has R, G and B channels (its channels: {channels})")]
    NoRgbLayer { path: String, channels: String },
    #[error("{path} has {count} RGB layers: name one in environment.file.layer (one of {layers})")]
    AmbiguousLayer { path: String, count: usize, layers: String },
    #[error("{path} has no RGB layer {layer:?} (its layers: {layers})")]
    UnknownLayer { path: String, layer: String, layers: String },
    #[error("{path}: a Radiance .hdr has no layers (environment.file.layer is for OpenEXR files)")]
    LayerOfHdr { path: String },
}

/// Loads a lat-long environment. Negative radiance (filter ringing in some files) is clamped to 0.
pub fn load(path: &Path) -> Result<LatLong, EnvironmentError> {
    load_named(path, &path.display().to_string())
}

/// `load`, naming the file `name` in errors (the path as a scene wrote it, not where it was
/// found: a server's errors never show its own directories).
pub fn load_named(path: &Path, name: &str) -> Result<LatLong, EnvironmentError> {
    load_layer(path, name, None)
}

/// `load_named`, reading the OpenEXR layer `layer` (module doc; `None`: the only one, or the
/// unnamed one).
pub fn load_layer(path: &Path, name: &str, layer: Option<&str>) -> Result<LatLong, EnvironmentError> {
    let name = name.to_string();
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let (width, height, texels) = match ext.as_deref() {
        Some("exr") => read_exr(path, &name, layer)?,
        Some("hdr") | Some("pic") if layer.is_some() => return Err(EnvironmentError::LayerOfHdr { path: name }),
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

/// An RGB layer of an OpenEXR file (module doc): its part, its name and its R, G and B channels'
/// indices in the part's channel list.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbLayer {
    pub part: usize,
    pub name: String,
    pub channels: [usize; 3],
}

/// The RGB layers of `headers`, part by part, prefixes in sorted order (`""` first).
pub fn rgb_layers(headers: &[exr::meta::header::Header]) -> Vec<RgbLayer> {
    let mut out = Vec::new();
    for (part, header) in headers.iter().enumerate() {
        if header.deep {
            continue;
        }
        let part_name = header.own_attributes.layer_name.as_ref().map(|t| t.to_string()).unwrap_or_default();
        let mut groups: std::collections::BTreeMap<String, [Option<usize>; 3]> = Default::default();
        for (c, channel) in header.channels.list.iter().enumerate() {
            let full = channel.name.to_string();
            let (prefix, suffix) = full.rsplit_once('.').unwrap_or(("", full.as_str()));
            let k = match suffix {
                "R" => 0,
                "G" => 1,
                "B" => 2,
                _ => continue,
            };
            groups.entry(prefix.to_string()).or_default()[k].get_or_insert(c);
        }
        for (prefix, found) in groups {
            if let [Some(r), Some(g), Some(b)] = found {
                let name = match (part_name.is_empty(), prefix.is_empty()) {
                    (true, _) => prefix,
                    (false, true) => part_name.clone(),
                    (false, false) => format!("{part_name}.{prefix}"),
                };
                out.push(RgbLayer { part, name, channels: [r, g, b] });
            }
        }
    }
    out
}

/// The layer `wanted` of `layers` (module doc), or the error naming the choices.
fn choose_layer<'a>(layers: &'a [RgbLayer], wanted: Option<&str>, path: &str, headers: &[exr::meta::header::Header]) -> Result<&'a RgbLayer, EnvironmentError> {
    let list = || layers.iter().map(|l| format!("{:?}", l.name)).collect::<Vec<_>>().join(", ");
    match (wanted, layers) {
        (Some(w), _) => layers.iter().find(|l| l.name == w).ok_or_else(|| EnvironmentError::UnknownLayer { path: path.into(), layer: w.into(), layers: if layers.is_empty() { "none".into() } else { list() } }),
        (None, []) => {
            let mut channels: Vec<String> = headers.iter().flat_map(|h| h.channels.list.iter().map(|c| c.name.to_string())).collect();
            const SHOWN: usize = 12;
            let more = channels.len().saturating_sub(SHOWN);
            channels.truncate(SHOWN);
            let mut channels = channels.join(", ");
            if more > 0 {
                channels += &format!(" and {more} more");
            }
            Err(EnvironmentError::NoRgbLayer { path: path.into(), channels: if channels.is_empty() { "none".into() } else { channels } })
        }
        (None, [one]) => Ok(one),
        (None, _) => layers.iter().find(|l| l.name.is_empty()).ok_or_else(|| EnvironmentError::AmbiguousLayer { path: path.into(), count: layers.len(), layers: list() }),
    }
}

fn read_exr(path: &Path, name: &str, layer: Option<&str>) -> Result<Texels, EnvironmentError> {
    use exr::block::reader::ChunksReader;
    use exr::prelude::{SampleType, f16};
    let err = |e: exr::error::Error| match e {
        exr::error::Error::Io(source) => EnvironmentError::Io { path: name.into(), source },
        other => EnvironmentError::Exr { path: name.into(), message: other.to_string() },
    };
    let file = std::fs::File::open(path).map_err(|source| EnvironmentError::Io { path: name.into(), source })?;
    let file_len = file.metadata().map_err(|source| EnvironmentError::Io { path: name.into(), source })?.len();
    let reader = exr::block::read(std::io::BufReader::new(file), false).map_err(err)?;
    let headers = reader.headers();
    if headers.is_empty() {
        return Err(EnvironmentError::Exr { path: name.into(), message: "no layers".into() });
    }
    // Every part's tiles and offset tables are bounded before any is read, as a crafted header
    // can make them huge (found by fuzzing: a 2 KiB file whose 16 x 8 layer declared
    // 256 x 1,048,832 tiles took 1.8 GiB): a tile may exceed its layer only up to 256 texels a
    // side, and every chunk's offset must fit in the file.
    let mut offsets = 0u64;
    for header in headers {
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
    let layers = rgb_layers(headers);
    let chosen = choose_layer(&layers, layer, name, headers)?.clone();
    let header = &headers[chosen.part];
    let (w, h) = (header.layer_size.width(), header.layer_size.height());
    check_size(name, w, h)?;
    for &c in &chosen.channels {
        let channel = &header.channels.list[c];
        if channel.sampling != exr::math::Vec2(1, 1) {
            return Err(EnvironmentError::Exr { path: name.into(), message: format!("channel {} is subsampled ({}x{})", channel.name, channel.sampling.x(), channel.sampling.y()) });
        }
    }
    let types = chosen.channels.map(|c| header.channels.list[c].sample_type);
    let mut texels = vec![Vec3::ZERO; w * h];
    let part = chosen.part;
    let reader = reader.filter_chunks(false, |_, tile, block| block.layer == part && tile.is_largest_resolution_level()).map_err(err)?;
    reader
        .decompress_sequential(false, |meta, block| {
            for line in block.lines(&meta.headers[block.index.layer].channels) {
                let Some(k) = chosen.channels.iter().position(|&c| c == line.location.channel) else { continue };
                let (x0, y, n) = (line.location.position.x(), line.location.position.y(), line.location.sample_count);
                if y >= h || x0 + n > w {
                    return Err(exr::error::Error::Invalid("a line outside its layer".into()));
                }
                let row = &mut texels[y * w + x0..y * w + x0 + n];
                match types[k] {
                    SampleType::F16 => row.iter_mut().zip(line.read_samples::<f16>()).try_for_each(|(t, v)| v.map(|v| t[k] = v.to_f32()))?,
                    SampleType::F32 => row.iter_mut().zip(line.read_samples::<f32>()).try_for_each(|(t, v)| v.map(|v| t[k] = v))?,
                    SampleType::U32 => row.iter_mut().zip(line.read_samples::<u32>()).try_for_each(|(t, v)| v.map(|v| t[k] = v as f32))?,
                }
            }
            Ok(())
        })
        .map_err(err)?;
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

    /// A 16 x 8 map's channels as DCCs name them: `prefix.R`, `.G`, `.B` (and `.A`) holding
    /// `value(x, y) * (1, 2, 3)` in half (`half`) or float.
    fn named_rgb(prefix: &str, half: bool, value: impl Fn(usize, usize) -> f32) -> Vec<exr::prelude::AnyChannel<exr::prelude::FlatSamples>> {
        use exr::prelude::*;
        let (w, h) = (16, 8);
        let at = |k: f32| -> Vec<f32> { (0..w * h).map(|i| value(i % w, i / w) * k).collect() };
        let name = |c: &str| if prefix.is_empty() { c.to_string() } else { format!("{prefix}.{c}") };
        let samples = |v: Vec<f32>| if half { FlatSamples::F16(v.into_iter().map(f16::from_f32).collect()) } else { FlatSamples::F32(v) };
        vec![
            AnyChannel::new(name("R").as_str(), samples(at(1.0))),
            AnyChannel::new(name("G").as_str(), samples(at(2.0))),
            AnyChannel::new(name("B").as_str(), samples(at(3.0))),
            AnyChannel::new(name("A").as_str(), samples(at(0.0))),
        ]
    }

    fn expect_map(map: &LatLong, value: impl Fn(usize, usize) -> f32) {
        assert_eq!((map.width, map.height), (16, 8));
        for y in 0..8 {
            for x in 0..16 {
                let v = value(x, y);
                assert_eq!(map.texels[y * 16 + x], Vec3::new(v, 2.0 * v, 3.0 * v), "({x}, {y})");
            }
        }
    }

    #[test]
    fn layers_are_read_as_dccs_write_them() {
        use exr::prelude::*;
        let dir = tempfile::tempdir().unwrap();
        // Values exact in half: multiples of 1/8 up to 48.
        let combined = |x: usize, y: usize| (x + 16 * y) as f32 / 8.0;
        let noisy = |x: usize, y: usize| 1.0 + (x * y) as f32 / 4.0;

        // Blender's multilayer file: one part, channels prefixed by view layer and pass.
        let blender = dir.path().join("blender.exr");
        let mut channels = named_rgb("View Layer.Combined", false, combined);
        channels.extend(named_rgb("View Layer.Noisy Image", true, noisy));
        channels.push(AnyChannel::new("View Layer.Depth.Z", FlatSamples::F32(vec![1.0; 128])));
        let layer = Layer::new((16, 8), LayerAttributes::default(), Encoding::FAST_LOSSLESS, AnyChannels::sort(channels.into()));
        Image::from_layer(layer).write().to_file(&blender).unwrap();
        let e = load(&blender).unwrap_err().to_string();
        assert!(e.contains("has 2 RGB layers: name one in environment.file.layer (one of \"View Layer.Combined\", \"View Layer.Noisy Image\")"), "{e}");
        expect_map(&load_layer(&blender, "b.exr", Some("View Layer.Combined")).unwrap(), combined);
        expect_map(&load_layer(&blender, "b.exr", Some("View Layer.Noisy Image")).unwrap(), noisy);
        let e = load_layer(&blender, "b.exr", Some("Combined")).unwrap_err().to_string();
        assert!(e.contains("b.exr has no RGB layer \"Combined\" (its layers: \"View Layer.Combined\", \"View Layer.Noisy Image\")"), "{e}");

        // A multi-part file: an RGB part named "Image" (half) beside a depth part; the layer is
        // the part's name, and the only one is taken without asking.
        let parts = dir.path().join("parts.exr");
        let depth = Layer::new((16, 8), LayerAttributes::named("Depth"), Encoding::FAST_LOSSLESS, AnyChannels::sort(vec![AnyChannel::new("Z", FlatSamples::F32(vec![2.0; 128]))].into()));
        let image = Layer::new((16, 8), LayerAttributes::named("Image"), Encoding::FAST_LOSSLESS, AnyChannels::sort(named_rgb("", true, noisy).into()));
        Image::empty(ImageAttributes::new(IntegerBounds::from_dimensions((16, 8)))).with_layer(depth).with_layer(image).write().to_file(&parts).unwrap();
        expect_map(&load(&parts).unwrap(), noisy);
        expect_map(&load_layer(&parts, "p.exr", Some("Image")).unwrap(), noisy);

        // Plain R, G, B beside an AOV: the plain ones, unless the AOV is named.
        let aov = dir.path().join("aov.exr");
        let mut channels = named_rgb("", false, combined);
        channels.extend(named_rgb("diffuse", false, noisy));
        let layer = Layer::new((16, 8), LayerAttributes::default(), Encoding::FAST_LOSSLESS, AnyChannels::sort(channels.into()));
        Image::from_layer(layer).write().to_file(&aov).unwrap();
        expect_map(&load(&aov).unwrap(), combined);
        expect_map(&load_layer(&aov, "a.exr", Some("diffuse")).unwrap(), noisy);

        // No RGB at all: the channels there are are named.
        let grey = dir.path().join("grey.exr");
        let layer = Layer::new((16, 8), LayerAttributes::default(), Encoding::FAST_LOSSLESS, AnyChannels::sort(vec![AnyChannel::new("Y", FlatSamples::F32(vec![1.0; 128]))].into()));
        Image::from_layer(layer).write().to_file(&grey).unwrap();
        let e = load_layer(&grey, "g.exr", None).unwrap_err().to_string();
        assert_eq!(e, "g.exr: no layer has R, G and B channels (its channels: Y)");
        let e = load_layer(&grey, "g.exr", Some("x")).unwrap_err().to_string();
        assert_eq!(e, "g.exr has no RGB layer \"x\" (its layers: none)");

        // A layer asked of a Radiance file.
        let hdr = dir.path().join("env.hdr");
        std::fs::write(&hdr, b"").unwrap();
        assert!(matches!(load_layer(&hdr, "e.hdr", Some("Image")), Err(EnvironmentError::LayerOfHdr { .. })));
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
