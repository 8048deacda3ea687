//! TOML config files: loading, unknown keys rejected, errors naming file, key and reason.
//!
//! Every config file of the workspace (the pipeline config, the rig, the classifier config,
//! the map-update policy) is read by [`load`]: read the file, parse it into a serde type, then
//! check the values. Any failure is one [`ConfigFileError`] naming the file, the dotted key
//! (`detect.matching.ratio`) and the reason, so a log line is enough to fix the file.
//!
//! Unknown keys are rejected by the types themselves: every struct a config file is parsed
//! into carries `#[serde(deny_unknown_fields)]` (the loaders' tests pin it), so a typo is an
//! error at start, with its key and line, rather than a silently ignored setting.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A config file that cannot be used: unreadable, not TOML of the expected shape (unknown or
/// mistyped key), or a value out of range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigFileError {
    /// The file (or what names the text, e.g. `<default>`).
    pub path: PathBuf,
    /// Dotted key of the offending value, e.g. `pipeline.frame_queue`; empty when the error
    /// concerns the file as a whole (unreadable, TOML syntax before any key).
    pub key: String,
    /// What is wrong (parse errors carry the line and column).
    pub reason: String,
}

impl fmt::Display for ConfigFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.path.display(), self.reason)
        } else {
            write!(f, "{}: {}: {}", self.path.display(), self.key, self.reason)
        }
    }
}

impl std::error::Error for ConfigFileError {}

/// A value found invalid after parsing: its dotted key, relative to what was checked, and
/// why. [`load`] turns it into a [`ConfigFileError`] naming the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidKey {
    /// Dotted key, e.g. `ratio` or `radius.sigma_factor`.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

impl InvalidKey {
    /// A key and its reason.
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }

    /// The same error seen from the enclosing table `prefix` (`ratio` within `detect.matching`
    /// is `detect.matching.ratio`). An empty prefix leaves the key as it is.
    pub fn within(self, prefix: &str) -> Self {
        let key = match (prefix.is_empty(), self.key.is_empty()) {
            (true, _) => self.key,
            (false, true) => prefix.to_string(),
            (false, false) => format!("{prefix}.{}", self.key),
        };
        Self { key, ..self }
    }

    /// The error located in `path`.
    pub fn in_file(self, path: &Path) -> ConfigFileError {
        ConfigFileError {
            path: path.to_path_buf(),
            key: self.key,
            reason: self.reason,
        }
    }
}

/// Reads `path`, parses it as `R` and hands the result to `check`, which validates it (and may
/// convert it, e.g. resolve relative paths or build a checked type). Errors name the file, the
/// dotted key and the reason.
pub fn load<R, T>(
    path: &Path,
    check: impl FnOnce(R) -> Result<T, InvalidKey>,
) -> Result<T, ConfigFileError>
where
    R: DeserializeOwned,
{
    parse(&read(path)?, path, check)
}

/// Largest config file read, bytes.
pub const MAX_CONFIG_BYTES: u64 = 4 << 20;

