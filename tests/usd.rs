//! USD grooms and skins (`hairbake::usd`), on fixtures written by Pixar's own library
//! (`tests/usd/make_fixtures.py`, committed): the same groom as `.hair`, `.usda`, `.usdc` and
//! `.usdz` reads to the same floats and draws the same frame bit for bit; every basis, width
//! interpolation and transform reads to the points expected of it; malformed files are errors
//! naming the file and the prim.

use hairbake::glam::Vec3;
use hairbake::pipeline::{Planning, Session};
use hairbake::render::Frame;
use hairbake::usd::{frames, read_curves, read_mesh};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/usd").join(name)
}

fn hash(f: &Frame) -> String {
    let mut h = blake3::Hasher::new();
    for c in f.pixels.iter().flatten() {
        h.update(&c.to_le_bytes());
    }
    h.finalize().to_hex().to_string()
}

/// The frame of a scene whose skin is the fixture's `/Skin` and whose hair section is `hair`.
fn frame_with(hair: &str) -> String {
    let json = format!(
        r#"{{"skin": {{"usd": {{"path": "groom.usda", "prim": "/Skin"}}}}, "hair": {hair}, "image": {{"width": 96, "height": 72}}, "camera": {{"eye": [0, -2.5, 1.8], "target": [0, 0, 0.3]}}, "shading": {{"lights": "off"}}}}"#
    );
    let desc = hairbake::scene::parse(&json, "usd test").unwrap();
    let scene = hairbake::scene::build(&desc, &fixture(""), "usd test").unwrap();
    let mut session = Session::new(scene, &Planning::Plan(hairbake::plan::Request::default()));
    let (bake, _) = session.bake(&Default::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap();
    session.adopt(bake, None);
    let (frame, _) = session.frame(None, &session.view(), &|_, _, _| {});
    assert!(frame.pixels.iter().any(|p| p[3] > 0.0), "the groom is in view");
    hash(&frame)
}

#[test]
fn the_same_groom_as_hair_usda_usdc_and_usdz_reads_and_draws_the_same() {
    let hair = hairbake::strands::cyhair::parse(&std::fs::read(fixture("groom.hair")).unwrap(), 0.01, 1 << 20).unwrap().hair;
    assert_eq!(hair.n_strands(), 24);
    for name in ["groom.usda", "groom.usdc", "groom.usdz"] {
        let got = read_curves(&fixture(name), name, "/Fur", None, 0.003, 1 << 20).unwrap();
        assert_eq!(got.starts, hair.starts, "{name}");
        assert_eq!(got.points, hair.points, "{name}");
        assert_eq!(got.widths, hair.widths, "{name}");
        let skin = read_mesh(&fixture(name), name, "/Skin", None).unwrap();
        assert_eq!((skin.positions.len(), skin.triangles.len()), (10, 4 * 2 + 2), "{name}: quads fanned into two triangles");
        // The authored normals, not computed ones: the rim vertex's leans out along +x.
        assert!((skin.normals[9] - Vec3::new(0.3713907, 0.0, 0.92847675)).length() < 1e-6, "{name}: {}", skin.normals[9]);
    }
    let expect = frame_with(r#"{"file": {"path": "groom.hair"}}"#);
    for name in ["groom.usda", "groom.usdc", "groom.usdz"] {
        assert_eq!(frame_with(&format!(r#"{{"usd": {{"path": "{name}", "prim": "/Fur"}}}}"#)), expect, "{name}");
    }
}

fn close(a: &[Vec3], b: &[Vec3]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (*x - *y).length() < 1e-5)
}

fn along_z(z: &[f32]) -> Vec<Vec3> {
    z.iter().map(|&z| Vec3::new(0.0, 0.0, z)).collect()
}

#[test]
fn every_basis_width_interpolation_and_transform_reads_as_expected() {
    let shapes = fixture("shapes.usda");
    let read = |prim: &str| read_curves(&shapes, "shapes.usda", prim, None, 0.003, 1 << 20);
    // Linear: the vertices; a constant width.
    let linear = read("/Shapes/Linear").unwrap();
    assert!(close(&linear.points, &along_z(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])));
    assert_eq!(linear.widths, vec![0.5; 7]);
    // B-spline, nonperiodic: the knots of two curves (a straight line's are its inner vertices),
    // a width per curve.
    let bspline = read("/Shapes/Bspline").unwrap();
    assert_eq!(bspline.starts, vec![0, 5, 10]);
    assert!(close(&bspline.points[..5], &along_z(&[1.0, 2.0, 3.0, 4.0, 5.0])));
    assert_eq!(bspline.widths, [vec![0.25; 5], vec![0.75; 5]].concat());
    // Bezier: each segment at its thirds, and the end; varying widths at the segment ends.
    let bezier = read("/Shapes/Bezier").unwrap();
    assert!(close(&bezier.points, &along_z(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])));
    let widths: Vec<f32> = [0.1, 0.1 + 0.1 / 3.0, 0.1 + 0.2 / 3.0, 0.2, 0.2 + 0.1 / 3.0, 0.2 + 0.2 / 3.0, 0.3].to_vec();
    assert!(bezier.widths.iter().zip(&widths).all(|(a, b)| (a - b).abs() < 1e-6), "{:?}", bezier.widths);
    // Catmull-Rom, nonperiodic: the first and last vertices only steer; vertex widths follow.
    let catmull_rom = read("/Shapes/CatmullRom").unwrap();
    assert!(close(&catmull_rom.points, &along_z(&[1.0, 2.0, 3.0, 4.0, 5.0])));
    assert!(catmull_rom.widths.iter().zip([0.2, 0.3, 0.4, 0.5, 0.6]).all(|(a, b)| (a - b).abs() < 1e-6), "{:?}", catmull_rom.widths);
    // Under /Xf (translate 1, 2, 3) with its own rotateZ 90 and scale 2: the points in world
    // space, the width scaled with them.
    let moved = read("/Xf/Moved").unwrap();
    assert!(close(&moved.points, &[Vec3::new(1.0, 4.0, 3.0), Vec3::new(1.0, 6.0, 3.0)]), "{:?}", moved.points);
    assert!(moved.widths.iter().all(|&w| (w - 1.0).abs() < 1e-6), "{:?}", moved.widths);
    // Refused, naming file and prim.
    let e = |prim: &str| read(prim).unwrap_err().to_string();
    assert_eq!(e("/Periodic"), "shapes.usda: /Periodic: periodic curves are not strands (their wrap is periodic)");
    assert_eq!(e("/Hermite"), "shapes.usda: /Hermite: curve 0: the hermite basis is not read");
    assert_eq!(e("/Nope"), "shapes.usda: /Nope: no such prim");
    assert_eq!(e("/Anim"), "shapes.usda: /Anim: is a Mesh, not a BasisCurves");
    assert_eq!(e("Fur"), "shapes.usda: Fur: not an absolute prim path (e.g. /Groom/Fur)");
    // A time-sampled mesh: its frames, and each frame's points.
    assert_eq!(frames(&shapes, "shapes.usda", "/Anim").unwrap(), vec![0.0, 1.0, 2.0]);
    for t in [0.0f32, 1.0, 2.0] {
        let mesh = read_mesh(&shapes, "shapes.usda", "/Anim", Some(f64::from(t))).unwrap();
        assert_eq!(mesh.triangles.len(), 2);
        assert!(mesh.positions.iter().all(|p| p.z == t), "{t}: {:?}", mesh.positions);
    }
    assert_eq!(frames(&fixture("groom.usda"), "groom.usda", "/Skin").unwrap(), Vec::<f64>::new());
}

#[test]
fn malformed_files_are_errors_naming_the_file_and_the_prim() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let curves = |body: &str| format!("#usda 1.0\ndef BasisCurves \"Fur\"\n{{\n    uniform token type = \"linear\"\n{body}\n}}\n");
    let counts = write("counts.usda", &curves("    int[] curveVertexCounts = [3, 3]\n    point3f[] points = [(0, 0, 0), (0, 0, 1), (0, 0, 2), (1, 0, 0), (1, 0, 1)]"));
    let e = read_curves(&counts, "counts.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string();
    assert_eq!(e, "counts.usda: /Fur: curveVertexCounts add up to 6 but there are 5 points");
    let short = write("short.usda", &curves("    int[] curveVertexCounts = [1]\n    point3f[] points = [(0, 0, 0)]"));
    assert_eq!(read_curves(&short, "short.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string(), "short.usda: /Fur: curve 0 has 1 vertices (a strand needs 2)");
    let widths = write("widths.usda", &curves("    int[] curveVertexCounts = [2]\n    point3f[] points = [(0, 0, 0), (0, 0, 1)]\n    float[] widths = [0.1, 0.2, 0.3] (interpolation = \"vertex\")"));
    assert_eq!(read_curves(&widths, "widths.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string(), "widths.usda: /Fur: 3 widths for Vertex interpolation, which needs 2");
    let nan = write("nan.usda", &curves("    int[] curveVertexCounts = [2]\n    point3f[] points = [(0, 0, 0), (0, nan, 1)]"));
    let e = read_curves(&nan, "nan.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string();
    assert!(e.starts_with("nan.usda: /Fur: point 1 is not finite"), "{e}");
    let many = write("many.usda", &curves("    int[] curveVertexCounts = [2]\n    point3f[] points = [(0, 0, 0), (0, 0, 1)]"));
    assert_eq!(read_curves(&many, "many.usda", "/Fur", None, 0.01, 1).unwrap_err().to_string(), "many.usda: /Fur: 2 points, more than the limit of 1");
    let mesh = write("mesh.usda", "#usda 1.0\ndef Mesh \"Skin\"\n{\n    int[] faceVertexCounts = [3]\n    int[] faceVertexIndices = [0, 1, 7]\n    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]\n}\n");
    assert_eq!(read_mesh(&mesh, "mesh.usda", "/Skin", None).unwrap_err().to_string(), "mesh.usda: /Skin: faceVertexIndices[2] = 7 is not one of its 3 points");
    // Not USD, and missing.
    let junk = write("junk.usda", "this is not a USD layer");
    let e = read_curves(&junk, "junk.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string();
    assert!(e.starts_with("junk.usda: /Fur: cannot open"), "{e}");
    let e = read_curves(&dir.path().join("missing.usdc"), "missing.usdc", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string();
    assert!(e.starts_with("missing.usdc: /Fur: cannot open"), "{e}");
    // A reference to another file: refused, so a scene reads only the files it names.
    write("other.usda", &curves("    int[] curveVertexCounts = [2]\n    point3f[] points = [(0, 0, 0), (0, 0, 1)]"));
    let referencing = write("ref.usda", "#usda 1.0\ndef \"Fur\" (\n    references = @./other.usda@</Fur>\n)\n{\n}\n");
    let e = read_curves(&referencing, "ref.usda", "/Fur", None, 0.01, 1 << 20).unwrap_err().to_string();
    assert!(e.starts_with("ref.usda: /Fur: composition pulls in 1 other layers"), "{e}");
}

/// The `float[]` or `normal3f[]` attribute `name` of `prim` in the layer at `path`.
fn layer_values(path: &Path, prim: &str, name: &str) -> openusd::sdf::Value {
    let stage = openusd::usd::Stage::open(path.to_str().unwrap()).unwrap();
    stage.prim(prim).attribute(name).get::<openusd::sdf::Value>().unwrap().unwrap_or_else(|| panic!("{prim}.{name}"))
}

#[test]
fn the_bake_goes_out_as_usd_primvars_over_the_groom_and_pixar_s_usd_reads_them() {
    let dir = tempfile::tempdir().unwrap();
    let json = format!(
        r#"{{"skin": {{"usd": {{"path": "{0}", "prim": "/Skin"}}}}, "hair": {{"usd": {{"path": "{0}", "prim": "/Fur"}}}}}}"#,
        fixture("groom.usda").display()
    );
    std::fs::write(dir.path().join("scene.json"), json).unwrap();
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake"))
        .args(["bake", "--scene", "scene.json", "--source", "raytrace", "--rays", "16", "--out", "fur.hbake", "--usd-out", "fur.usda"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let bake = hairbake::bake::file::decode(&std::fs::read(dir.path().join("fur.hbake")).unwrap(), None).unwrap();
    let layer = dir.path().join("fur.usda");
    // The groom is pinned Catmull-Rom: one strand point per vertex, in order.
    let heights = match layer_values(&layer, "/Fur", "primvars:hairbake:occlusionHeight") {
        openusd::sdf::Value::FloatVec(v) => v,
        other => panic!("{other:?}"),
    };
    assert_eq!(heights, bake.attributes.h_o);
    let normals: Vec<openusd::gf::Vec3f> = layer_values(&layer, "/Fur", "primvars:hairbake:occlusionNormal").cast().unwrap();
    assert_eq!(normals.iter().map(|n| Vec3::new(n.x, n.y, n.z)).collect::<Vec<_>>(), bake.attributes.n_o);
    let text = std::fs::read_to_string(&layer).unwrap();
    let hash: String = bake.info.scene_hash.iter().map(|b| format!("{b:02x}")).collect();
    assert!(text.contains(&format!("string sceneHash = \"{hash}\"")), "{text}");
    assert!(text.contains(&format!("float rho = {}", bake.info.rho)), "the calibration's rho");

    // Pixar's own library, where it is installed: the layer over the groom, the primvars read
    // through UsdGeom.PrimvarsAPI.
    let script = r#"
import json, sys
from pxr import Sdf, Usd, UsdGeom
root = Sdf.Layer.CreateAnonymous(".usda")
root.subLayerPaths = [sys.argv[1], sys.argv[2]]
stage = Usd.Stage.Open(root)
prim = stage.GetPrimAtPath("/Fur")
api = UsdGeom.PrimvarsAPI(prim)
h = api.GetPrimvar("hairbake:occlusionHeight")
n = api.GetPrimvar("hairbake:occlusionNormal")
print(json.dumps({"heights": list(h.Get()), "normals": [list(v) for v in n.Get()], "interpolation": h.GetInterpolation(),
    "type": str(n.GetTypeName()), "points": len(UsdGeom.BasisCurves(prim).GetPointsAttr().Get()), "hash": prim.GetCustomDataByKey("hairbake:sceneHash"),
    "rho": prim.GetCustomDataByKey("hairbake:calibration:rho")}))
"#;
    let python = std::process::Command::new("python3").args(["-c", script, layer.to_str().unwrap(), fixture("groom.usda").to_str().unwrap()]).output();
    match python {
        Ok(out) if out.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            let heights: Vec<f32> = v["heights"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(heights, bake.attributes.h_o, "pxr's heights");
            let normals: Vec<Vec3> = v["normals"].as_array().unwrap().iter().map(|n| Vec3::new(n[0].as_f64().unwrap() as f32, n[1].as_f64().unwrap() as f32, n[2].as_f64().unwrap() as f32)).collect();
            assert_eq!(normals, bake.attributes.n_o, "pxr's normals");
            assert_eq!(v["interpolation"], "vertex");
            assert_eq!(v["type"], "normal3f[]");
            assert_eq!(v["points"].as_u64(), Some(bake.attributes.h_o.len() as u64), "one value per vertex of the groom");
            assert_eq!(v["hash"], hash.as_str());
            assert_eq!(v["rho"].as_f64().map(|r| r as f32), Some(bake.info.rho), "the calibration's rho");
        }
        Ok(out) => eprintln!("skipped pxr's round trip: Pixar's USD (pip install usd-core) is not importable here: {}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")),
        Err(e) => eprintln!("skipped pxr's round trip: no python3 ({e})"),
    }

    // A groom that is not USD: defined as /Hair with its strands, which read back as they are.
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake"))
        .args(["bake", "--strands", "200", "--out", "torus.hbake", "--usd-out", "torus.usda"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let hair = read_curves(&dir.path().join("torus.usda"), "torus.usda", "/Hair", None, 0.003, 1 << 20).unwrap();
    let bake = hairbake::bake::file::decode(&std::fs::read(dir.path().join("torus.hbake")).unwrap(), None).unwrap();
    assert_eq!(hair.points, bake.positions);
    assert_eq!(hair.starts, bake.starts);
    let layer = dir.path().join("torus.usda");
    match layer_values(&layer, "/Hair", "primvars:hairbake:occlusionHeight") {
        openusd::sdf::Value::FloatVec(v) => assert_eq!(v, bake.attributes.h_o),
        other => panic!("{other:?}"),
    }
    // Only .usda.
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["bake", "--strands", "200", "--out", "t.hbake", "--usd-out", "t.usdc"]).current_dir(dir.path()).output().unwrap();
    assert!(!run.status.success() && String::from_utf8_lossy(&run.stderr).contains("--usd-out t.usdc: writes a .usda text layer"), "{}", String::from_utf8_lossy(&run.stderr));
}

#[test]
fn a_time_sampled_usd_skin_plays_one_frame_per_sample() {
    let json = r#"{"skin": {"usd": {"path": "shapes.usda", "prim": "/Anim"}}, "hair": {"groom": {"strands": 40}}, "image": {"width": 32, "height": 24}}"#;
    let desc = hairbake::scene::parse(json, "usd test").unwrap();
    let scene = hairbake::scene::build(&desc, &fixture(""), "usd test").unwrap();
    match &scene.motion {
        Some(hairbake::skin::deform::SkinMotion::Sequence(frames)) => {
            assert_eq!(frames.len(), 3);
            for (t, mesh) in frames.iter().enumerate() {
                assert!(mesh.positions.iter().all(|p| p.z == t as f32), "frame {t}: {:?}", mesh.positions);
            }
        }
        other => panic!("no sequence: {other:?}"),
    }
    // The rest pose is the first sample (the points have no default).
    assert!(scene.skin.positions.iter().all(|p| p.z == 0.0));
    let mut session = Session::new(scene, &Planning::Plan(hairbake::plan::Request::default()));
    let (bake, _) = session.bake(&Default::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap();
    session.adopt(bake, None);
    for frame in 0..3 {
        let (image, _) = session.frame(Some(frame), &session.view(), &|_, _, _| {});
        assert!(image.pixels.iter().flatten().all(|v| v.is_finite()), "frame {frame}");
    }
}
