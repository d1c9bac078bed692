//! The bake out as USD: a `.usda` text layer that gives the groom's prim two vertex primvars,
//! `primvars:hairbake:occlusionNormal` (`normal3f[]`, N_O) and `primvars:hairbake:occlusionHeight`
//! (`float[]`, h_O), with the calibration and the scene hash as the prim's `customData`
//! (`hairbake:sceneHash`, `hairbake:calibration:rho`, ... as USD's key paths), so that a DCC or
//! another renderer can shade with the bake.
//!
//! - A groom read from USD is **overridden** where it lives (`over` prims down its path), one
//!   value per vertex of the prim (`super::vertex_map`: the end vertices a nonperiodic
//!   Catmull-Rom curve or B-spline drops take their neighbour's). Put the layer over the groom's
//!   (as a stronger sublayer) and the prim has them.
//! - Any other groom is **defined** as `/Hair`, a pinned Catmull-Rom `BasisCurves` of the
//!   strands as hairbake draws them, with its points, counts and widths, and the primvars.
//!
//! Floats are written in Rust's shortest form that reads back to the same f32, so the values
//! round-trip bit for bit. A pure function of its inputs: the caller writes the text.

use crate::bake::file::Bake;
use crate::strands::Hair;
use std::fmt::Write;

/// Where the primvars go.
pub enum Target<'a> {
    /// Over the USD groom at `prim`; `vertex_map[v]` is the strand point of the prim's vertex v.
    Override { prim: &'a str, vertex_map: &'a [u32] },
    /// A `/Hair` prim of these strands.
    Define { hair: &'a Hair },
}

/// The layer's text. `what` names the scene in the layer's doc string.
pub fn bake_layer(bake: &Bake, target: &Target, what: &str) -> String {
    let mut t = String::new();
    let hash: String = bake.info.scene_hash.iter().map(|b| format!("{b:02x}")).collect();
    let _ = write!(t, "#usda 1.0\n(\n    doc = {}\n)\n\n", quoted(&format!("hairbake {} bake of {what}: N_O and h_O per control point", env!("CARGO_PKG_VERSION"))));
    let (names, vertex_map): (Vec<&str>, Option<&[u32]>) = match target {
        Target::Override { prim, vertex_map } => (prim.split('/').filter(|s| !s.is_empty()).collect(), Some(vertex_map)),
        Target::Define { .. } => (vec!["Hair"], None),
    };
    let n_o = &bake.attributes.n_o;
    let h_o = &bake.attributes.h_o;
    let at = |v: usize| -> usize { vertex_map.map_or(v, |m| m[v] as usize) };
    let count = vertex_map.map_or(n_o.len(), <[u32]>::len);
    let last = names.len().saturating_sub(1);
    for (depth, name) in names.iter().enumerate() {
        let pad = "    ".repeat(depth);
        if depth < last {
            let _ = write!(t, "{pad}over \"{name}\"\n{pad}{{\n");
            continue;
        }
        let head = match target {
            Target::Override { .. } => format!("over \"{name}\""),
            Target::Define { .. } => format!("def BasisCurves \"{name}\""),
        };
        let c = &bake.info.calibration;
        let _ = write!(
            t,
            "{pad}{head} (\n{pad}    customData = {{\n{pad}        dictionary hairbake = {{\n{pad}            string sceneHash = \"{hash}\"\n{pad}            dictionary calibration = {{\n"
        );
        let fields: [(&str, String); 9] = [
            ("string source", quoted(&format!("{:?}", bake.info.source).to_lowercase())),
            ("float rho", number(bake.info.rho)),
            ("float innerRadius", number(bake.info.inner_radius)),
            ("float opacity", number(bake.info.opacity)),
            ("int rays", bake.info.rays.to_string()),
            ("float skinVisibility", number(c.skin_visibility)),
            ("int densityCps", c.density_cps.to_string()),
            ("float tracedMoment", number(c.traced_moment)),
            ("float modelMoment", number(c.model_moment)),
        ];
        for (key, value) in fields {
            let _ = writeln!(t, "{pad}                {key} = {value}");
        }
        let _ = write!(t, "{pad}            }}\n{pad}        }}\n{pad}    }}\n{pad})\n{pad}{{\n");
        let inner = format!("{pad}    ");
        if let Target::Define { hair } = target {
            let _ = writeln!(t, "{inner}uniform token type = \"cubic\"\n{inner}uniform token basis = \"catmullRom\"\n{inner}uniform token wrap = \"pinned\"");
            let counts: Vec<String> = (0..hair.n_strands()).map(|s| hair.range(s).len().to_string()).collect();
            let _ = writeln!(t, "{inner}int[] curveVertexCounts = [{}]", counts.join(", "));
            let points: Vec<String> = hair.points.iter().map(|p| format!("({}, {}, {})", number(p.x), number(p.y), number(p.z))).collect();
            let _ = writeln!(t, "{inner}point3f[] points = [{}]", points.join(", "));
            let widths: Vec<String> = hair.widths.iter().map(|&w| number(w)).collect();
            let _ = write!(t, "{inner}float[] widths = [{}] (\n{inner}    interpolation = \"vertex\"\n{inner})\n", widths.join(", "));
        }
        let normals: Vec<String> = (0..count).map(|v| n_o[at(v)]).map(|n| format!("({}, {}, {})", number(n.x), number(n.y), number(n.z))).collect();
        let _ = write!(t, "{inner}normal3f[] primvars:hairbake:occlusionNormal = [{}] (\n{inner}    interpolation = \"vertex\"\n{inner})\n", normals.join(", "));
        let heights: Vec<String> = (0..count).map(|v| number(h_o[at(v)])).collect();
        let _ = write!(t, "{inner}float[] primvars:hairbake:occlusionHeight = [{}] (\n{inner}    interpolation = \"vertex\"\n{inner})\n", heights.join(", "));
    }
    for depth in (0..names.len()).rev() {
        let _ = writeln!(t, "{}}}", "    ".repeat(depth));
    }
    t
}

/// An f32 as USD text: the shortest form that reads back to the same value (`1` for 1.0).
fn number(v: f32) -> String {
    if v.is_finite() { format!("{v}") } else { "0".into() }
}

/// A USD string literal.
fn quoted(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}
