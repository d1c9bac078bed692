//! Environment maps through our loader (`environment::load`), as `.hdr` and as `.exr`: the
//! bytes go to a file in /dev/shm (the loader reads files), once under each extension.
#![no_main]
use std::io::Write;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = std::path::Path::new(if std::path::Path::new("/dev/shm").is_dir() { "/dev/shm" } else { "/tmp" });
    for ext in ["hdr", "exr"] {
        let path = dir.join(format!("hairbake-fuzz-{}.{ext}", std::process::id()));
        std::fs::File::create(&path).and_then(|mut f| f.write_all(data)).expect("a scratch file");
        if let Ok(env) = hairbake::environment::load::load(&path) {
            assert_eq!(env.texels.len(), env.width * env.height);
            assert!(env.texels.iter().all(|t| t.is_finite() && t.min_element() >= 0.0));
        }
        let _ = std::fs::remove_file(&path);
    }
});
