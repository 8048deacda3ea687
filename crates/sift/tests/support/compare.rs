//! Comparison of our features with COLMAP's (shared by the `colmap_compat` test and the
//! `sift_report` tool in crates/tools). Reads COLMAP's database with rusqlite and the model's poses from
//! `sparse_txt`.

#![allow(dead_code, clippy::needless_range_loop)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use mapdelta_sift::{Features, Keypoint};

/// Fixture root (`../shared/fixtures/chimney` beside the workspace).
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

/// COLMAP's features of one image, read from `database.db`.
pub fn colmap_features(db: &rusqlite::Connection, name: &str) -> Result<Features, String> {
    let id: i64 = db
        .query_row("SELECT image_id FROM images WHERE name = ?1", [name], |r| {
            r.get(0)
        })
        .map_err(|e| format!("images row for {name}: {e}"))?;
    let (rows, cols, kdata): (i64, i64, Vec<u8>) = db
        .query_row(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?1",
            [id],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )
        .map_err(|e| format!("keypoints row for image {id}: {e}"))?;
    let (drows, dcols, ddata): (i64, i64, Vec<u8>) = db
        .query_row(
            "SELECT rows, cols, data FROM descriptors WHERE image_id = ?1",
            [id],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
        )
        .map_err(|e| format!("descriptors row for image {id}: {e}"))?;
    if drows != rows || dcols != 128 {
        return Err(format!(
            "image {id}: {rows} keypoints but {drows}x{dcols} descriptors"
        ));
    }
    let (rows, cols) = (rows as usize, cols as usize);
    if kdata.len() != rows * cols * 4 || ddata.len() != rows * 128 {
        return Err(format!("image {id}: blob sizes do not match rows/cols"));
    }
    let mut f = Features::default();
    for r in 0..rows {
        let v = |c: usize| {
            let o = (r * cols + c) * 4;
            f32::from_le_bytes([kdata[o], kdata[o + 1], kdata[o + 2], kdata[o + 3]])
        };
        let (scale, ori) = match cols {
            6 => {
                let (a11, a12, a21, a22) = (v(2), v(3), v(4), v(5));
                ((a11 * a22 - a12 * a21).abs().sqrt(), a21.atan2(a11))
            }
            4 => (v(2), v(3)),
            _ => (0.0, 0.0),
        };
        f.keypoints.push(Keypoint {
            x_px: v(0),
            y_px: v(1),
            scale_px: scale,
            orientation_rad: ori,
        });
        let mut d = [0u8; 128];
        d.copy_from_slice(&ddata[r * 128..(r + 1) * 128]);
        f.descriptors.push(d);
        f.responses.push(0.0);
    }
    Ok(f)
}

#[inline]
pub fn dist2(a: &[u8; 128], b: &[u8; 128]) -> u32 {
    let mut s = 0u32;
    for i in 0..128 {
        let d = a[i] as i32 - b[i] as i32;
        s += (d * d) as u32;
    }
    s
}

fn angle_diff(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(std::f32::consts::TAU);
    d.min(std::f32::consts::TAU - d)
}

/// Spatial hash of keypoints (cells of 4 px).
struct Grid {
    cells: HashMap<(i32, i32), Vec<usize>>,
}

impl Grid {
    fn new(kps: &[Keypoint]) -> Self {
        let mut cells: HashMap<(i32, i32), Vec<usize>> = HashMap::new();
        for (i, k) in kps.iter().enumerate() {
            cells
                .entry(((k.x_px / 4.0).floor() as i32, (k.y_px / 4.0).floor() as i32))
                .or_default()
                .push(i);
        }
        Self { cells }
    }

    fn near(&self, x: f32, y: f32, r: f32, out: &mut Vec<usize>) {
        out.clear();
        let (x0, x1) = (
            ((x - r) / 4.0).floor() as i32,
            ((x + r) / 4.0).floor() as i32,
        );
        let (y0, y1) = (
            ((y - r) / 4.0).floor() as i32,
            ((y + r) / 4.0).floor() as i32,
        );
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                if let Some(v) = self.cells.get(&(cx, cy)) {
                    out.extend_from_slice(v);
                }
            }
        }
    }
}

