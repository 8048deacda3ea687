//! Where tests and benches find the development data that lives beside the repository, in
//! `../shared/` (the real COLMAP fixtures, their recorded flights and ground truth), and what
//! they do when it is not there.
//!
//! A fresh clone without `../shared` must still pass `cargo test --workspace`: a test that
//! needs the data calls [`shared`] (or [`require_shared!`]) and, when the data is missing,
//! says so on stderr (`SKIPPED: ... needs ../shared/...`) and returns. CI always has the data:
//! `.ci/run` sets [`REQUIRE_ENV`], which turns a missing path into a test failure naming it,
//! so a broken data path can never pass as a skip.
//!
//! Only tests, benches and development tools use this crate; nothing in the daemon does.

use std::path::PathBuf;

/// Set (to anything but `0`) to make a missing `../shared` path a failure instead of a skip.
pub const REQUIRE_ENV: &str = "MAPDELTA_REQUIRE_SHARED";

/// The repository's root directory (the workspace): two levels above the running test's
/// crate (`CARGO_MANIFEST_DIR`, which `cargo test` and `cargo bench` set for the process),
/// else above this crate as it was compiled.
pub fn repo_root() -> PathBuf {
    let crate_dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    crate_dir.join("../..")
}

/// The `../shared` directory beside the repository (whether or not it exists).
pub fn shared_root() -> PathBuf {
    repo_root().join("../shared")
}

/// Whether [`REQUIRE_ENV`] asks for missing data to fail.
pub fn required() -> bool {
    std::env::var_os(REQUIRE_ENV).is_some_and(|v| v != "0")
}

/// `../shared/<rel>` when it exists. When it does not: panics naming the path if
/// [`required`], else prints the skip to stderr and returns `None`.
pub fn shared(rel: &str) -> Option<PathBuf> {
    let path = shared_root().join(rel);
    if path.exists() {
        return Some(path);
    }
    let what = format!(
        "needs ../shared/{rel} beside the repository ({} not found)",
        path.display()
    );
    if required() {
        panic!("{what}; {REQUIRE_ENV} is set, so missing data fails");
    }
    eprintln!("SKIPPED: {what}; set {REQUIRE_ENV}=1 to make this a failure");
    None
}

/// Whether the Python test peers (`pymavlink`, `pymap3d`, `numpy`; installed by `.ci/run`
/// from `scripts/ci/requirements.txt`) can run. When they cannot: panics saying why if
/// [`required`], else prints the skip to stderr and returns `false`.
pub fn python_peers() -> bool {
    let out = std::process::Command::new("python3")
        .args(["-c", "import pymavlink, pymap3d, numpy"])
        .output();
    let why = match out {
        Ok(o) if o.status.success() => return true,
        Ok(o) => format!(
            "needs the Python test peers: `import pymavlink, pymap3d, numpy` failed ({}); \
             install them with `pip install -r scripts/ci/requirements.txt`",
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => format!("needs python3 for the Python test peers: {e}"),
    };
    if required() {
        panic!("{why}; {REQUIRE_ENV} is set, so a missing peer fails");
    }
    eprintln!("SKIPPED: {why}");
    false
}

/// `let dir = require_shared!("fixtures/chimney");`: the path, or return from the calling
/// test (after [`shared`] has said why, or panicked when the data is required).
#[macro_export]
macro_rules! require_shared {
    ($rel:expr) => {
        match $crate::shared($rel) {
            Some(path) => path,
            None => return,
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn present_paths_are_returned_and_missing_ones_are_named() {
        // The workspace manifest and this crate's are under the repository root.
        assert!(repo_root().join("Cargo.toml").is_file());
        assert!(repo_root().join("crates/testdata/Cargo.toml").is_file());
        let missing = "no/such/path/for/mapdelta-testdata";
        if required() {
            let r = std::panic::catch_unwind(|| shared(missing));
            let msg = r.expect_err("required: a missing path fails");
            let text = msg.downcast_ref::<String>().cloned().unwrap_or_default();
            assert!(text.contains(missing), "{text}");
        } else {
            assert_eq!(shared(missing), None);
        }
    }
}
