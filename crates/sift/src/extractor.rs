//! The [`Extractor`]: options, thread pool and scratch buffers reused across frames.

use crate::image::GreyImage;
use crate::octave::{
    self, BandBuffers, BaseSource, DescribeSettings, LevelOutput, OctaveGeom, ScaleSpace,
    Thresholds,
};
use crate::options::MAX_SIDE;
use crate::simd::Isa;
use crate::{FeatureCap, SiftError, SiftOptions};
use mapdelta_types::{Descriptor, Keypoint};

/// Extracted features, index-aligned: `descriptors[i]` and `responses[i]` belong to
/// `keypoints[i]`. Order: by octave and DoG level (finest first), then scan order, orientations
/// of one keypoint consecutive, as COLMAP stores them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Features {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Descriptors: 128 bytes each, COLMAP's layout and scaling (Lowe's bin order).
    pub descriptors: Vec<Descriptor>,
    /// |DoG| response at the refined extremum (pixel values in [0, 1]).
    pub responses: Vec<f32>,
}

impl Features {
    /// Number of features.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Descriptors as one contiguous `len * 128` byte slice.
    pub fn descriptor_bytes(&self) -> &[u8] {
        self.descriptors.as_flattened()
    }
}

/// A SIFT extractor. Create once, call [`Extractor::extract`] per frame: scratch buffers and
/// the thread pool are reused.
pub struct Extractor {
    options: SiftOptions,
    isa: Isa,
    space: ScaleSpace,
    pool: rayon::ThreadPool,
    bufs: BandBuffers,
    base: Vec<f32>,
    next_base: Vec<f32>,
}

impl std::fmt::Debug for Extractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Extractor")
            .field("options", &self.options)
            .field("simd", &self.isa.name())
            .finish_non_exhaustive()
    }
}

impl Extractor {
    /// Validates the options and creates the thread pool.
    pub fn new(options: SiftOptions) -> Result<Self, SiftError> {
        options.validate()?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(options.num_threads)
            .thread_name(|i| format!("sift-{i}"))
            .build()
            .map_err(|e| SiftError::ThreadPool {
                threads: options.num_threads,
                reason: e.to_string(),
            })?;
        let space = ScaleSpace::new(options.octave_resolution, options.first_octave);
        Ok(Self {
            options,
            isa: Isa::best(),
            space,
            pool,
            bufs: BandBuffers::default(),
            base: Vec::new(),
            next_base: Vec::new(),
        })
    }

    /// Which compiled copy of the hot loops this extractor runs, chosen once from the CPU:
    /// `"avx2+fma"` (x86_64 with AVX2 and FMA) or `"baseline"`. The output does not depend on it.
    pub fn simd_path(&self) -> &'static str {
        self.isa.name()
    }

    /// Forces the baseline copy of the hot loops (for comparisons; the output is the same).
    #[cfg(test)]
    pub(crate) fn force_isa(&mut self, isa: Isa) {
        self.isa = isa;
    }

    /// The options in use.
    pub fn options(&self) -> &SiftOptions {
        &self.options
    }

    /// Extracts features from a grey image. An empty image is an error; an image too small
    /// for any keypoint gives an empty result.
    pub fn extract(&mut self, image: &GreyImage) -> Result<Features, SiftError> {
        let (w, h) = (image.width(), image.height());
        if w == 0 || h == 0 {
            return Err(SiftError::EmptyImage {
                width: w,
                height: h,
            });
        }
        let cropped;
        let (img, off_x, off_y) = match self.options.roi {
            Some(r) => {
                if r.width == 0 || r.height == 0 {
                    return Err(SiftError::EmptyImage {
                        width: r.width,
                        height: r.height,
                    });
                }
                cropped = image.crop(r.x, r.y, r.width, r.height)?;
                (&cropped, r.x as f32, r.y as f32)
            }
            None => (image, 0.0, 0.0),
        };
        let (iw, ih) = (img.width(), img.height());
        let max_side = iw.max(ih);
        let resized;
        let (work, sx, sy) = if max_side > self.options.max_image_size {
            let scale = self.options.max_image_size as f64 / max_side as f64;
            let nw = ((iw as f64 * scale) as usize).max(1);
            let nh = ((ih as f64 * scale) as usize).max(1);
            resized = img.resize(nw, nh);
            (&resized, iw as f32 / nw as f32, ih as f32 / nh as f32)
        } else {
            (img, 1.0, 1.0)
        };
        if work.width().max(work.height()) > MAX_SIDE {
            return Err(SiftError::TooLarge {
                width: work.width(),
                height: work.height(),
                limit: MAX_SIDE,
            });
        }
        let levels = self.pool.install(|| {
            run_pyramid(
                self.isa,
                &self.options,
                &self.space,
                work,
                &mut self.bufs,
                &mut self.base,
                &mut self.next_base,
            )
        });
        let mut feats = select(&self.options, levels, work.width(), work.height());
        if sx != 1.0 || sy != 1.0 || off_x != 0.0 || off_y != 0.0 {
            let s = (sx * sy).sqrt();
            for k in &mut feats.keypoints {
                k.x_px = k.x_px * sx + off_x;
                k.y_px = k.y_px * sy + off_y;
                k.scale_px *= s;
            }
        }
        Ok(feats)
    }
}

