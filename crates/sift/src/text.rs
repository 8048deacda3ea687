//! COLMAP's text feature format (`IMAGE.txt` next to `IMAGE`, read by `feature_importer`):
//! a header line `N 128`, then one line per feature `X Y SCALE ORIENTATION D1 ... D128`
//! (COLMAP pixel convention, descriptor bytes in Lowe's bin order).

use std::fmt::Write as _;
use std::path::Path;

use crate::{Features, Keypoint, SiftError};

/// Formats features in COLMAP's text format.
pub fn to_colmap_text(features: &Features) -> String {
    let mut s = String::with_capacity(32 + features.len() * 560);
    let _ = writeln!(s, "{} 128", features.len());
    for (k, d) in features.keypoints.iter().zip(&features.descriptors) {
        let _ = write!(
            s,
            "{} {} {} {}",
            k.x_px, k.y_px, k.scale_px, k.orientation_rad
        );
        for v in d {
            let _ = write!(s, " {v}");
        }
        s.push('\n');
    }
    s
}

/// Writes features to `path` in COLMAP's text format (via a temporary file and a rename).
pub fn write_colmap_text(path: &Path, features: &Features) -> Result<(), SiftError> {
    let io = |source| SiftError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("txt.tmp");
    std::fs::write(&tmp, to_colmap_text(features)).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a COLMAP text feature file.
pub fn read_colmap_text(path: &Path) -> Result<Features, SiftError> {
    let text = std::fs::read_to_string(path).map_err(|source| SiftError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_colmap_text(&text, path)
}

/// Parses COLMAP's text feature format (`path` only names the source in errors). Responses
/// are unknown in this format and set to 0.
pub fn parse_colmap_text(text: &str, path: &Path) -> Result<Features, SiftError> {
    let err = |line: usize, reason: String| SiftError::TextFormat {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((hl, header)) = lines.next() else {
        return Err(err(1, "missing header `N 128`".into()));
    };
    let mut it = header.split_whitespace();
    let n: usize = it
        .next()
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| err(hl + 1, format!("bad feature count in header `{header}`")))?;
    let dim: usize = it
        .next()
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| err(hl + 1, format!("bad dimension in header `{header}`")))?;
    if dim != 128 {
        return Err(err(
            hl + 1,
            format!("descriptor dimension {dim}, expected 128"),
        ));
    }
    if it.next().is_some() {
        return Err(err(hl + 1, "extra fields in header".into()));
    }
    let cap = n.min(text.len() / 260 + 1);
    let mut f = Features {
        keypoints: Vec::with_capacity(cap),
        descriptors: Vec::with_capacity(cap),
        responses: Vec::with_capacity(cap),
    };
    for _ in 0..n {
        let Some((ln, line)) = lines.next() else {
            return Err(err(
                text.lines().count() + 1,
                format!("file ends after {} of {n} features", f.len()),
            ));
        };
        let mut fields = line.split_whitespace();
        let mut geom = [0f32; 4];
        for (i, g) in geom.iter_mut().enumerate() {
            let v = fields
                .next()
                .ok_or_else(|| err(ln + 1, "fewer than 132 fields".into()))?;
            *g = v
                .parse::<f32>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    err(
                        ln + 1,
                        format!("field {} `{v}` is not a finite number", i + 1),
                    )
                })?;
        }
        if geom[2] < 0.0 {
            return Err(err(ln + 1, format!("negative scale {}", geom[2])));
        }
        let mut d = [0u8; 128];
        for (j, slot) in d.iter_mut().enumerate() {
            let v = fields
                .next()
                .ok_or_else(|| err(ln + 1, "fewer than 132 fields".into()))?;
            let x: f64 = v.parse().map_err(|_| {
                err(
                    ln + 1,
                    format!("descriptor value {} `{v}` is not a number", j + 1),
                )
            })?;
            if !(0.0..=255.0).contains(&x) {
                return Err(err(
                    ln + 1,
                    format!("descriptor value {} = {x} outside 0..=255", j + 1),
                ));
            }
            *slot = x as u8;
        }
        if fields.next().is_some() {
            return Err(err(ln + 1, "more than 132 fields".into()));
        }
        f.keypoints.push(Keypoint {
            x_px: geom[0],
            y_px: geom[1],
            scale_px: geom[2],
            orientation_rad: geom[3],
        });
        f.descriptors.push(d);
        f.responses.push(0.0);
    }
    if let Some((ln, _)) = lines.next() {
        return Err(err(
            ln + 1,
            format!("more lines than the {n} features of the header"),
        ));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let mut d = [0u8; 128];
        d[0] = 255;
        d[127] = 7;
        let f = Features {
            keypoints: vec![Keypoint {
                x_px: 10.25,
                y_px: 3.5,
                scale_px: 2.125,
                orientation_rad: -1.5,
            }],
            descriptors: vec![d],
            responses: vec![0.0],
        };
        let t = to_colmap_text(&f);
        assert!(t.starts_with("1 128\n10.25 3.5 2.125 -1.5 255 0"));
        let back = parse_colmap_text(&t, Path::new("<mem>")).expect("parses");
        assert_eq!(back, f);
    }

    #[test]
    fn errors_name_the_line() {
        let p = Path::new("x.txt");
        assert!(parse_colmap_text("", p).is_err());
        assert!(parse_colmap_text("1 64\n", p).is_err());
        let e = parse_colmap_text("2 128\n1 2 3 4", p).expect_err("short");
        assert!(e.to_string().contains("x.txt:2"), "{e}");
        let bad = format!("1 128\n1 2 3 4{}\n", " 256".repeat(128));
        assert!(parse_colmap_text(&bad, p).is_err());
        let ok = format!("1 128\n1 2 3 4{}\n", " 1".repeat(128));
        assert_eq!(parse_colmap_text(&ok, p).map(|f| f.len()).ok(), Some(1));
        let extra = format!("{ok}1 2 3 4\n");
        assert!(parse_colmap_text(&extra, p).is_err());
    }
}