/// Per-image agreement figures.
#[derive(Debug, Clone, Default)]
pub struct Agreement {
    pub ours: usize,
    pub colmap: usize,
    /// Share of COLMAP keypoints with one of ours within 1 px, 10 % scale, 5 deg.
    pub keypoint_agreement: f64,
    /// Share with one of ours within 1 px only.
    pub position_agreement: f64,
    /// Share of those pairs whose descriptors are identical.
    pub identical_descriptors: f64,
    /// L2 distance of corresponding descriptors: median, p95.
    pub desc_median: f64,
    pub desc_p95: f64,
    /// Median L2 distance of non-corresponding pairs.
    pub desc_noncorr_median: f64,
    /// Share of our features whose nearest COLMAP descriptor passes ratio 0.8 and is within 2 px.
    pub same_image_matchability: f64,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Nearest and second-nearest descriptor (squared L2) of `q` in `db`.
pub fn best_two(q: &[u8; 128], db: &[[u8; 128]]) -> (usize, u32, u32) {
    let (mut bi, mut b1, mut b2) = (usize::MAX, u32::MAX, u32::MAX);
    for (i, d) in db.iter().enumerate() {
        let s = dist2(q, d);
        if s < b1 {
            b2 = b1;
            b1 = s;
            bi = i;
        } else if s < b2 {
            b2 = s;
        }
    }
    (bi, b1, b2)
}

/// Ratio test on L2 distances: `d1 < ratio * d2`.
pub fn passes_ratio(b1: u32, b2: u32, ratio: f64) -> bool {
    b2 != u32::MAX && (b1 as f64).sqrt() < ratio * (b2 as f64).sqrt()
}

/// Compares our features with COLMAP's for the same image.
pub fn agreement(ours: &Features, colmap: &Features) -> Agreement {
    let grid = Grid::new(&ours.keypoints);
    let mut near = Vec::new();
    let (mut n_pos, mut n_full, mut n_ident) = (0usize, 0usize, 0usize);
    let mut dists = Vec::new();
    for (ci, c) in colmap.keypoints.iter().enumerate() {
        grid.near(c.x_px, c.y_px, 1.0, &mut near);
        let mut any_pos = false;
        let mut best: Option<(usize, f32)> = None;
        for &i in &near {
            let k = &ours.keypoints[i];
            let d = ((k.x_px - c.x_px).powi(2) + (k.y_px - c.y_px).powi(2)).sqrt();
            if d > 1.0 {
                continue;
            }
            any_pos = true;
            let sr = (k.scale_px / c.scale_px - 1.0).abs();
            let ad = angle_diff(k.orientation_rad, c.orientation_rad).to_degrees();
            if sr <= 0.10 && ad <= 5.0 {
                let score = d + ad / 5.0 + sr * 10.0;
                if best.is_none_or(|(_, s)| score < s) {
                    best = Some((i, score));
                }
            }
        }
        if any_pos {
            n_pos += 1;
        }
        if let Some((i, _)) = best {
            n_full += 1;
            let d2 = dist2(&ours.descriptors[i], &colmap.descriptors[ci]);
            if d2 == 0 {
                n_ident += 1;
            }
            dists.push((d2 as f64).sqrt());
        }
    }
    // non-corresponding pairs: deterministic pseudo-random pairs more than 20 px apart
    let mut non = Vec::new();
    let mut state = 0x9e37_79b9_u64;
    if !ours.is_empty() {
        for ci in 0..colmap.len() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let i = (state >> 33) as usize % ours.len();
            let (a, b) = (&colmap.keypoints[ci], &ours.keypoints[i]);
            if (a.x_px - b.x_px).abs() + (a.y_px - b.y_px).abs() > 20.0 {
                non.push((dist2(&colmap.descriptors[ci], &ours.descriptors[i]) as f64).sqrt());
            }
        }
    }
    // same-image matchability
    let mut n_match = 0usize;
    for (k, d) in ours.keypoints.iter().zip(&ours.descriptors) {
        let (bi, b1, b2) = best_two(d, &colmap.descriptors);
        if bi == usize::MAX || !passes_ratio(b1, b2, 0.8) {
            continue;
        }
        let c = &colmap.keypoints[bi];
        if ((k.x_px - c.x_px).powi(2) + (k.y_px - c.y_px).powi(2)).sqrt() <= 2.0 {
            n_match += 1;
        }
    }
    let nc = colmap.len().max(1) as f64;
    let ndist = dists.len().max(1) as f64;
    Agreement {
        ours: ours.len(),
        colmap: colmap.len(),
        keypoint_agreement: n_full as f64 / nc,
        position_agreement: n_pos as f64 / nc,
        identical_descriptors: n_ident as f64 / ndist,
        desc_median: quantile(&mut dists.clone(), 0.5),
        desc_p95: quantile(&mut dists, 0.95),
        desc_noncorr_median: quantile(&mut non, 0.5),
        same_image_matchability: n_match as f64 / ours.len().max(1) as f64,
    }
}

/// World-to-camera pose of a model image.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Pose {
    pub fn center(&self) -> [f64; 3] {
        let mut c = [0.0; 3];
        for i in 0..3 {
            c[i] =
                -(self.r[0][i] * self.t[0] + self.r[1][i] * self.t[1] + self.r[2][i] * self.t[2]);
        }
        c
    }
}

fn rot_from_quat(w: f64, x: f64, y: f64, z: f64) -> [[f64; 3]; 3] {
    let n = (w * w + x * x + y * y + z * z).sqrt();
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Poses by image name from COLMAP's `images.txt`.
pub fn read_poses(path: &Path) -> Result<HashMap<String, Pose>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = HashMap::new();
    let mut expect_header = true;
    for line in text.lines() {
        if line.starts_with('#') {
            continue;
        }
        if expect_header {
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() < 10 {
                return Err(format!("bad image line `{line}`"));
            }
            let p = |i: usize| f[i].parse::<f64>().map_err(|e| format!("{}: {e}", f[i]));
            let r = rot_from_quat(p(1)?, p(2)?, p(3)?, p(4)?);
            out.insert(
                f[9].to_string(),
                Pose {
                    r,
                    t: [p(5)?, p(6)?, p(7)?],
                },
            );
            expect_header = false;
        } else {
            expect_header = true;
        }
    }
    Ok(out)
}

