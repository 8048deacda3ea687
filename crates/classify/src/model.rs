//! Loading an ONNX classifier into optimised tract plans, and running batches of images.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use image::RgbImage;
use sha2::{Digest, Sha256};
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

use crate::config::{ChannelOrder, ClassifierConfig, InputLayout};
use crate::error::{tract_message, ClassifyError};
use crate::preprocess::{
    context_window, resample_bilinear, resize_shorter_then_centre_crop, PixelBox,
};

/// One optimised plan for a fixed batch size, with its reusable run state (buffers).
struct BatchPlan {
    batch: usize,
    state: TypedSimpleState,
}

/// Facts about a completed [`Classifier::load`].
#[derive(Debug, Clone, PartialEq)]
pub struct LoadReport {
    /// Size of the model file.
    pub model_bytes: u64,
    /// sha256 of the model file as read (lower-case hex).
    pub model_sha256: String,
    /// Wall time of read + hash + parse + optimise + plan, for all batch sizes.
    pub load_duration: Duration,
}

/// The raw output of the model for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Classification {
    /// One logit per class, as the model outputs them.
    pub logits: Vec<f32>,
    /// Softmax of `logits` (computed in f64, stable), summing to 1.
    pub probabilities: Vec<f32>,
}

/// One class of a top-k list.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LabelScore {
    /// Output index of the class.
    pub class_index: usize,
    /// Its name from the labels file.
    pub label: String,
    /// Softmax probability.
    pub probability: f32,
    /// Raw logit.
    pub logit: f32,
}

impl Classification {
    /// Builds a classification from logits (softmax computed here).
    pub fn from_logits(logits: Vec<f32>) -> Self {
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let exps: Vec<f64> = logits.iter().map(|l| f64::from(l - max).exp()).collect();
        let sum: f64 = exps.iter().sum();
        let probabilities = if sum > 0.0 && sum.is_finite() {
            exps.iter().map(|e| (e / sum) as f32).collect()
        } else {
            vec![0.0; logits.len()]
        };
        Classification {
            logits,
            probabilities,
        }
    }

    /// Class indices of the `k` largest logits, largest first (ties: lower index first).
    pub fn top_k_indices(&self, k: usize) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.logits.len()).collect();
        order.sort_by(|a, b| self.logits[*b].total_cmp(&self.logits[*a]).then(a.cmp(b)));
        order.truncate(k);
        order
    }
}

/// An ONNX image classifier loaded, checked and optimised once, ready to run batches.
pub struct Classifier {
    config: ClassifierConfig,
    labels: Vec<String>,
    /// Plans by decreasing batch size; the last one has batch 1.
    plans: Vec<BatchPlan>,
    num_classes: usize,
    report: LoadReport,
}

impl std::fmt::Debug for Classifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Classifier")
            .field("model_path", &self.config.model_path)
            .field(
                "batch_sizes",
                &self.plans.iter().map(|p| p.batch).collect::<Vec<_>>(),
            )
            .field("num_classes", &self.num_classes)
            .finish()
    }
}

