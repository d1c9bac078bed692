//! Wavefront OBJ skin meshes: read with `tobj` (all objects merged, polygons triangulated; file
//! normals are ignored and smooth normals recomputed, so the skin source sees one consistent
//! normal field), written as plain `v`/`vn`/`f` text.

use super::{Mesh, MeshError};
use glam::Vec3;
use std::io::Write;

/// Why an OBJ could not become a skin.
#[derive(Debug, thiserror::Error)]
pub enum ObjError {
    #[error("OBJ parse error: {0}")]
    Parse(#[from] tobj::LoadError),
    #[error("OBJ mesh: {0}")]
    Mesh(#[from] MeshError),
}

/// Parses OBJ text into a skin mesh. Material libraries are not read.
///
/// The file's normals and texture coordinates are dropped before tobj sees them (they are not
/// used): a face may then name any normal or texture index, where tobj refused an index out of
/// range, and multiplied a huge one past `usize` (a panic with overflow checks, found by
/// fuzzing).
pub fn parse(text: &[u8]) -> Result<Mesh, ObjError> {
    parse_counted(text).map(|(mesh, _)| mesh)
}

/// `parse`, and how many faces it left out: a triangle that names one vertex twice (no area,
/// whatever the positions), and a repeat of a triangle already read (the same three vertices in
/// the same cyclic order; the other winding is kept, once). Neither changes what the skin covers, but thousands of them at one place made
/// every closest-point search there test them all. Decided by the indices alone, so every frame
/// of an OBJ sequence drops the same faces and keeps the skin's topology.
pub fn parse_counted(text: &[u8]) -> Result<(Mesh, usize), ObjError> {
    let options = tobj::LoadOptions { triangulate: true, single_index: false, ..Default::default() };
    let text = without_normals_and_texcoords(text);
    let (models, _) = tobj::load_obj_buf(&mut std::io::Cursor::new(&text[..]), &options, |_| {
        Err(tobj::LoadError::GenericFailure)
    })?;
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for model in models {
        let m = model.mesh;
        let base = positions.len() as u32;
        positions.extend(m.positions.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])));
        triangles.extend(m.indices.chunks_exact(3).map(|c| [c[0] + base, c[1] + base, c[2] + base]));
    }
    let read = triangles.len();
    let mut seen = std::collections::HashSet::with_capacity(read);
    triangles.retain(|&[a, b, c]| {
        // The same face whichever corner it starts from; the other winding is another face.
        let key = if a <= b && a <= c { [a, b, c] } else if b <= c { [b, c, a] } else { [c, a, b] };
        a != b && b != c && a != c && seen.insert(key)
    });
    let dropped = read - triangles.len();
    Ok((Mesh::new(positions, triangles)?, dropped))
}

