//! `docs/ARCHITECTURE.md`'s crate table is true: one row per folder under `crates/`, with the
//! package name of that folder's `Cargo.toml`, and a "depends on" column that lists exactly the
//! workspace crates of its `[dependencies]` (normal dependencies; dev-dependencies are not part
//! of a crate's API boundary).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A row of the table: crate (package name), path, and the workspace crates it depends on.
#[derive(Debug)]
struct Row {
    package: String,
    path: String,
    depends_on: BTreeSet<String>,
}

/// Strips the Markdown code ticks around a cell's words.
fn plain(cell: &str) -> String {
    cell.trim().trim_matches('`').to_string()
}

fn table_rows(doc: &str) -> Vec<Row> {
    let header = "| crate | path | responsibility | depends on |";
    let start = doc
        .lines()
        .position(|l| l.trim() == header)
        .unwrap_or_else(|| panic!("docs/ARCHITECTURE.md has no table headed `{header}`"));
    doc.lines()
        .skip(start + 2)
        .take_while(|l| l.trim_start().starts_with('|'))
        .map(|line| {
            let cells: Vec<&str> = line.trim().trim_matches('|').split('|').collect();
            assert_eq!(cells.len(), 4, "row with {} cells: {line}", cells.len());
            let depends_on = cells[3]
                .split(',')
                .map(plain)
                .filter(|c| !c.is_empty() && c != "—" && c != "-")
                .collect();
            Row {
                package: plain(cells[0]),
                path: plain(cells[1]).trim_end_matches('/').to_string(),
                depends_on,
            }
        })
        .collect()
}

/// The package name and the workspace crates among the `[dependencies]` of a manifest.
fn manifest(path: &Path) -> (String, BTreeSet<String>) {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let value: toml::Table = text
        .parse()
        .unwrap_or_else(|e| panic!("{} is not TOML: {e}", path.display()));
    let name = value
        .get("package")
        .and_then(|p| p.get("name"))
        .and_then(|n| n.as_str())
        .unwrap_or_else(|| panic!("{}: no package.name", path.display()))
        .to_string();
    let deps = value
        .get("dependencies")
        .and_then(|d| d.as_table())
        .map(|t| {
            t.keys()
                .filter(|k| k.starts_with("mapdelta"))
                .cloned()
                .collect()
        })
        .unwrap_or_default();
    (name, deps)
}

#[test]
fn the_crate_table_matches_the_manifests() {
    let root = root();
    let doc_path = root.join("docs/ARCHITECTURE.md");
    let doc = std::fs::read_to_string(&doc_path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", doc_path.display()));
    let rows = table_rows(&doc);

    let mut on_disk = BTreeSet::new();
    for entry in std::fs::read_dir(root.join("crates")).expect("crates/") {
        let entry = entry.expect("crates/ entry");
        if entry.path().join("Cargo.toml").is_file() {
            on_disk.insert(format!("crates/{}", entry.file_name().to_string_lossy()));
        }
    }
    let in_table: BTreeSet<String> = rows.iter().map(|r| r.path.clone()).collect();
    assert_eq!(
        in_table, on_disk,
        "the crate table's paths differ from the folders under crates/"
    );

    let mut wrong = Vec::new();
    for row in &rows {
        let (name, deps) = manifest(&root.join(&row.path).join("Cargo.toml"));
        if name != row.package {
            wrong.push(format!(
                "{}: the table says `{}`, Cargo.toml says `{name}`",
                row.path, row.package
            ));
        }
        if deps != row.depends_on {
            wrong.push(format!(
                "{}: the table says it depends on {:?}, Cargo.toml's [dependencies] name {:?}",
                row.package, row.depends_on, deps
            ));
        }
    }
    assert!(
        wrong.is_empty(),
        "docs/ARCHITECTURE.md is stale:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn a_row_is_read_cell_by_cell() {
    let doc = "x\n| crate | path | responsibility | depends on |\n| --- | --- | --- | --- |\n\
               | `mapdelta-a` | `crates/a/` | does a | `mapdelta-b`, `mapdelta-c` |\n\
               | `mapdelta-b` | `crates/b/` | does b | — |\n\nafter\n";
    let rows = table_rows(doc);
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0].package, "mapdelta-a");
    assert_eq!(rows[0].path, "crates/a");
    assert_eq!(
        rows[0].depends_on,
        ["mapdelta-b", "mapdelta-c"]
            .into_iter()
            .map(String::from)
            .collect()
    );
    assert!(rows[1].depends_on.is_empty());
}
