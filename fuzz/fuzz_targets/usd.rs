//! USD layers: the bytes written to a file as `.usda` (text: a first byte `#`), `.usdz` (a zip:
//! `P`) or `.usdc` (anything else), then read as a groom (`usd::read_curves`) and a skin
//! (`usd::read_mesh`) at `/Fur` and `/Skin`, and as the bake's vertex map. The reader turns the
//! USD crate's own panics into errors, so that hook is silenced while it reads; a panic of ours
//! anywhere else still aborts, as every target's does.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let ext = match data.first() {
        Some(b'#') => "usda",
        Some(b'P') => "usdz",
        _ => "usdc",
    };
    let path = std::env::temp_dir().join(format!("hairbake-fuzz-usd-{}.{ext}", std::process::id()));
    std::fs::write(&path, data).expect("a temporary file");
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let curves = hairbake::usd::read_curves(&path, "f", "/Fur", None, 0.01, 1 << 20);
    let mesh = hairbake::usd::read_mesh(&path, "f", "/Skin", None);
    let map = hairbake::usd::vertex_map(&path, "f", "/Fur");
    std::panic::set_hook(hook);
    if let Ok(hair) = curves {
        assert_eq!(hair.starts.len(), hair.n_strands() + 1);
        assert_eq!(hair.points.len(), hair.widths.len());
        assert!(hair.points.iter().all(|p| p.is_finite()) && hair.widths.iter().all(|w| w.is_finite() && *w >= 0.0));
        if let Ok(map) = map {
            assert!(map.iter().all(|&i| (i as usize) < hair.points.len()), "the vertex map points into the strands");
        }
    }
    if let Ok(mesh) = mesh {
        assert!(mesh.triangles.iter().flatten().all(|&v| (v as usize) < mesh.positions.len()));
    }
});
