//! OBJ skin meshes: `skin::obj::parse`; every triangle it returns indexes its vertices.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = hairbake::skin::obj::parse(data) {
        let n = mesh.positions.len() as u32;
        assert!(mesh.triangles.iter().flatten().all(|&v| v < n));
        assert_eq!(mesh.normals.len(), mesh.positions.len());
    }
});