/// Runs every octave; returns per (octave, level) outputs, finest first.
fn run_pyramid(
    isa: Isa,
    opts: &SiftOptions,
    space: &ScaleSpace,
    img: &GreyImage,
    bufs: &mut BandBuffers,
    base: &mut Vec<f32>,
    next_base: &mut Vec<f32>,
) -> Vec<LevelOutput> {
    let (iw, ih) = (img.width(), img.height());
    let th = Thresholds {
        peak: opts.peak_threshold,
        edge: opts.edge_threshold,
    };
    let settings = DescribeSettings {
        max_orientations: opts.max_num_orientations,
        upright: opts.upright,
        normalization: opts.normalization,
    };
    let mut all = Vec::new();
    let o_min = opts.first_octave;
    for i in 0..opts.num_octaves {
        let o = o_min + i as i32;
        let (w, h) = if o < 0 {
            (iw << 1, ih << 1)
        } else {
            (iw >> o, ih >> o)
        };
        if w < 3 || h < 3 {
            break;
        }
        let geom = OctaveGeom { o, w, h };
        let mut levels: Vec<LevelOutput> = (0..space.s as usize)
            .map(|_| LevelOutput::default())
            .collect();
        let last = i + 1 == opts.num_octaves;
        let first = i == 0;
        {
            let src = if first {
                BaseSource::Input {
                    pixels: img.pixels(),
                    w: iw,
                    h: ih,
                    first_octave: o_min,
                }
            } else {
                BaseSource::Plane(base)
            };
            octave::process_octave(
                isa,
                space,
                &geom,
                &src,
                first,
                bufs,
                opts.strip_budget_bytes,
                th,
                settings,
                opts.num_threads,
                &mut levels,
                if last { None } else { Some(next_base) },
            );
        }
        std::mem::swap(base, next_base);
        all.extend(levels);
    }
    all
}

/// Applies the feature cap and converts to the public types.
fn select(opts: &SiftOptions, levels: Vec<LevelOutput>, w: usize, h: usize) -> Features {
    let max = opts.max_num_features;
    let mut feats: Vec<octave::LevelFeature> = match opts.cap {
        FeatureCap::ColmapLevels => {
            let mut first_keep = 0;
            let mut n = 0;
            for (i, l) in levels.iter().enumerate().rev() {
                n += l.num_keypoints;
                if n > max {
                    first_keep = i;
                    break;
                }
            }
            levels
                .into_iter()
                .skip(first_keep)
                .flat_map(|l| l.features)
                .collect()
        }
        FeatureCap::Grid { cells_x, cells_y } => {
            let all: Vec<octave::LevelFeature> =
                levels.into_iter().flat_map(|l| l.features).collect();
            grid_select(all, max, cells_x as usize, cells_y as usize, w, h)
        }
    };
    let mut out = Features {
        keypoints: Vec::with_capacity(feats.len()),
        descriptors: Vec::with_capacity(feats.len()),
        responses: Vec::with_capacity(feats.len()),
    };
    for f in feats.drain(..) {
        out.keypoints.push(Keypoint {
            x_px: f.kp.x + 0.5,
            y_px: f.kp.y + 0.5,
            scale_px: f.kp.sigma,
            orientation_rad: f.angle,
        });
        out.descriptors.push(f.descriptor);
        out.responses.push(f.kp.response);
    }
    out
}