fn read_labels(path: &Path) -> Result<Vec<String>, ClassifyError> {
    let text = std::fs::read_to_string(path).map_err(|source| ClassifyError::Io {
        what: "labels",
        path: path.to_path_buf(),
        source,
    })?;
    let mut labels: Vec<String> = text
        .lines()
        .map(|l| l.trim_end_matches('\r').to_string())
        .collect();
    while labels.last().is_some_and(|l| l.trim().is_empty()) {
        labels.pop();
    }
    if let Some(line) = labels.iter().position(|l| l.trim().is_empty()) {
        return Err(ClassifyError::LabelEmpty {
            path: path.to_path_buf(),
            line: line + 1,
        });
    }
    Ok(labels)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The input shape the configuration implies, with `batch` for the batch axis.
fn expected_input_dims(config: &ClassifierConfig, batch: usize) -> [usize; 4] {
    let (h, w) = (
        config.input_height_px as usize,
        config.input_width_px as usize,
    );
    match config.input_layout {
        InputLayout::Nchw => [batch, 3, h, w],
        InputLayout::Nhwc => [batch, h, w, 3],
    }
}

/// Checks the model's declared input against the configuration; returns the input's index.
fn check_input(model: &InferenceModel, config: &ClassifierConfig) -> Result<usize, ClassifyError> {
    let path = &config.model_path;
    let names: Vec<String> = model
        .inputs
        .iter()
        .map(|o| model.node(o.node).name.clone())
        .collect();
    let Some(index) = names.iter().position(|n| *n == config.input_name) else {
        return Err(ClassifyError::InputNotFound {
            path: path.clone(),
            name: config.input_name.clone(),
            available: names,
        });
    };
    let expected = expected_input_dims(config, 0);
    let expected_text = format!("[batch, {}, {}, {}]", expected[1], expected[2], expected[3]);
    let mismatch = |got: String| ClassifyError::InputShape {
        path: path.clone(),
        name: config.input_name.clone(),
        expected: expected_text.clone(),
        got,
    };
    if names.len() != 1 {
        return Err(mismatch(format!(
            "one of {} inputs {names:?} (only one-input models are supported)",
            names.len()
        )));
    }
    let fact = model
        .input_fact(index)
        .map_err(|e| mismatch(tract_message(&e)))?;
    let got = format!("{fact:?}");
    if let Some(dt) = fact.datum_type.concretize() {
        if dt != f32::datum_type() {
            return Err(mismatch(got));
        }
    }
    if let Some(rank) = fact.shape.rank().concretize() {
        if rank != 4 {
            return Err(mismatch(got));
        }
    }
    for (axis, dim) in fact.shape.dims().enumerate().skip(1) {
        let want = expected.get(axis).copied().unwrap_or(0) as i64;
        if let Some(v) = dim.concretize().and_then(|d| d.as_i64()) {
            if v != want {
                return Err(mismatch(got));
            }
        }
    }
    if let Some(batch) = fact
        .shape
        .dim(0)
        .and_then(|d| d.concretize())
        .and_then(|d| d.as_i64())
    {
        // A model exported with a fixed batch only supports plans of that size.
        if config.batch_sizes.iter().any(|b| *b as i64 != batch) {
            return Err(ClassifyError::InputShape {
                path: path.clone(),
                name: config.input_name.clone(),
                expected: format!("batch sizes {:?}", config.batch_sizes),
                got: format!("{got} (fixed batch {batch})"),
            });
        }
    }
    Ok(index)
}

fn executor_for(threads: usize) -> Result<tract_linalg::multithread::Executor, ClassifyError> {
    use tract_linalg::multithread::Executor;
    if threads <= 1 {
        return Ok(Executor::SingleThread);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("classify-mm-{i}"))
        .build()
        .map_err(|e| ClassifyError::ConfigInvalid {
            path: PathBuf::from("<classifier config>"),
            field: "threads".into(),
            message: format!("cannot start {threads} worker threads: {e}"),
        })?;
    Ok(Executor::MultiThread(std::sync::Arc::new(pool)))
}

/// Fixes the input fact to `dims`, optionally rewrites the convolutions channel-last
/// (`conv_nhwc`) on the decluttered graph, and optimises.
fn optimise(
    model: InferenceModel,
    input_index: usize,
    dims: &[usize],
    channels_last_convs: bool,
) -> TractResult<TypedModel> {
    let model = model.with_input_fact(input_index, f32::fact(dims).into())?;
    if !channels_last_convs {
        return model.into_optimized();
    }
    let mut typed = model.into_typed()?.into_decluttered()?;
    let transform = tract_onnx::tract_core::transform::get_transform("conv_nhwc")?
        .ok_or_else(|| TractError::msg("this tract build has no conv_nhwc transform"))?;
    transform.transform(&mut typed)?;
    typed.into_optimized()
}

impl Classifier {
    /// Reads the model file, checks its sha256 (when configured), the labels, the input's
    /// name/type/shape and the output's shape, then builds one optimised plan per configured batch
    /// size (input fact fixed before `into_optimized`). Every problem with the files is reported
    /// here, at start.
    pub fn load(config: ClassifierConfig) -> Result<Self, ClassifyError> {
        let start = Instant::now();
        config.validate(Path::new("<classifier config>"))?;
        let path: PathBuf = config.model_path.clone();
        let bytes = std::fs::read(&path).map_err(|source| ClassifyError::Io {
            what: "model",
            path: path.clone(),
            source,
        })?;
        let size_bytes = bytes.len() as u64;
        let sha256 = hex(&Sha256::digest(&bytes));
        if let Some(expected) = &config.model_sha256 {
            if !expected.eq_ignore_ascii_case(&sha256) {
                return Err(ClassifyError::ChecksumMismatch {
                    path,
                    size_bytes,
                    expected: expected.to_ascii_lowercase(),
                    got: sha256,
                });
            }
        }
        let labels = read_labels(&config.labels_path)?;
        let model = tract_onnx::onnx()
            .model_for_read(&mut Cursor::new(&bytes))
            .map_err(|e| ClassifyError::ModelParse {
                path: path.clone(),
                size_bytes,
                message: tract_message(&e),
            })?;
        drop(bytes);
        let input_index = check_input(&model, &config)?;
        let executor = executor_for(config.threads)?;

        let mut batches = config.batch_sizes.clone();
        batches.sort_unstable_by(|a, b| b.cmp(a));
        batches.dedup();
        let mut plans = Vec::with_capacity(batches.len());
        let mut num_classes = None;
        for batch in batches {
            let optimise_err = |e: TractError| ClassifyError::Optimise {
                path: path.clone(),
                batch,
                message: tract_message(&e),
            };
            let dims = expected_input_dims(&config, batch);
            let typed = optimise(
                model.clone(),
                input_index,
                &dims,
                config.channels_last_convs,
            )
            .map_err(optimise_err)?;
            let out = typed.output_fact(0).map_err(optimise_err)?;
            let classes = match out.shape.as_concrete() {
                Some([b, c]) if *b == batch && out.datum_type == f32::datum_type() => *c,
                _ => {
                    return Err(ClassifyError::OutputShape {
                        path: path.clone(),
                        batch,
                        got: format!("{out:?}"),
                    })
                }
            };
            if *num_classes.get_or_insert(classes) != classes {
                return Err(ClassifyError::OutputShape {
                    path: path.clone(),
                    batch,
                    got: format!("{out:?}"),
                });
            }
            let options = RunOptions {
                executor: Some(executor.clone()),
                ..RunOptions::default()
            };
            let plan = typed
                .into_runnable_with_options(&options)
                .map_err(optimise_err)?;
            let state = plan.spawn().map_err(optimise_err)?;
            plans.push(BatchPlan { batch, state });
        }
        let num_classes = num_classes.unwrap_or(0);
        if labels.len() != num_classes {
            return Err(ClassifyError::LabelCount {
                path: config.labels_path.clone(),
                model: path,
                expected: num_classes,
                got: labels.len(),
            });
        }
        let report = LoadReport {
            model_bytes: size_bytes,
            model_sha256: sha256,
            load_duration: start.elapsed(),
        };
        Ok(Classifier {
            config,
            labels,
            plans,
            num_classes,
            report,
        })
    }

    /// The configuration it was loaded with.
    pub fn config(&self) -> &ClassifierConfig {
        &self.config
    }

    /// Class names, index = output index.
    pub fn labels(&self) -> &[String] {
        &self.labels
    }

    /// Number of classes the model outputs.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// What the load measured.
    pub fn load_report(&self) -> &LoadReport {
        &self.report
    }

    /// Batch sizes with a plan, largest first.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.plans.iter().map(|p| p.batch).collect()
    }

    /// Whole image -> model input: shorter side to `resize_shorter_side_px`, centre crop.
    pub fn prepare_image(&self, image: &RgbImage) -> Result<RgbImage, ClassifyError> {
        resize_shorter_then_centre_crop(
            image,
            self.config.resize_shorter_side_px,
            self.config.input_width_px,
            self.config.input_height_px,
        )
    }

    /// Change region -> model input: the square [`context_window`] around `region`, resampled
    /// (antialiased) to the input size.
    pub fn prepare_region(
        &self,
        image: &RgbImage,
        region: PixelBox,
    ) -> Result<RgbImage, ClassifyError> {
        let (w, h) = image.dimensions();
        let window = context_window(
            region,
            w,
            h,
            self.config.crop_context_fraction,
            self.config.crop_min_side_px,
        )?;
        resample_bilinear(
            image,
            window,
            self.config.input_width_px,
            self.config.input_height_px,
        )
    }

    /// Writes `images` (already of the input size) into an input tensor for `batch` slots.
    fn input_tensor(&self, images: &[RgbImage], batch: usize) -> Result<Tensor, ClassifyError> {
        let (w, h) = (
            self.config.input_width_px as usize,
            self.config.input_height_px as usize,
        );
        let plane = w * h;
        let mut data = vec![0f32; batch * 3 * plane];
        let scaling = self.config.scaling;
        let bgr = self.config.channel_order == ChannelOrder::Bgr;
        for (slot, img) in data.chunks_exact_mut(3 * plane).zip(images) {
            for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
                for c in 0..3 {
                    let source_channel = if bgr { 2 - c } else { c };
                    let v = scaling.apply(px[source_channel], c);
                    match self.config.input_layout {
                        InputLayout::Nchw => slot[c * plane + i] = v,
                        InputLayout::Nhwc => slot[i * 3 + c] = v,
                    }
                }
            }
        }
        let dims = expected_input_dims(&self.config, batch);
        Tensor::from_shape(&dims, &data).map_err(|e| ClassifyError::Inference {
            batch,
            message: tract_message(&e),
        })
    }

    /// Runs the model on prepared images (each `input_width_px` x `input_height_px`, e.g. from
    /// [`Self::prepare_image`] / [`Self::prepare_region`]); one [`Classification`] per image, in
    /// order. Images go through the largest plans first (all crops of a frame together), no
    /// padding; each plan's buffers are reused between calls.
    pub fn classify(&mut self, images: &[RgbImage]) -> Result<Vec<Classification>, ClassifyError> {
        let (ew, eh) = (self.config.input_width_px, self.config.input_height_px);
        if let Some((index, img)) = images
            .iter()
            .enumerate()
            .find(|(_, i)| i.dimensions() != (ew, eh))
        {
            return Err(ClassifyError::InputImageSize {
                index,
                width_px: img.width(),
                height_px: img.height(),
                expected_width_px: ew,
                expected_height_px: eh,
            });
        }
        let mut results = Vec::with_capacity(images.len());
        let mut rest = images;
        while !rest.is_empty() {
            let Some(plan_index) = self.plans.iter().position(|p| p.batch <= rest.len()) else {
                break; // unreachable: validate() guarantees a batch-1 plan
            };
            let batch = self.plans[plan_index].batch;
            let (chunk, tail) = rest.split_at(batch);
            let input = self.input_tensor(chunk, batch)?;
            let infer_err = |e: TractError| ClassifyError::Inference {
                batch,
                message: tract_message(&e),
            };
            let outputs = self.plans[plan_index]
                .state
                .run(tvec!(input.into_tvalue()))
                .map_err(infer_err)?;
            let logits = outputs
                .first()
                .ok_or_else(|| ClassifyError::Inference {
                    batch,
                    message: "model produced no output".into(),
                })?
                .to_plain_array_view::<f32>()
                .map_err(infer_err)?;
            let flat: Vec<f32> = logits.iter().copied().collect();
            if flat.len() != batch * self.num_classes {
                return Err(ClassifyError::Inference {
                    batch,
                    message: format!(
                        "output has {} values, expected {}",
                        flat.len(),
                        batch * self.num_classes
                    ),
                });
            }
            results.extend(
                flat.chunks_exact(self.num_classes)
                    .map(|c| Classification::from_logits(c.to_vec())),
            );
            rest = tail;
        }
        Ok(results)
    }

    /// The `k` most likely classes of `classification`, most likely first, with their labels.
    pub fn top_k(&self, classification: &Classification, k: usize) -> Vec<LabelScore> {
        classification
            .top_k_indices(k)
            .into_iter()
            .map(|i| LabelScore {
                class_index: i,
                label: self.labels.get(i).cloned().unwrap_or_default(),
                probability: classification.probabilities.get(i).copied().unwrap_or(0.0),
                logit: classification.logits.get(i).copied().unwrap_or(f32::NAN),
            })
            .collect()
    }
}
