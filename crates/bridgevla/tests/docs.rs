//! The user-facing documents: every relative link in README.md and docs/*.md points at a
//! file of this repository (none outside it: a clone has nothing else), and the README
//! stays a page a user reads, not a log.

use std::path::{Path, PathBuf};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("the repository root exists")
}

fn documents(root: &Path) -> Vec<PathBuf> {
    let mut docs = vec![root.join("README.md")];
    let dir = root.join("docs");
    let mut more: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.expect("a readable docs/ entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    more.sort();
    docs.extend(more);
    docs
}

/// The targets of the Markdown links `[text](target)` and `![alt](target)` in `text`,
/// outside code spans and code blocks.
fn link_targets(text: &str) -> Vec<String> {
    let mut targets = Vec::new();
    let mut in_block = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            in_block = !in_block;
            continue;
        }
        if in_block || line.starts_with("    ") {
            continue;
        }
        let mut in_code = false;
        let chars: Vec<char> = line.chars().collect();
        let mut i = 0;
        while i < chars.len() {
            match chars[i] {
                '`' => in_code = !in_code,
                ']' if !in_code && chars.get(i + 1) == Some(&'(') => {
                    let rest: String = chars[i + 2..].iter().collect();
                    if let Some(end) = rest.find(')') {
                        targets.push(rest[..end].trim().to_string());
                        i += end + 2;
                    }
                }
                _ => {}
            }
            i += 1;
        }
    }
    targets
}

/// What is wrong with one link of `doc`, if anything.
fn broken(root: &Path, doc: &Path, target: &str) -> Option<String> {
    if target.starts_with("http://") || target.starts_with("https://") || target.starts_with('#') {
        return None;
    }
    let path = target.split('#').next().unwrap_or(target);
    let resolved = doc.parent().expect("a document has a folder").join(path);
    match resolved.canonicalize() {
        Ok(p) if p.starts_with(root) => None,
        Ok(p) => Some(format!(
            "{}: {target} leaves the repository ({})",
            doc.display(),
            p.display()
        )),
        Err(_) => Some(format!("{}: {target} does not exist", doc.display())),
    }
}

#[test]
fn every_relative_link_points_into_the_repository() {
    let root = repo_root();
    let mut problems = Vec::new();
    let mut links = 0;
    for doc in documents(&root) {
        let text =
            std::fs::read_to_string(&doc).unwrap_or_else(|e| panic!("{}: {e}", doc.display()));
        for target in link_targets(&text) {
            links += 1;
            problems.extend(broken(&root, &doc, &target));
        }
    }
    assert!(links > 0, "no links found: the link parser is broken");
    assert!(
        problems.is_empty(),
        "broken links:\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_readme_is_a_page_not_a_log() {
    let text = std::fs::read_to_string(repo_root().join("README.md")).expect("README.md");
    let lines = text.lines().count();
    assert!(
        lines <= 300,
        "README.md has {lines} lines; results go to docs/results.md"
    );
    assert!(
        !text.contains("../shared"),
        "README.md names ../shared, which a clone lacks"
    );
}

#[test]
fn the_link_parser_finds_links_and_skips_code() {
    let text = "see [a](docs/a.md) and ![pic](img.png#x), `[no](code.md)`\n\
                ```\n[no](block.md)\n```\n    [no](indented.md)\n";
    assert_eq!(link_targets(text), vec!["docs/a.md", "img.png#x"]);
    let root = repo_root();
    let readme = root.join("README.md");
    assert!(broken(&root, &readme, "Cargo.toml").is_none());
    assert!(broken(&root, &readme, "no/such/file.md").is_some());
    assert!(
        broken(&root, &readme, "../").is_some(),
        "the repository's parent is outside"
    );
}