/// Keeps at most `max` features: the strongest of each grid cell up to an equal share, then
/// the strongest of the rest. Keeps the input order.
fn grid_select(
    all: Vec<octave::LevelFeature>,
    max: usize,
    cx: usize,
    cy: usize,
    w: usize,
    h: usize,
) -> Vec<octave::LevelFeature> {
    if all.len() <= max {
        return all;
    }
    let ncells = cx * cy;
    let cell_of = |f: &octave::LevelFeature| {
        let x = ((f.kp.x.max(0.0) as f64 + 0.5) / w.max(1) as f64 * cx as f64) as usize;
        let y = ((f.kp.y.max(0.0) as f64 + 0.5) / h.max(1) as f64 * cy as f64) as usize;
        y.min(cy - 1) * cx + x.min(cx - 1)
    };
    let mut order: Vec<usize> = (0..all.len()).collect();
    order.sort_by(|&a, &b| all[b].kp.response.total_cmp(&all[a].kp.response));
    let quota = (max / ncells).max(1);
    let mut per_cell = vec![0usize; ncells];
    let mut keep = vec![false; all.len()];
    let mut kept = 0;
    for &i in &order {
        if kept >= max {
            break;
        }
        let c = cell_of(&all[i]);
        if per_cell[c] < quota {
            per_cell[c] += 1;
            keep[i] = true;
            kept += 1;
        }
    }
    for &i in &order {
        if kept >= max {
            break;
        }
        if !keep[i] {
            keep[i] = true;
            kept += 1;
        }
    }
    all.into_iter()
        .zip(keep)
        .filter_map(|(f, k)| k.then_some(f))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::test_rng::Rng;

    /// Random blobs on random noise: many keypoints at every octave.
    fn image(w: usize, h: usize, seed: u64) -> GreyImage {
        let mut rng = Rng(seed);
        let mut f: Vec<f32> = (0..w * h).map(|_| 100.0 + 30.0 * rng.unit()).collect();
        for _ in 0..w * h / 150 {
            let (cx, cy) = (rng.unit() * w as f32, rng.unit() * h as f32);
            let s = 1.0 + 8.0 * rng.unit();
            let a = (rng.unit() - 0.5) * 200.0;
            let r = (3.0 * s) as isize;
            for y in (cy as isize - r).max(0)..(cy as isize + r).min(h as isize) {
                for x in (cx as isize - r).max(0)..(cx as isize + r).min(w as isize) {
                    let d2 = (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2);
                    f[y as usize * w + x as usize] += a * (-d2 / (2.0 * s * s)).exp();
                }
            }
        }
        let px = f
            .iter()
            .map(|v| v.round().clamp(0.0, 255.0) as u8)
            .collect();
        GreyImage::new(w, h, px).expect("sized")
    }

    /// Bit patterns of everything an extraction returns.
    fn bits(f: &Features) -> Vec<u32> {
        let mut v = Vec::new();
        for ((k, d), r) in f.keypoints.iter().zip(&f.descriptors).zip(&f.responses) {
            v.extend([k.x_px, k.y_px, k.scale_px, k.orientation_rad, *r].map(f32::to_bits));
            v.extend(d.iter().map(|&b| b as u32));
        }
        v
    }

    /// The AVX2 copy of the hot loops gives exactly the baseline copy's output, whole octaves
    /// and banded, with one and several threads.
    #[test]
    fn every_simd_path_gives_the_same_features() {
        for (w, h, seed) in [(333, 251, 1u64), (160, 97, 2)] {
            let img = image(w, h, seed);
            for (threads, budget) in [(1, 96 << 20), (3, 1 << 20)] {
                let opts = SiftOptions {
                    num_threads: threads,
                    strip_budget_bytes: budget,
                    max_num_features: 1 << 20,
                    ..SiftOptions::default()
                };
                let run = |isa: Isa| {
                    let mut ex = Extractor::new(opts.clone()).expect("valid options");
                    ex.force_isa(isa);
                    ex.extract(&img).expect("extracts")
                };
                let plain = run(Isa::PLAIN);
                assert!(plain.len() > 50, "{} features", plain.len());
                for isa in Isa::available() {
                    assert_eq!(bits(&run(isa)), bits(&plain), "{}", isa.name());
                }
            }
        }
    }

    #[test]
    fn reports_its_simd_path() {
        let ex = Extractor::new(SiftOptions::default()).expect("valid options");
        assert_eq!(ex.simd_path(), Isa::best().name());
    }
}
