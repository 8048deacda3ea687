//! What the chimney-fixture diagnostic bins share: where the fixture and the default config
//! are, and their trailing `[CONFIG] [MAP]` arguments.

use std::path::{Path, PathBuf};

/// The repository root (this crate is `crates/tools`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The chimney fixture beside the repository (`../shared/fixtures/chimney`).
pub fn chimney_fixture() -> PathBuf {
    repo_root().join("../shared/fixtures/chimney")
}

/// The map file `eval_fixture` builds and the other bins reuse.
pub fn default_map_path() -> PathBuf {
    std::env::temp_dir().join("mapdelta-pipeline-chimney.mdm")
}

/// The next two arguments as `(CONFIG, MAP)`, each defaulting to the checkout's
/// `config/mapdelta.toml` and [`default_map_path`].
pub fn config_and_map(args: &mut impl Iterator<Item = String>) -> (PathBuf, PathBuf) {
    let cfg = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("config/mapdelta.toml"));
    let map = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(default_map_path);
    (cfg, map)
}