/// `text` without its `vn` and `vt` lines (borrowed when it has none). With no normal or texture
/// data, tobj reads a face's `v/vt/vn` references for their positions only.
///
/// A line's keyword is found as tobj finds it: lines split at `\n`, words at any Unicode white
/// space (`str::split_whitespace`: a vertical tab or a no-break space after `vt` still makes a
/// `vt` line). A line that is not UTF-8 is kept; tobj refuses the file for it.
fn without_normals_and_texcoords(text: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    let dropped = |line: &[u8]| std::str::from_utf8(line).is_ok_and(|l| matches!(l.split_whitespace().next(), Some("vn" | "vt")));
    if !text.split(|&b| b == b'\n').any(dropped) {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut kept = Vec::with_capacity(text.len());
    for line in text.split(|&b| b == b'\n').filter(|l| !dropped(l)) {
        kept.extend_from_slice(line);
        kept.push(b'\n');
    }
    std::borrow::Cow::Owned(kept)
}

/// Writes a mesh as OBJ with its vertex normals.
pub fn write(mesh: &Mesh, mut out: impl Write) -> std::io::Result<()> {
    writeln!(out, "# hairbake skin: {} vertices, {} triangles", mesh.positions.len(), mesh.triangles.len())?;
    for p in &mesh.positions {
        writeln!(out, "v {} {} {}", p.x, p.y, p.z)?;
    }
    for n in &mesh.normals {
        writeln!(out, "vn {} {} {}", n.x, n.y, n.z)?;
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        writeln!(out, "f {a}//{a} {b}//{b} {c}//{c}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_geometry() {
        let torus = Mesh::torus(1.0, 0.35, 12, 6);
        let mut text = Vec::new();
        write(&torus, &mut text).unwrap();
        let back = parse(&text).unwrap();
        // tobj renumbers vertices in order of first use: compare triangles by their corners.
        assert_eq!(back.triangles.len(), torus.triangles.len());
        for t in 0..torus.triangles.len() {
            for (a, b) in back.corners(t).iter().zip(torus.corners(t)) {
                assert!(a.distance(b) < 1e-5, "triangle {t}");
            }
        }
        // Recomputed normals are close to the analytic ones on a fine enough torus.
        for t in 0..torus.triangles.len() {
            for k in 0..3 {
                let a = back.normals[back.triangles[t][k] as usize];
                let b = torus.normals[torus.triangles[t][k] as usize];
                assert!(a.dot(b) > 0.9, "triangle {t}");
            }
        }
    }

    #[test]
    fn the_files_normals_and_texture_coordinates_are_ignored_even_out_of_range() {
        // Normal 99 and texture coordinate 7 do not exist, and three times the last normal index
        // is past usize: tobj refused the first and overflowed on the last.
        let text = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nvt 0 0\nf 1//99 2//99 3//99\nf 1/7/1 3/7/1 2/7/6148914691236517206\n";
        let mesh = parse(text).unwrap();
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 1]]);
        assert_eq!(mesh.positions.len(), 3);
    }

    #[test]
    fn a_texture_coordinate_line_is_one_whatever_white_space_follows_its_keyword() {
        // tobj splits words at any Unicode white space: after a vertical tab or a no-break space
        // `vt` is still its keyword, and the face's huge texture index overflowed its bounds
        // check (found by CI's fuzz run, fuzz/regressions/obj/texcoord-after-vertical-tab).
        for sep in ["\u{b}", "\u{a0}", "\t", "\r "] {
            let text = format!("v 0 0 0\nv 1 0 0\nv 0 1 0\n  vt{sep}0.5 0.5\nvn{sep}0 0 1\nf 1/9223372036854775807 2/1 3/1\n");
            let mesh = parse(text.as_bytes()).unwrap_or_else(|e| panic!("{sep:?}: {e}"));
            assert_eq!(mesh.triangles, vec![[0, 1, 2]], "{sep:?}");
        }
        // The fuzzer's input itself: an answer, not a panic.
        let _ = parse(include_bytes!("../../fuzz/regressions/obj/texcoord-after-vertical-tab"));
        // A word that only starts with the keyword is not it (tobj skips the unknown line), and
        // a line that is not UTF-8 is tobj's to refuse.
        assert!(parse(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvtx 1\nf 1 2 3\n").is_ok());
        assert!(parse(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt \xff\nf 1 2 3\n").is_err());
    }

    #[test]
    fn quads_are_triangulated() {
        let text = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        let m = parse(text).unwrap();
        assert_eq!(m.triangles.len(), 2);
        assert!(m.normals.iter().all(|n| n.distance(Vec3::Z) < 1e-6));
    }

    #[test]
    fn faces_naming_a_vertex_twice_and_repeated_faces_are_left_out() {
        let mut text = String::from("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n");
        for _ in 0..1000 {
            text += "f 1 2 3\nf 3 1 2\nf 3 2 1\nf 1 1 1\nf 2 2 4\n";
        }
        let (mesh, dropped) = parse_counted(text.as_bytes()).unwrap();
        assert_eq!(mesh.triangles, vec![[0, 1, 2], [1, 3, 2], [2, 1, 0]]);
        assert_eq!(dropped, 4999);
        assert_eq!(parse(text.as_bytes()).unwrap().triangles.len(), 3);
    }

    #[test]
    fn bad_obj_is_an_error() {
        assert!(matches!(parse(b"v 0 0 0\nv 1 0 0\nf 1 2 7\n"), Err(ObjError::Parse(_)) | Err(ObjError::Mesh(_))));
        assert!(matches!(parse(b"v 0 0 0\n"), Err(ObjError::Mesh(MeshError::Empty))));
        assert!(parse(b"v 0 zero 0\nf 1 1 1\n").is_err());
    }
}
