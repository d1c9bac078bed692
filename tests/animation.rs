//! The seed's animation rule: h_O kept, N_O rotated with the skin.

mod common;

use common::deform;
use hairbake::bake::Attributes;
use hairbake::glam::{Quat, Vec3};
use hairbake::pipeline::{Planning, Session};
use hairbake::scene::{self, Scene, desc::*};
use hairbake::skin::Mesh;
use hairbake::skin::deform::SkinMotion;

fn scene_with(strands: u32, animation: Option<AnimationDesc>) -> Scene {
    common::default_animated(strands, 64, 48, animation)
}

/// A session of `scene` shading with `attributes` baked at `bake_frame`.
fn shot(scene: &Scene, attributes: &Attributes, bake_frame: Option<u32>) -> Session {
    let mut session = Session::new(scene.clone(), &Planning::AsWritten);
    session.use_bake(attributes.clone(), bake_frame);
    session
}

#[test]
fn the_identity_deformation_leaves_n_o_exactly_unchanged() {
    let scene = scene_with(500, deform(Deformer::Twist, 0.0, 10));
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&scene);
    let shot = shot(&scene, &attributes, None);
    for f in [0, 5, 9] {
        let (posed, _) = shot.pose(Some(f));
        let rotated = &*posed.attributes;
        assert!(rotated == &attributes, "frame {f}: N_O or h_O changed");
        assert!(*posed.hair == scene.hair, "frame {f}: strands moved");
    }
}

#[test]
fn a_rigid_rotation_of_the_skin_matches_a_re_bake() {
    // The skin turns rigidly: the rotated N_O must equal the skin source re-run on the turned
    // scene (which is exact for the skin source, so the tolerance is rounding: 0.05 degrees).
    let mut scene = scene_with(800, None);
    let q = Quat::from_euler(hairbake::glam::EulerRot::XYZ, 0.4, -0.3, 1.1);
    let turned = Mesh {
        positions: scene.skin.positions.iter().map(|&p| q * p).collect(),
        normals: scene.skin.normals.iter().map(|&n| q * n).collect(),
        triangles: scene.skin.triangles.clone(),
    };
    scene.motion = Some(SkinMotion::Sequence(vec![turned]));
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&scene);
    let shot = shot(&scene, &attributes, None);
    let (pose, _) = shot.pose(Some(0));
    let rotated = pose.attributes.into_owned();
    let posed = Scene { skin: pose.skin.into_owned(), hair: pose.hair.into_owned(), ..scene.clone() };
    for (p, r) in posed.hair.points.iter().zip(&scene.hair.points) {
        assert!(p.distance(q * *r) < 1e-4, "strands move rigidly with the skin");
    }
    let (rebaked, _, _, _) = hairbake::pipeline::skin_source(&posed);
    let n = rotated.len() as f32;
    let mean = (0..rotated.len()).map(|i| rotated.n_o[i].angle_between(rebaked.n_o[i])).sum::<f32>() / n;
    assert!(mean.to_degrees() < 0.05, "mean angle {} degrees", mean.to_degrees());
    assert!(rotated.h_o == attributes.h_o, "h_O changed");
}

