//! The library's layers are one-way, and test support stays out of it. Read from the sources:
//! every `crate::<module>` path in `src/<module>/` or `src/<module>.rs` must name a module of a
//! lower layer (or the module itself). The layers, bottom first:
//!
//! | layer | modules | what they are |
//! | --- | --- | --- |
//! | 0 | spec, error, memory, proto | the manifest's raster and vocabulary spec, boundary errors, the allocator, generated gRPC types |
//! | 1 | tokens, post_tune, scene, raster | κ–a tokens, paper §3.3, the scene file format, observations → raster |
//! | 2 | engine | ONNX Runtime graphs, encode, decode, sample |
//! | 3 | config, metrics, telemetry | the server's settings, Prometheus, logging |
//! | 4 | scheduler | the queue and the executor lanes |
//! | 5 | service, client | the gRPC handlers; what dap-cli needs |
//! | 6 | reload | a service whose model can be swapped |
//!
//! The binaries (`src/bin/`) sit above them all.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const LAYERS: [(&str, u8); 17] = [
    ("spec", 0),
    ("error", 0),
    ("memory", 0),
    ("proto", 0),
    ("tokens", 1),
    ("post_tune", 1),
    ("scene", 1),
    ("raster", 1),
    ("engine", 2),
    ("config", 3),
    ("metrics", 3),
    ("telemetry", 3),
    ("scheduler", 4),
    ("service", 5),
    ("client", 5),
    ("reload", 6),
    // Not a module: `crate::` paths at the crate root (lib.rs) are checked as layer 7.
    ("lib", 7),
];

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("dir entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The code of a file without its comments (line comments, doc comments and block comments), so
/// that a path named in prose is not an import. String literals are kept.
fn code(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let b = text.as_bytes();
    let (mut i, mut in_str) = (0, false);
    while i < b.len() {
        if in_str {
            if b[i] == b'\\' && i + 1 < b.len() {
                out.push_str(&text[i..i + 2]);
                i += 2;
                continue;
            }
            if b[i] == b'"' {
                in_str = false;
            }
        } else if b[i] == b'"' {
            in_str = true;
        } else if text[i..].starts_with("//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
            continue;
        } else if text[i..].starts_with("/*") {
            let end = text[i + 2..].find("*/").map_or(b.len(), |e| i + 2 + e + 2);
            i = end;
            continue;
        }
        let ch = text[i..].chars().next().expect("char");
        out.push(ch);
        i += ch.len_utf8();
    }
    out
}

/// The first segment of every `crate::` path: `crate::engine::X` and `crate::{engine, spec}`.
fn crate_paths(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let ident = |s: &str| s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    for (at, _) in code.match_indices("crate::") {
        // `crate::` inside a longer word (`my_crate::`) is not the crate root.
        if code[..at].chars().next_back().is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &code[at + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            out.extend(group[..end].split(',').map(|s| ident(s.trim())).filter(|s| !s.is_empty()));
        } else {
            out.push(ident(rest));
        }
    }
    out
}

/// The top-level module a file under src/ belongs to (`lib` for lib.rs; None for src/bin/).
fn module_of(path: &Path) -> Option<String> {
    let rel = path.strip_prefix(src()).ok()?;
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    if first == "bin" {
        return None;
    }
    Some(first.trim_end_matches(".rs").to_string())
}

/// Every import that goes up or sideways: "src/file: module imports crate::other".
fn violations() -> Vec<String> {
    let layer: BTreeMap<&str, u8> = LAYERS.into_iter().collect();
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let mut bad = Vec::new();
    for f in &files {
        let Some(m) = module_of(f) else { continue };
        let Some(&own) = layer.get(m.as_str()) else {
            bad.push(format!("{}: module {m} is in no layer (add it to LAYERS in tests/layers.rs)", f.display()));
            continue;
        };
        let text = std::fs::read_to_string(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        for dep in crate_paths(&code(&text)) {
            if dep == m || dep == "self" {
                continue;
            }
            match layer.get(dep.as_str()) {
                Some(&l) if l < own => {}
                Some(&l) => bad.push(format!("{}: {m} (layer {own}) imports crate::{dep} (layer {l})", f.display())),
                None => bad.push(format!("{}: {m} imports crate::{dep}, which is in no layer", f.display())),
            }
        }
    }
    bad
}

#[test]
fn imports_go_down_the_layers_only() {
    let bad = violations();
    assert!(bad.is_empty(), "{} imports break the layering:\n{}", bad.len(), bad.join("\n"));
}

#[test]
fn the_engine_and_the_scene_format_import_nothing_above_them() {
    // The pairs that were once loops, named so that a change of the table cannot hide them.
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let forbidden: [(&str, &[&str]); 2] =
        [("engine", &["config", "metrics", "service", "scheduler"]), ("scene", &["engine", "client"])];
    for f in &files {
        let Some(m) = module_of(f) else { continue };
        let text = std::fs::read_to_string(f).expect("read");
        let deps = crate_paths(&code(&text));
        for (module, banned) in forbidden {
            if m == module {
                for d in &deps {
                    assert!(!banned.contains(&d.as_str()), "{}: {module} imports crate::{d}", f.display());
                }
            }
        }
    }
}

#[test]
fn the_checker_sees_imports_and_skips_prose() {
    let text = "use crate::engine::Model;\n// crate::service in a comment\n/* crate::client */\n\
                fn f() { crate::config::load(); let s = \"// not a comment\"; crate::{spec, tokens::X}; }\n\
                use my_crate::other;";
    assert_eq!(crate_paths(&code(text)), ["engine", "config", "spec", "tokens"]);
}

#[test]
fn test_support_stays_out_of_the_library() {
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    for f in &files {
        let text = code(&std::fs::read_to_string(f).expect("read"));
        // No file pulled in from elsewhere (a test file at the crate root, the fuzz harness).
        assert!(!text.contains("#[path"), "{}: #[path] module", f.display());
        assert!(!text.contains("fuzz"), "{}: fuzz harness code belongs in fuzz/", f.display());
        // Fault injection has one seam: only src/engine/fault.rs knows the feature.
        if !f.ends_with("engine/fault.rs") {
            assert!(
                !text.contains("fault-injection"),
                "{}: a fault-injection cfg outside engine/fault.rs",
                f.display()
            );
        }
    }
    // The library's modules are exactly the layered ones.
    let lib = code(&std::fs::read_to_string(src().join("lib.rs")).expect("lib.rs"));
    let mut declared: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.trim().strip_prefix("pub mod "))
        .map(|l| l.trim_end_matches([';', '{']).trim())
        .collect();
    declared.sort_unstable();
    let mut layered: Vec<&str> = LAYERS.iter().map(|(m, _)| *m).filter(|m| *m != "lib").collect();
    layered.sort_unstable();
    assert_eq!(declared, layered, "src/lib.rs declares modules that tests/layers.rs does not place");
}
