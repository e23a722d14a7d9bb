//! The rooms of `harness/src` and `policy/src` import only downwards (docs/architecture.md,
//! "Rooms"): every `crate::ROOM` a file names is its own room or one of a lower layer, so no
//! import circle spans two rooms, the foundations import no feature, and nothing imports
//! `cli`. Read from the sources, so a new `use` that breaks the rule fails here, by file and
//! line.

use std::path::{Path, PathBuf};

/// Each room of `harness/src` and its layer: a room may name rooms of lower layers only.
const LAYERS: &[(&str, u32)] = &[
    // Foundations: what a run is, what it leaves.
    ("protocol", 0),
    ("results", 0),
    // The parts a run is made of.
    ("recording", 1),
    ("workers", 1),
    ("policies", 1),
    ("robocasa", 1),
    ("dataset", 2),
    ("openpi_ws", 2),
    // One evaluation.
    ("run", 3),
    // Features on top of evaluations.
    ("bench", 4),
    ("nightly", 4),
    ("train", 4),
    // Parses flags and dispatches; nothing names it.
    ("cli", 5),
];

/// The same for `policy/src`. Items of the crate root (`crate::Policy`, `crate::PolicyObservation`:
/// the trait and its data types, which import nothing) may be named from any room.
const POLICY_LAYERS: &[(&str, u32)] = &[
    ("config", 0),
    ("nn", 0),
    ("preprocess", 0),
    ("geopredict", 1),
    ("model", 2),
    ("io", 2),
    ("policy", 3),
    ("zero", 3),
    ("train", 3),
    // The golden check runs the model, the checkpoints and the trainer's gradients.
    ("golden", 4),
];

fn find(layers: &[(&str, u32)], room: &str) -> Option<u32> {
    layers.iter().find(|(r, _)| *r == room).map(|(_, l)| *l)
}

fn layer(room: &str) -> Option<u32> {
    find(LAYERS, room)
}

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn policy_src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../policy/src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The room a file belongs to: its first path component under `root` (`run/spec.rs` → run).
fn room_of(root: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(root).unwrap();
    let first = rel.components().next().unwrap().as_os_str().to_string_lossy().into_owned();
    first.trim_end_matches(".rs").to_string()
}

/// The rooms a line of code names as `crate::ROOM` (comments aside).
fn named_rooms(line: &str) -> Vec<String> {
    let code = line.split("//").next().unwrap_or("");
    code.match_indices("crate::")
        .filter(|(i, _)| !code[..*i].ends_with(|c: char| c.is_alphanumeric() || c == '_'))
        .map(|(i, m)| code[i + m.len()..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect())
        .collect()
}

/// Every `crate::ROOM` reference under `root` that breaks `layers`: "file:line: room → named
/// room". A name that starts upper-case (or a `crate::{..}` group) is an item of the crate
/// root, allowed when `root_items` says so.
fn violations(root: &Path, layers: &[(&str, u32)], root_items: bool) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(root, &mut files);
    files.sort();
    let mut bad = Vec::new();
    for file in &files {
        let room = room_of(root, file);
        if room == "lib" || room == "main" {
            continue;
        }
        let Some(from) = find(layers, &room) else {
            bad.push(format!("{}: room `{room}` has no layer in tests/rooms.rs", file.display()));
            continue;
        };
        for (n, line) in std::fs::read_to_string(file).unwrap().lines().enumerate() {
            for target in named_rooms(line) {
                if target == room || (root_items && (target.is_empty() || target.starts_with(char::is_uppercase))) {
                    continue;
                }
                let ok = matches!(find(layers, &target), Some(to) if to < from);
                if !ok {
                    bad.push(format!("{}:{}: {room} → {target}", file.display(), n + 1));
                }
            }
        }
    }
    bad
}

#[test]
fn harness_rooms_import_only_lower_layers() {
    let bad = violations(&src(), LAYERS, false);
    assert!(bad.is_empty(), "imports that point up or sideways:\n{}", bad.join("\n"));
}

#[test]
fn policy_rooms_import_only_lower_layers() {
    let bad = violations(&policy_src(), POLICY_LAYERS, true);
    assert!(bad.is_empty(), "imports that point up or sideways:\n{}", bad.join("\n"));
}

#[test]
fn every_top_level_module_is_a_room_with_a_layer() {
    for (root, layers) in [(src(), LAYERS), (policy_src(), POLICY_LAYERS)] {
        let lib = std::fs::read_to_string(root.join("lib.rs")).unwrap();
        let mods: Vec<&str> = lib
            .lines()
            .filter_map(|l| l.strip_prefix("pub mod ").or_else(|| l.strip_prefix("mod ")))
            .map(|m| m.trim_end_matches(';'))
            .collect();
        assert!(mods.len() >= 10, "{}: {mods:?}", root.display());
        for m in mods {
            assert!(find(layers, m).is_some(), "{}/lib.rs declares `{m}`, which tests/rooms.rs gives no layer", root.display());
        }
    }
}

#[test]
fn the_checker_sees_a_reference_that_points_up() {
    assert_eq!(named_rooms("use crate::run::spec::RunSpec; // crate::cli"), ["run"]);
    assert_eq!(named_rooms("let x = crate::results::stamp::unix_now() + crate::protocol::X;"), ["results", "protocol"]);
    assert!(named_rooms("use geopredict_policy::Pi0Policy;").is_empty());
    assert!(named_rooms("notcrate::run").is_empty());
    // A foundation naming a feature breaks the rule; a feature naming a foundation does not.
    let up = |from: &str, to: &str| !matches!((layer(from), layer(to)), (Some(f), Some(t)) if t < f);
    assert!(up("results", "run") && up("protocol", "cli") && up("nightly", "train") && up("run", "cli"));
    assert!(!up("run", "protocol") && !up("train", "policies"));
}