#[test]
fn rotated_n_o_stays_unit_and_follows_the_skin_over_a_long_sequence() {
    let scene = scene_with(300, deform(Deformer::Wave, 0.1, 500));
    // Baked on frame 250's pose (the strands and skin as they are there).
    let posed_at = |attributes: &Attributes, bake_frame: Option<u32>, f: u32| {
        let session = shot(&scene, attributes, bake_frame);
        let (pose, _) = session.pose(Some(f));
        (Scene { skin: pose.skin.into_owned(), hair: pose.hair.into_owned(), ..scene.clone() }, pose.attributes.into_owned())
    };
    let placeholder = Attributes::placeholder(scene.hair.n_points());
    let (at_250, _) = posed_at(&placeholder, None, 250);
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&at_250);
    let shot = shot(&scene, &attributes, Some(250));
    // The bake frame itself reproduces the baked attributes (its rotation is the identity, to
    // rounding of the frames' product).
    let (pose, _) = shot.pose(Some(250));
    let worst = pose.attributes.n_o.iter().zip(&attributes.n_o).map(|(a, b)| a.angle_between(*b)).fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "the bake frame turns N_O by {worst} rad");
    let mean_angle = |a: &[Vec3], b: &[Vec3]| a.iter().zip(b).map(|(x, y)| x.angle_between(*y)).sum::<f32>() / a.len() as f32;
    for f in [0, 1, 123, 250, 377, 499] {
        let (pose, _) = shot.pose(Some(f));
        let rotated = &pose.attributes;
        for n in &rotated.n_o {
            assert!(n.is_finite() && (n.length() - 1.0).abs() < 1e-5, "frame {f}: {n}");
        }
        assert!(rotated.h_o == attributes.h_o, "frame {f}: h_O changed");
        // Against the skin source re-run on the posed frame (the nearest skin normal of the
        // moved strands): the rotated N_O follows it (measured: at most 1.5 degrees off, the
        // wave bends the skin between triangles), far closer than the baked N_O left unrotated
        // (up to 9 degrees off); a rotation the wrong way, or by the wrong frame, would not.
        let posed = Scene { skin: pose.skin.into_owned(), hair: pose.hair.into_owned(), ..scene.clone() };
        let (rebaked, _, _, _) = hairbake::pipeline::skin_source(&posed);
        let (followed, left) = (mean_angle(&rotated.n_o, &rebaked.n_o), mean_angle(&attributes.n_o, &rebaked.n_o));
        eprintln!("frame {f}: rotated {:.3} degrees from the re-bake, unrotated {:.3}", followed.to_degrees(), left.to_degrees());
        assert!(followed.to_degrees() < 2.0, "frame {f}: rotated N_O {} degrees from the re-bake", followed.to_degrees());
        if f != 250 {
            assert!(followed < 0.25 * left, "frame {f}: rotated {followed} vs unrotated {left}");
        }
    }
}

#[test]
fn degenerate_skin_triangles_do_not_produce_nan() {
    // A frame that collapses the whole skin to a line and then to a point.
    let mut scene = scene_with(200, None);
    let line = Mesh::new(scene.skin.positions.iter().map(|p| Vec3::new(p.x, 0.0, 0.0)).collect(), scene.skin.triangles.clone()).unwrap();
    let point = Mesh::new(vec![Vec3::ZERO; scene.skin.positions.len()], scene.skin.triangles.clone()).unwrap();
    scene.motion = Some(SkinMotion::Sequence(vec![line, point]));
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&scene);
    let shot = shot(&scene, &attributes, None);
    for f in 0..2 {
        let (posed, _) = shot.pose(Some(f));
        let rotated = &posed.attributes;
        assert!(rotated.n_o.iter().all(|n| n.is_finite() && (n.length() - 1.0).abs() < 1e-4), "frame {f}");
        assert!(posed.hair.points.iter().all(|p| p.is_finite()));
        let (image, _) = shot.frame(Some(f), &shot.view(), &|_, _, _| {});
        assert!(image.pixels.iter().flatten().all(|v| v.is_finite()), "frame {f}");
    }
}

#[test]
fn an_obj_sequence_with_other_topology_is_rejected_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, mesh: &Mesh| {
        let mut text = Vec::new();
        hairbake::skin::obj::write(mesh, &mut text).unwrap();
        std::fs::write(dir.path().join(name), text).unwrap();
    };
    write("skin.obj", &Mesh::torus(1.0, 0.35, 16, 8));
    write("f0.obj", &Mesh::torus(1.0, 0.3, 16, 8));
    write("f1.obj", &Mesh::torus(1.0, 0.35, 17, 8));
    let text = r#"{"skin": {"obj": {"path": "skin.obj"}}, "hair": {"groom": {"strands": 10}},
        "animation": {"obj_sequence": {"paths": ["f0.obj", "f1.obj"]}}}"#;
    let desc = scene::parse(text, "seq.json").unwrap();
    let e = scene::build(&desc, dir.path(), "seq.json").unwrap_err();
    assert_eq!(e.errors[0].path, "animation.obj_sequence.paths[1]");
    assert!(e.to_string().contains("f1.obj") && e.to_string().contains("topology"), "{e}");
    // The same sequence without the bad frame builds and animates.
    let text = r#"{"skin": {"obj": {"path": "skin.obj"}}, "hair": {"groom": {"strands": 10}},
        "animation": {"obj_sequence": {"paths": ["f0.obj"]}}}"#;
    let scene = scene::build(&scene::parse(text, "seq.json").unwrap(), dir.path(), "seq.json").unwrap();
    assert_eq!(scene.motion.unwrap().n_frames(), 1);
}
