//! The README's figures against the tests that hold them: the table between
//! `<!-- bounds:begin -->` and `<!-- bounds:end -->` names, for each figure the README quotes, the
//! test and the bound it asserts. Every row's figure must be in the README's text, its bound
//! in the named test's body as written, and the bound the figure or tighter (the last number
//! of each; a figure in percent counts as a fraction).

use std::path::Path;

fn squash(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The last number in `s` (digits, a point, an exponent; thousands commas dropped), as written.
fn last_number(s: &str) -> Option<(f64, bool)> {
    let s = s.replace(',', "");
    let mut best = None;
    let bytes: Vec<char> = s.chars().collect();
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i].is_ascii_digit() {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_digit() || bytes[i] == '.' || ((bytes[i] == 'e' || bytes[i] == '-') && i + 1 < bytes.len() && (bytes[i + 1].is_ascii_digit() || bytes[i + 1] == '-'))) {
                i += 1;
            }
            let text: String = bytes[start..i].iter().collect();
            let text = text.trim_end_matches('.');
            if let Ok(v) = text.parse::<f64>() {
                let rest: String = bytes[i..].iter().collect();
                best = Some((v, rest.trim_start().starts_with('%')));
            }
        } else {
            i += 1;
        }
    }
    best
}

/// The body of test function `name` in `text`: from its `fn` to the next `#[test]`.
fn body<'a>(text: &'a str, name: &str) -> Option<&'a str> {
    let start = text.find(&format!("fn {name}("))?;
    let rest = &text[start..];
    let end = rest[1..].find("#[test]").map_or(rest.len(), |e| e + 1);
    Some(&rest[..end])
}

#[test]
fn every_figure_the_readme_quotes_is_a_bound_its_test_asserts() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let (begin, end) = (readme.find("<!-- bounds:begin -->").expect("the bounds table"), readme.find("<!-- bounds:end -->").unwrap());
    let (table, text) = (&readme[begin..end], squash(&format!("{}{}", &readme[..begin], &readme[end..])));
    let rows: Vec<Vec<String>> = table
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| the README says") && !l.starts_with("|---"))
        .map(|l| l.trim_matches('|').split(" | ").map(|c| c.trim().to_string()).collect())
        .collect();
    assert!(rows.len() >= 10, "only {} rows", rows.len());
    for row in &rows {
        let [figure, test, bound] = &row[..] else { panic!("a row of three cells: {row:?}") };
        assert!(text.contains(&squash(figure)), "the README no longer says {figure:?}");
        let (file, name) = test.split_once(' ').unwrap_or_else(|| panic!("`file name` in {test:?}"));
        let source = std::fs::read_to_string(root.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let body = body(&source, name).unwrap_or_else(|| panic!("no test {name} in {file}"));
        assert!(body.contains(bound.as_str()), "{file} {name} does not assert {bound:?}");
        let (said, percent) = last_number(figure).unwrap_or_else(|| panic!("no number in {figure:?}"));
        let said = if percent { said / 100.0 } else { said };
        let (held, _) = last_number(bound).unwrap_or_else(|| panic!("no number in {bound:?}"));
        assert!(held <= said * (1.0 + 1e-9), "{name} holds {held}, the README says {figure:?} ({said})");
    }
}

#[test]
fn the_number_reader_reads_what_the_table_writes() {
    assert_eq!(last_number("accurate to 4e-5"), Some((4e-5, false)));
    assert_eq!(last_number("costs under 10 %"), Some((10.0, true)));
    assert_eq!(last_number("coarse[2] < 1e-6"), Some((1e-6, false)));
    assert_eq!(last_number("4,096 x 128 rays within 2 %"), Some((2.0, true)));
    assert_eq!(last_number("dc < 0.6 * dl"), Some((0.6, false)));
    assert_eq!(last_number("no figure"), None);
}