/// Reads a config file's text (for a loader that needs more than [`load`] gives, e.g. the
/// file's folder); the error names the file.
pub fn read(path: &Path) -> Result<String, ConfigFileError> {
    let bytes =
        mapdelta_files::read_regular(path, MAX_CONFIG_BYTES, "a config file").map_err(|e| {
            ConfigFileError {
                path: path.to_path_buf(),
                key: String::new(),
                reason: e.reason(),
            }
        })?;
    String::from_utf8(bytes).map_err(|e| ConfigFileError {
        path: path.to_path_buf(),
        key: String::new(),
        reason: format!("not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
    })
}

/// [`load`] for text already in memory; `path` names it in errors.
pub fn parse<R, T>(
    text: &str,
    path: &Path,
    check: impl FnOnce(R) -> Result<T, InvalidKey>,
) -> Result<T, ConfigFileError>
where
    R: DeserializeOwned,
{
    let raw: R = toml::from_str(text).map_err(|e| parse_error(text, path, &e))?;
    check(raw).map_err(|e| e.in_file(path))
}

/// Prefix of the environment variables that override config keys:
/// `MAPDELTA_<SECTION>__<KEY>` (more `__` for deeper tables), e.g. `MAPDELTA_MAVLINK__URL`.
pub const ENV_PREFIX: &str = "MAPDELTA_";

/// The config keys that `vars` override: `(dotted key, value, variable name)` for every
/// variable named `MAPDELTA_A__B[__C...]` (lower-cased to `a.b.c`); other variables (without
/// a `__`) are not overrides.
pub fn env_overrides(
    vars: impl IntoIterator<Item = (String, String)>,
) -> Vec<(Vec<String>, String, String)> {
    let mut out: Vec<_> = vars
        .into_iter()
        .filter_map(|(name, value)| {
            let rest = name.strip_prefix(ENV_PREFIX)?;
            let parts: Vec<String> = rest.split("__").map(str::to_ascii_lowercase).collect();
            (parts.len() >= 2 && parts.iter().all(|p| !p.is_empty()))
                .then_some((parts, value, name))
        })
        .collect();
    out.sort();
    out
}

/// An override's value as TOML: a number, boolean, array or quoted string if it parses as
/// one, else the text as a string (`udpin:0.0.0.0:14540`).
fn env_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

/// [`parse`] with environment overrides (see [`env_overrides`]) applied over the file's
/// values; an error caused by an override names its variable.
pub fn parse_with_env<R, T>(
    text: &str,
    path: &Path,
    vars: impl IntoIterator<Item = (String, String)>,
    check: impl FnOnce(R) -> Result<T, InvalidKey>,
) -> Result<T, ConfigFileError>
where
    R: DeserializeOwned,
{
    let overrides = env_overrides(vars);
    if overrides.is_empty() {
        return parse(text, path, check);
    }
    let mut table: toml::Table = toml::from_str(text).map_err(|e| parse_error(text, path, &e))?;
    let names: Vec<&str> = overrides.iter().map(|(_, _, n)| n.as_str()).collect();
    for (keys, value, name) in &overrides {
        let mut t = &mut table;
        for k in &keys[..keys.len() - 1] {
            let entry = t
                .entry(k.clone())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let Some(inner) = entry.as_table_mut() else {
                return Err(ConfigFileError {
                    path: path.to_path_buf(),
                    key: keys.join("."),
                    reason: format!("{name}: {k} is not a table"),
                });
            };
            t = inner;
        }
        if let Some(last) = keys.last() {
            t.insert(last.clone(), env_value(value));
        }
    }
    let raw: R = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigFileError {
            path: path.to_path_buf(),
            key: String::new(),
            reason: format!(
                "{} (with the environment overrides {})",
                e.message().trim_end(),
                names.join(", ")
            ),
        })?;
    check(raw).map_err(|e| {
        let mut err = e.in_file(path);
        if let Some((_, _, name)) = overrides.iter().find(|(k, _, _)| k.join(".") == err.key) {
            err.reason = format!("{} (from {name})", err.reason);
        }
        err
    })
}

/// Deserializes a table whose missing keys take their values from `preset` instead of the
/// type's [`Default`]: for a config section whose owner wants a named preset (the pipeline's
/// `[sift]` is `SiftOptions::onboard` there, COLMAP's defaults elsewhere).
/// Use it from a `#[serde(deserialize_with = ...)]` function. Nested tables are merged key by
/// key; any other value given in the file replaces the preset's. Unknown keys are still
/// refused (by `T`'s `deny_unknown_fields`), the error located at the table.
pub fn deserialize_over<'de, D, T>(preset: &T, deserializer: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Serialize + DeserializeOwned,
{
    use serde::de::Error as _;
    use serde::Deserialize as _;
    let file = toml::Table::deserialize(deserializer)?;
    let mut merged = match toml::Value::try_from(preset).map_err(D::Error::custom)? {
        toml::Value::Table(t) => t,
        other => {
            return Err(D::Error::custom(format!(
                "preset is a {}, not a table",
                other.type_str()
            )))
        }
    };
    overlay(&mut merged, file);
    toml::Value::Table(merged)
        .try_into()
        .map_err(|e: toml::de::Error| D::Error::custom(e.message().trim_end()))
}

