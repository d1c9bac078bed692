//! The README's generated blocks. `hairbake bench docs` runs the accuracy ladders (the built-in
//! sky, a real probe) and the split of the error, writes their reports into `docs/`, and replaces
//! each block of the README between `<!-- NAME:begin -->` and `<!-- NAME:end -->` (`splice`)
//! with what it measured (`ladder_tables`, `split::table`), so that no figure there is copied by
//! hand. The prose around the blocks says what they show, and is read again after a run.

use super::accuracy::{Ladder, Row, pixel_counts, rows};
use std::fmt::Write;

/// The markers of block `name`: `<!-- NAME:begin -->` and `<!-- NAME:end -->`.
pub fn markers(name: &str) -> (String, String) {
    (format!("<!-- {name}:begin -->"), format!("<!-- {name}:end -->"))
}

/// A Markdown file without one well-formed block of that name.
#[derive(Clone, Debug, thiserror::Error, PartialEq, Eq)]
#[error("the file has no <!-- {name}:begin --> ... <!-- {name}:end --> block to replace (each once, in that order)")]
pub struct NoBlock {
    pub name: String,
}

/// `text` with the block `name` (between its markers, each present once, begin first) replaced
/// by `block`; the markers stay.
pub fn splice(text: &str, name: &str, block: &str) -> Result<String, NoBlock> {
    let (begin, end) = markers(name);
    match (text.find(&begin), text.find(&end)) {
        (Some(b), Some(e)) if b < e && text.matches(&begin).count() == 1 && text.matches(&end).count() == 1 => Ok(format!("{}{begin}\n{block}{}", &text[..b], &text[e..])),
        _ => Err(NoBlock { name: name.into() }),
    }
}

/// The ladder's tables as the README shows them, one per reference (the still, then the
/// animated frame if any), each under its title: time (from the built scene to the image), time
/// per further frame, speed-up against the reference, relative RMSE and mean over hair pixels,
/// relative mean over skin pixels; `*` marks the Pareto front of time and RMSE. The full tables
/// (PSNR, worst 1 %) are `accuracy::table`'s.
pub fn ladder_tables(ladder: &Ladder) -> String {
    let mut md = String::new();
    for (against, (_, ref_seconds)) in ladder.references.iter().enumerate() {
        let title = if against == 0 { "Still frame" } else { "Animated frame (twist 1 rad, frame 23)" };
        let _ = write!(md, "{title}:\n\n| rung | parameters | time | frame | vs reference | rel. RMSE | rel. mean | skin: rel. mean |\n|---|---|---|---|---|---|---|---|\n");
        for Row { rung: r, front, speed_up, skin_mean } in rows(ladder, against) {
            let bold = if r.name == "default-path" { "**" } else { "" };
            let _ = writeln!(
                md,
                "| {bold}{}{bold}{} | {} | {:.2} s | {:.2} s | {speed_up:.0}x | {:.1} % | {:+.1} % | {:+.1} % |",
                r.method,
                if front { " *" } else { "" },
                r.parameters,
                r.seconds,
                r.frame_seconds,
                100.0 * r.error.rmse,
                100.0 * r.error.mean,
                100.0 * skin_mean
            );
        }
        let (pixels, skin) = pixel_counts(ladder, against);
        let _ = writeln!(
            md,
            "\nThe reference: {ref_seconds:.1} s; {pixels} hair and {skin} skin pixels; its own noise {:.1} % relative RMSE. The default path's rungs and the rotated frames take the median of {} runs, the others one.\n",
            100.0 * ladder.reference_noise,
            super::accuracy::DEFAULT_PATH_RUNS
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splice_replaces_the_named_block_only() {
        let (b, e) = markers("split");
        assert_eq!(b, "<!-- split:begin -->");
        let text = format!("a\n{b}\nold\n{e}\nb\n<!-- other:begin -->\nkept\n<!-- other:end -->\n");
        let once = splice(&text, "split", "new\n").unwrap();
        assert_eq!(once, format!("a\n{b}\nnew\n{e}\nb\n<!-- other:begin -->\nkept\n<!-- other:end -->\n"));
        assert_eq!(splice(&splice(&text, "split", "x\n").unwrap(), "split", "new\n").unwrap(), once);
        assert_eq!(splice(&once, "other", "y\n").unwrap(), format!("a\n{b}\nnew\n{e}\nb\n<!-- other:begin -->\ny\n<!-- other:end -->\n"));
        let no = NoBlock { name: "split".into() };
        assert_eq!(splice("no block", "split", ""), Err(no.clone()));
        assert_eq!(splice(&format!("{e}{b}"), "split", ""), Err(no.clone()));
        assert_eq!(splice(&format!("{b}{e}{b}{e}"), "split", ""), Err(no.clone()));
        assert_eq!(no.to_string(), "the file has no <!-- split:begin --> ... <!-- split:end --> block to replace (each once, in that order)");
    }
}
