//! The module graph follows the flow: no library module imports one above it in the flow
//! (nor one beside it, so there are no cycles), and no onboard module imports a tool. Read
//! from the source: every `crate::<module>` path outside comments and test modules.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Every library module, lowest first: a module may import only modules of a lower rank.
/// The order of `src/lib.rs`'s module map.
const LAYERS: &[(&str, u32)] = &[
    ("telemetry", 0),
    ("shutdown", 1),
    ("stats", 1),
    ("tlog", 1),
    ("outfile", 1),
    ("features", 2),
    ("ingest", 2),
    ("ring", 2),
    ("link", 3),
    ("model", 3),
    ("config", 4),
    ("scorer", 4),
    ("alert", 5),
    ("daemon", 6),
    ("replay", 6),
    // Tools: the simulator and its figures are leaves over the vocabulary.
    ("plot", 2),
    ("sim", 2),
    ("bench", 7),
    ("companion", 7),
    ("demo", 7),
    // The soak and training fly the companion's stream; neither imports the other.
    ("soak", 8),
    ("train", 8),
];

/// The tools: built only with the `sim` / `train` features, never imported by the onboard core.
const TOOLS: &[&str] = &["sim", "plot", "bench", "companion", "demo", "soak", "train"];

fn rank(m: &str) -> Option<u32> {
    LAYERS.iter().find(|(n, _)| *n == m).map(|&(_, r)| r)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The non-test, non-comment code of a file: up to its first `#[cfg(test)]` (or
/// `#[cfg(all(test, ...))]`) item, without `//` comments.
fn code(text: &str) -> String {
    let mut out = String::new();
    for line in text.lines() {
        let l = line.trim_start();
        if l.starts_with("#[cfg(test)]") || l.starts_with("#[cfg(all(test") {
            break;
        }
        let l = l.split("//").next().unwrap_or("");
        out.push_str(l);
        out.push('\n');
    }
    out
}

/// The `crate::<module>` paths a piece of code names.
fn imports(code: &str) -> Vec<String> {
    let mut v = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find("crate::") {
        let after = &rest[i + "crate::".len()..];
        let name: String = after
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        if !name.is_empty() {
            v.push(name);
        }
        rest = after;
    }
    v
}

#[test]
fn no_module_imports_one_above_it_in_the_flow_and_the_core_never_imports_a_tool() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    // Every module the library declares has a place in the table.
    let lib = std::fs::read_to_string(src.join("lib.rs")).unwrap();
    for line in lib.lines() {
        if let Some(m) = line.trim().strip_prefix("pub mod ") {
            let m = m.trim_end_matches(';');
            assert!(
                rank(m).is_some(),
                "module `{m}` of lib.rs has no layer in tests/layers.rs"
            );
        }
    }
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut edges: BTreeMap<(String, String), PathBuf> = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = top.trim_end_matches(".rs").to_string();
        // The binary (main.rs and its cli/) sits above everything.
        if module == "lib" || module == "main" || module == "cli" {
            continue;
        }
        let text = std::fs::read_to_string(f).unwrap();
        for dep in imports(&code(&text)) {
            if dep != module {
                edges
                    .entry((module.clone(), dep))
                    .or_insert_with(|| rel.to_path_buf());
            }
        }
    }
    assert!(edges.len() > 30, "too few imports found: {edges:?}");
    let mut wrong = Vec::new();
    for ((from, to), file) in &edges {
        let (Some(rf), Some(rt)) = (rank(from), rank(to)) else {
            wrong.push(format!(
                "{}: `{from}` -> `{to}`: a module without a layer",
                file.display()
            ));
            continue;
        };
        if rt >= rf {
            wrong.push(format!(
                "{}: `{from}` (layer {rf}) imports `{to}` (layer {rt}), not below it",
                file.display()
            ));
        }
        if !TOOLS.contains(&from.as_str()) && TOOLS.contains(&to.as_str()) {
            wrong.push(format!(
                "{}: onboard `{from}` imports the tool `{to}`",
                file.display()
            ));
        }
    }
    assert!(
        wrong.is_empty(),
        "the module graph does not follow the flow:\n{}",
        wrong.join("\n")
    );
}

/// The checker itself sees an upward import, and skips comments and test modules.
#[test]
fn the_checker_finds_imports_in_code_only() {
    let text = "use crate::scorer::ScorerCore; // crate::daemon\n/// [`crate::train`]\nfn f() { crate::model::load(None); }\n#[cfg(test)]\nmod tests { use crate::sim; }\n";
    assert_eq!(imports(&code(text)), ["scorer", "model"]);
}