/// Writes `top` over `base`: tables merge key by key, other values replace.
fn overlay(base: &mut toml::Table, top: toml::Table) {
    for (key, value) in top {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => overlay(b, t),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// A parser error as a [`ConfigFileError`]: the key at the error's position and the message
/// with its line and column.
fn parse_error(text: &str, path: &Path, e: &toml::de::Error) -> ConfigFileError {
    let (key, reason) = match e.span() {
        Some(span) => {
            let offset = floor_char_boundary(text, span.start);
            let line = text[..offset].matches('\n').count() + 1;
            let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
            let column = text[line_start..offset].chars().count() + 1;
            (
                key_at(text, offset),
                format!("{} (line {line}, column {column})", e.message().trim_end()),
            )
        }
        None => (String::new(), e.message().trim_end().to_string()),
    };
    ConfigFileError {
        path: path.to_path_buf(),
        key,
        reason,
    }
}

/// The largest char boundary of `text` at or before `offset` (clamped to its length).
fn floor_char_boundary(text: &str, offset: usize) -> usize {
    let mut i = offset.min(text.len());
    while !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

/// Dotted key of the line holding byte `offset`: the last table header above it (or the
/// header itself) joined with the key left of `=` on that line. Inline tables and multi-line
/// values give the key they belong to; quoting is dropped.
fn key_at(text: &str, offset: usize) -> String {
    let mut table = String::new();
    let mut start = 0;
    for line in text.split_inclusive('\n') {
        let end = start + line.len();
        let body = strip_comment(line).trim();
        let header = body
            .strip_prefix("[[")
            .and_then(|b| b.strip_suffix("]]"))
            .or_else(|| body.strip_prefix('[').and_then(|b| b.strip_suffix(']')));
        if let Some(h) = header {
            table = normalise_key(h);
            if offset < end {
                return table;
            }
        } else if offset < end {
            return match body.split_once('=') {
                Some((k, _)) if !k.trim().is_empty() => {
                    let k = normalise_key(k);
                    if table.is_empty() {
                        k
                    } else {
                        format!("{table}.{k}")
                    }
                }
                _ => table,
            };
        }
        start = end;
    }
    table
}

/// The part of a line before a `#` comment (a `#` inside a quoted string is kept).
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    for (i, c) in line.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), _) if c == q => quote = None,
            (None, '#') => return &line[..i],
            _ => {}
        }
    }
    line
}

