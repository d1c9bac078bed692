//! The deploy files (`deploy/`: Dockerfile, compose, Kubernetes, systemd) speak the binary's
//! language: every `--flag` they pass and every `HAIRBAKE_*` variable they set is one that
//! `hairbake serve` or `hairbake worker` takes, so a renamed flag cannot leave a unit that no
//! longer starts. (`.ci/deploy-check` checks their YAML and how they refer to each other.)

use std::collections::BTreeSet;
use std::path::Path;

fn help(command: &str) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake")).args([command, "--help"]).output().unwrap();
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap()
}

/// Every token of `text` that starts with `prefix` and goes on in `[A-Za-z0-9_-]`.
fn tokens(text: &str, prefix: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find(prefix) {
        let tail = &rest[i + prefix.len()..];
        let end = tail.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '-')).unwrap_or(tail.len());
        if end > 0 {
            found.insert(format!("{prefix}{}", &tail[..end]));
        }
        rest = &tail[end..];
    }
    found
}

fn deploy_files() -> Vec<(String, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy");
    let mut files = Vec::new();
    let mut dirs = vec![root.clone()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_none_or(|e| e != "md") {
                let name = path.strip_prefix(&root).unwrap().display().to_string();
                files.push((name, std::fs::read_to_string(&path).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn every_flag_and_variable_in_the_deploy_files_is_one_the_binary_takes() {
    let (serve, worker) = (help("serve"), help("worker"));
    let files = deploy_files();
    assert!(files.len() >= 9, "{:?}", files.iter().map(|f| &f.0).collect::<Vec<_>>());
    let mut checked = 0;
    for (name, text) in &files {
        // Flags only from the lines that run hairbake (compose and k8s list them quoted).
        for line in text.lines().filter(|l| l.contains("hairbake serve") || l.contains("hairbake worker") || l.contains("args:") || l.contains("command:")) {
            for flag in tokens(line, "--") {
                assert!(serve.contains(&format!("{flag} ")) || worker.contains(&format!("{flag} ")), "{name}: {flag} is not a flag of serve or worker");
                checked += 1;
            }
        }
        for var in tokens(text, "HAIRBAKE_") {
            assert!(serve.contains(&var) || worker.contains(&var), "{name}: {var} is read by neither serve nor worker");
            checked += 1;
        }
    }
    assert!(checked >= 20, "only {checked} flags and variables found: the scan is broken");
}

#[test]
fn the_scan_finds_flags_and_variables() {
    assert_eq!(tokens(r#"args: ["serve", "--workers", "0", "--token-file", "/x"]"#, "--"), BTreeSet::from(["--token-file".into(), "--workers".into()]));
    assert_eq!(tokens("HAIRBAKE_LEASE: \"30\"\nHAIRBAKE_STORE=file:///s", "HAIRBAKE_"), BTreeSet::from(["HAIRBAKE_LEASE".into(), "HAIRBAKE_STORE".into()]));
}