/// The chimney camera (SIMPLE_RADIAL).
#[derive(Debug, Clone, Copy)]
pub struct SimpleRadial {
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
    pub k: f64,
}

impl SimpleRadial {
    pub const CHIMNEY: Self = Self {
        f: 1000.0,
        cx: 641.3,
        cy: 358.7,
        k: -0.035,
    };

    /// Pixel -> normalised image coordinates (undistorted), by fixed-point iteration.
    pub fn normalize(&self, u: f64, v: f64) -> [f64; 2] {
        let (xd, yd) = ((u - self.cx) / self.f, (v - self.cy) / self.f);
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let s = 1.0 + self.k * r2;
            x = xd / s;
            y = yd / s;
        }
        [x, y]
    }
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Essential matrix with x_b^T E x_a = 0 for normalised coordinates.
pub fn essential(a: &Pose, b: &Pose) -> [[f64; 3]; 3] {
    let mut rat = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            rat[i][j] = a.r[j][i];
        }
    }
    let r = mat_mul(&b.r, &rat);
    let rt = [
        (0..3).map(|k| r[0][k] * a.t[k]).sum::<f64>(),
        (0..3).map(|k| r[1][k] * a.t[k]).sum::<f64>(),
        (0..3).map(|k| r[2][k] * a.t[k]).sum::<f64>(),
    ];
    let t = [b.t[0] - rt[0], b.t[1] - rt[1], b.t[2] - rt[2]];
    let tx = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]];
    mat_mul(&tx, &r)
}

/// Sampson distance (normalised units) of a correspondence under `e`.
pub fn sampson(e: &[[f64; 3]; 3], xa: [f64; 2], xb: [f64; 2]) -> f64 {
    let a = [xa[0], xa[1], 1.0];
    let b = [xb[0], xb[1], 1.0];
    let ea: Vec<f64> = (0..3)
        .map(|i| (0..3).map(|j| e[i][j] * a[j]).sum())
        .collect();
    let etb: Vec<f64> = (0..3)
        .map(|j| (0..3).map(|i| e[i][j] * b[i]).sum())
        .collect();
    let num: f64 = (0..3).map(|i| b[i] * ea[i]).sum();
    let den = ea[0] * ea[0] + ea[1] * ea[1] + etb[0] * etb[0] + etb[1] * etb[1];
    (num * num / den.max(1e-300)).sqrt()
}

/// Matches `a` against `b` (ratio 0.8, mutual nearest neighbours) and counts the matches whose
/// Sampson error under the known relative pose is below `max_error_px`.
pub fn verified_matches(
    a: &Features,
    b: &Features,
    pa: &Pose,
    pb: &Pose,
    cam: &SimpleRadial,
    max_error_px: f64,
) -> (usize, usize) {
    let e = essential(pa, pb);
    let ab: Vec<(usize, u32, u32)> = a
        .descriptors
        .iter()
        .map(|d| best_two(d, &b.descriptors))
        .collect();
    let ba: Vec<(usize, u32, u32)> = b
        .descriptors
        .iter()
        .map(|d| best_two(d, &a.descriptors))
        .collect();
    let (mut n, mut nv) = (0, 0);
    for (i, &(j, d1, d2)) in ab.iter().enumerate() {
        if j == usize::MAX || !passes_ratio(d1, d2, 0.8) {
            continue;
        }
        let (back, e1, e2) = ba[j];
        if back != i || !passes_ratio(e1, e2, 0.8) {
            continue;
        }
        n += 1;
        let (ka, kb) = (&a.keypoints[i], &b.keypoints[j]);
        let xa = cam.normalize(ka.x_px as f64, ka.y_px as f64);
        let xb = cam.normalize(kb.x_px as f64, kb.y_px as f64);
        if sampson(&e, xa, xb) * cam.f <= max_error_px {
            nv += 1;
        }
    }
    (n, nv)
}

/// The `k` model images whose camera centres are closest to `name`'s (excluding itself).
pub fn neighbours(poses: &HashMap<String, Pose>, name: &str, k: usize) -> Vec<String> {
    let Some(p) = poses.get(name) else {
        return Vec::new();
    };
    let c = p.center();
    let mut v: Vec<(f64, &String)> = poses
        .iter()
        .filter(|(n, _)| n.as_str() != name)
        .map(|(n, q)| {
            let d = q.center();
            (
                (c[0] - d[0]).powi(2) + (c[1] - d[1]).powi(2) + (c[2] - d[2]).powi(2),
                n,
            )
        })
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(b.1)));
    v.into_iter().take(k).map(|(_, n)| n.clone()).collect()
}