/// `a . "b" ` -> `a.b`.
fn normalise_key(k: &str) -> String {
    k.split('.')
        .map(|p| p.trim().trim_matches(|c| c == '"' || c == '\''))
        .collect::<Vec<_>>()
        .join(".")
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, serde::Serialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        ratio: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        name: String,
        inner: Inner,
    }

    fn check(o: Outer) -> Result<Outer, InvalidKey> {
        if o.inner.ratio > 1.0 {
            return Err(InvalidKey::new("ratio", "must be <= 1").within("inner"));
        }
        Ok(o)
    }

    fn parse_outer(text: &str) -> Result<Outer, ConfigFileError> {
        parse(text, Path::new("f.toml"), check)
    }

    #[test]
    fn values_parse_and_check() {
        let o = parse_outer("name = \"a\" # comment\n[inner]\nratio = 0.5\n").expect("valid");
        assert_eq!(o.inner.ratio, 0.5);
        let e = parse_outer("name = \"a\"\n[inner]\nratio = 1.5\n").expect_err("range");
        assert_eq!(e.key, "inner.ratio");
        assert_eq!(e.to_string(), "f.toml: inner.ratio: must be <= 1");
    }

    #[test]
    fn unknown_and_mistyped_keys_name_key_and_line() {
        let e = parse_outer("name = \"a\"\n[inner]\nratio = 0.5\nratoi = 2\n").expect_err("typo");
        assert_eq!(e.key, "inner.ratoi");
        assert!(
            e.reason.contains("ratoi") && e.reason.contains("line 4"),
            "{e}"
        );
        let e = parse_outer("name = \"a\"\n[inner]\nratio = \"x\"\n").expect_err("type");
        assert_eq!(e.key, "inner.ratio");
        assert!(e.reason.contains("line 3"), "{e}");
        let e = parse_outer("name = \"a\"\n[inner]\n").expect_err("missing");
        assert_eq!(e.key, "inner");
        assert!(e.reason.contains("ratio"), "{e}");
        let e = parse_outer("name = \"a\"\n[innr]\nratio = 1\n").expect_err("unknown table");
        assert_eq!(e.key, "innr");
    }

    #[test]
    fn environment_variables_override_keys() {
        let vars = |v: &[(&str, &str)]| -> Vec<(String, String)> {
            v.iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect()
        };
        let o = env_overrides(vars(&[
            ("MAPDELTA_INNER__RATIO", "0.7"),
            ("MAPDELTA_REQUIRE_SHARED", "1"),
            ("PATH", "/bin"),
            ("MAPDELTA___X", "1"),
        ]));
        assert_eq!(o.len(), 1, "{o:?}");
        assert_eq!(o[0].0, ["inner", "ratio"]);
        let text = "name = \"a\"\n[inner]\nratio = 1.0\n";
        let x = Path::new("x.toml");
        let e = parse_with_env(text, x, vars(&[("MAPDELTA_NAME__X", "y")]), check)
            .expect_err("name is not a table");
        assert!(e.to_string().contains("MAPDELTA_NAME__X"), "{e}");
        let parsed = parse_with_env(text, x, vars(&[("MAPDELTA_INNER__RATIO", "0.25")]), check)
            .expect("override");
        assert_eq!(parsed.inner.ratio, 0.25);
        // A string that is no TOML value stays a string; a bad value names the variable.
        let e = parse_with_env(
            text,
            Path::new("x.toml"),
            vars(&[("MAPDELTA_INNER__RATIO", "5")]),
            check,
        )
        .expect_err("out of range");
        assert!(e.reason.contains("MAPDELTA_INNER__RATIO"), "{e}");
        assert_eq!(
            env_value("udpin:0.0.0.0:14540"),
            toml::Value::String("udpin:0.0.0.0:14540".into())
        );
        assert_eq!(env_value("2"), toml::Value::Integer(2));
    }

    #[test]
    fn unreadable_files_name_the_file() {
        let e = load(Path::new("/nonexistent/x.toml"), check).expect_err("missing file");
        assert_eq!(e.path, Path::new("/nonexistent/x.toml"));
        assert!(e.key.is_empty());
        assert!(
            e.to_string()
                .starts_with("/nonexistent/x.toml: cannot open: "),
            "{e}"
        );
    }

    #[derive(Debug, Deserialize, serde::Serialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Opts {
        a: u32,
        b: u32,
        inner: Inner,
    }

    impl Default for Opts {
        fn default() -> Self {
            Self {
                a: 1,
                b: 2,
                inner: Inner { ratio: 0.5 },
            }
        }
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct WithPreset {
        #[serde(deserialize_with = "preset_opts")]
        opts: Opts,
    }

    fn preset_opts<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Opts, D::Error> {
        let preset = Opts {
            a: 10,
            b: 20,
            inner: Inner { ratio: 0.25 },
        };
        deserialize_over(&preset, d)
    }

    #[test]
    fn presets_fill_the_missing_keys() {
        let p = Path::new("p.toml");
        let w: WithPreset = parse("[opts]\nb = 3\n", p, Ok).expect("valid");
        assert_eq!(
            w.opts,
            Opts {
                a: 10,
                b: 3,
                inner: Inner { ratio: 0.25 }
            }
        );
        let w: WithPreset = parse("[opts.inner]\nratio = 0.75\n", p, Ok).expect("valid");
        assert_eq!((w.opts.a, w.opts.inner.ratio), (10, 0.75));
        let e = parse::<WithPreset, _>("[opts]\nc = 3\n", p, Ok).expect_err("unknown");
        assert_eq!(e.key, "opts");
        assert!(e.reason.contains("unknown field `c`"), "{e}");
    }

    #[test]
    fn keys_are_found_in_headers_comments_and_quotes() {
        let text = "a = 1\n[ t . \"u\" ] # x = 2\nk = \"#\" # c\n[[arr]]\nm = 1\n";
        assert_eq!(key_at(text, 0), "a");
        assert_eq!(key_at(text, text.find("# x").unwrap_or(0)), "t.u");
        assert_eq!(key_at(text, text.find("k =").unwrap_or(0) + 5), "t.u.k");
        assert_eq!(key_at(text, text.find("m =").unwrap_or(0)), "arr.m");
        assert_eq!(InvalidKey::new("", "r").within("p").key, "p");
        assert_eq!(InvalidKey::new("k", "r").within("").key, "k");
    }
}
