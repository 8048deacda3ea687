//! Benchmark driver for `scripts/bench/bench_classify.py` (tract side of the tract-vs-onnxruntime
//! comparison). Build with `cargo bench --no-run -p mapdelta-classify --bench bench_classify`.
//!
//! * `bench_classify serve` loads every variant, prints one JSON line `{"ready": ...}` with load
//!   times and plan statistics, then answers stdin commands `round <variant> <warmup> <runs>` with
//!   one JSON line of per-run wall and on-CPU times (ms). The script interleaves these rounds with
//!   onnxruntime rounds in its own process.
//! * `bench_classify memory <variant>` prints the resident memory before/after loading one
//!   variant and after its first run (run one process per variant).
//! * `bench_classify profile <variant> [runs]` prints the wall time per op type of a raw
//!   variant (`fixed1raw`, `nhwc1`, ...), summed over `runs` runs.
//!
//! Variants: `fixed1` (shipped config: input fact fixed to batch 1, convolutions channel-last,
//! one thread; includes input normalisation and softmax), `fixed1raw` (the plain NCHW plan
//! driven directly), `symbolic1` (batch left symbolic at optimisation), `fixed1x4` (4 crops as
//! 4 runs of the batch-1 plan), `batch4` (4 crops in one batch-4 plan), `mt2_1` / `mt2_batch4`
//! (2 matmul threads), `int8_1` (the shared QDQ int8 file), `nnef1` (ONNX -> NNEF -> reloaded),
//! `nhwc1` (tract's `conv_nhwc` transform before optimisation, driven directly), `f16_1`
//! (f32_to_f16).

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::time::Instant;

use mapdelta_classify::{Classifier, ClassifierConfig};
use tract_onnx::prelude::*;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("..")
}

fn fixture(name: &str) -> image::RgbImage {
    let path = workspace().join("tests/fixtures/classify").join(name);
    mapdelta_classify::load_rgb_image(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// On-CPU time of the calling thread in ns (`CLOCK_THREAD_CPUTIME_ID`; the first field of
/// `/proc/thread-self/schedstat` advances in 4 ms ticks on this machine's kernel).
#[allow(unsafe_code)]
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID is supported on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

fn rss_kib() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// The normalised NCHW tensor of `images` (ImageNet mean/std), as the classifier builds it.
fn nchw(images: &[image::RgbImage]) -> Tensor {
    let mean = [0.485f32, 0.456, 0.406];
    let std = [0.229f32, 0.224, 0.225];
    let mut data = vec![0f32; images.len() * 3 * 224 * 224];
    for (slot, img) in data.chunks_exact_mut(3 * 224 * 224).zip(images) {
        for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                slot[c * 224 * 224 + i] = (f32::from(px[c]) / 255.0 - mean[c]) / std[c];
            }
        }
    }
    Tensor::from_shape(&[images.len(), 3, 224, 224], &data).expect("tensor")
}

enum Variant {
    Classifier {
        classifier: Classifier,
        images: Vec<image::RgbImage>,
    },
    Raw {
        state: TypedSimpleState,
        input: Tensor,
    },
}

impl Variant {
    fn run(&mut self) {
        match self {
            Variant::Classifier { classifier, images } => {
                let out = classifier.classify(images).expect("classify");
                std::hint::black_box(out);
            }
            Variant::Raw { state, input } => {
                let out = state.run(tvec!(input.clone().into_tvalue())).expect("run");
                std::hint::black_box(out);
            }
        }
    }
}

fn config(batch_sizes: Vec<usize>, threads: usize) -> ClassifierConfig {
    let mut c = ClassifierConfig::mobilenet_v2(&ClassifierConfig::workspace_models_dir());
    c.batch_sizes = batch_sizes;
    c.threads = threads;
    c
}

fn four() -> Vec<image::RgbImage> {
    [
        "chelsea_ref224.png",
        "coffee_ref224.png",
        "chelsea_crop_ref224.png",
        "coffee_crop_ref224.png",
    ]
    .iter()
    .map(|n| fixture(n))
    .collect()
}

fn op_counts(model: &TypedModel) -> serde_json::Value {
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    for node in &model.nodes {
        *counts.entry(node.op.name().to_string()).or_default() += 1;
    }
    serde_json::json!(counts)
}

/// The model with its input fixed to one 224x224 image, decluttered, then rewritten by tract's
/// model transform `name` (not yet optimised).
fn transformed(model_path: &Path, name: &str) -> TypedModel {
    let mut typed = tract_onnx::onnx()
        .model_for_path(model_path)
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, 224, 224]).into()))
        .and_then(|m| m.into_typed())
        .and_then(|m| m.into_decluttered())
        .expect("declutter");
    tract_onnx::tract_core::transform::get_transform(name)
        .expect("transform lookup")
        .unwrap_or_else(|| panic!("tract has no transform {name}"))
        .transform(&mut typed)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    typed
}

fn raw_variant(name: &str) -> (Variant, f64, serde_json::Value) {
    let model_path = workspace().join("models/mobilenet_v2_imagenet1k_v1.onnx");
    let one = vec![fixture("chelsea_ref224.png")];
    let start = Instant::now();
    let (typed, input) = match name {
        "fixed1raw" => {
            let typed = tract_onnx::onnx()
                .model_for_path(&model_path)
                .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, 224, 224]).into()))
                .and_then(|m| m.into_optimized())
                .expect("fixed optimise");
            (typed, nchw(&one))
        }
        "symbolic1" => {
            let typed = tract_onnx::onnx()
                .model_for_path(&model_path)
                .and_then(|m| m.into_optimized())
                .expect("symbolic optimise");
            (typed, nchw(&one))
        }
        "nnef1" => {
            // ONNX -> decluttered typed -> NNEF tar in memory -> reload -> optimise.
            let decluttered = tract_onnx::onnx()
                .model_for_path(&model_path)
                .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, 224, 224]).into()))
                .and_then(|m| m.into_typed())
                .and_then(|m| m.into_decluttered())
                .expect("declutter");
            let nnef = tract_onnx::WithOnnx::with_onnx(tract_nnef::nnef());
            let mut buffer = Vec::new();
            nnef.write_to_tar(&decluttered, &mut buffer)
                .expect("write nnef");
            let reload_start = Instant::now();
            let typed = nnef
                .model_for_read(&mut std::io::Cursor::new(&buffer))
                .and_then(|m| m.into_optimized())
                .expect("reload nnef");
            eprintln!(
                "nnef: {} bytes, reload+optimise {:.1} ms",
                buffer.len(),
                reload_start.elapsed().as_secs_f64() * 1e3
            );
            (typed, nchw(&one))
        }
        "nhwc1" => {
            // Every Conv rewritten channel-last (depthwise convs become `DepthWise` on NHWC).
            let typed = transformed(&model_path, "conv_nhwc")
                .into_optimized()
                .expect("optimise nhwc");
            (typed, nchw(&one))
        }
        "f16_1" => {
            let typed = transformed(&model_path, "f32_to_f16")
                .into_optimized()
                .expect("optimise f16");
            let input = nchw(&one).cast_to::<f16>().expect("cast").into_owned();
            (typed, input)
        }
        "int8_1" => {
            let typed =
                tract_onnx::onnx()
                    .model_for_path(
                        "/work/shared/models/mobilenet_v2/mobilenet_v2_imagenet1k_v1_int8.onnx",
                    )
                    .or_else(|_| {
                        tract_onnx::onnx().model_for_path(workspace().join(
                            "../shared/models/mobilenet_v2/mobilenet_v2_imagenet1k_v1_int8.onnx",
                        ))
                    })
                    .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, 224, 224]).into()))
                    .and_then(|m| m.into_optimized())
                    .expect("int8 optimise");
            (typed, nchw(&one))
        }
        other => panic!("unknown raw variant {other}"),
    };
    let ops = op_counts(&typed);
    let plan = typed
        .into_runnable_with_options(&RunOptions::default())
        .expect("plan");
    let state = plan.spawn().expect("spawn");
    (
        Variant::Raw { state, input },
        start.elapsed().as_secs_f64() * 1e3,
        ops,
    )
}

fn load_variant(name: &str) -> (Variant, f64, serde_json::Value) {
    let classifier_variant =
        |batch_sizes: Vec<usize>, threads: usize, images: Vec<image::RgbImage>| {
            let classifier = Classifier::load(config(batch_sizes, threads)).expect("load");
            let ms = classifier.load_report().load_duration.as_secs_f64() * 1e3;
            (
                Variant::Classifier { classifier, images },
                ms,
                serde_json::Value::Null,
            )
        };
    match name {
        "fixed1" => classifier_variant(vec![1], 1, vec![fixture("chelsea_ref224.png")]),
        "fixed1x4" => classifier_variant(vec![1], 1, four()),
        "batch4" => classifier_variant(vec![4, 1], 1, four()),
        "mt2_1" => classifier_variant(vec![1], 2, vec![fixture("chelsea_ref224.png")]),
        "mt2_batch4" => classifier_variant(vec![4, 1], 2, four()),
        other => raw_variant(other),
    }
}

const VARIANTS: &[&str] = &[
    "fixed1",
    "fixed1raw",
    "symbolic1",
    "fixed1x4",
    "batch4",
    "mt2_1",
    "mt2_batch4",
    "int8_1",
    "nnef1",
    "nhwc1",
    "f16_1",
];

fn serve(selected: &[String]) {
    let mut variants = std::collections::BTreeMap::new();
    let mut loads = serde_json::Map::new();
    let names: Vec<String> = if selected.is_empty() {
        VARIANTS.iter().map(|s| s.to_string()).collect()
    } else {
        selected.to_vec()
    };
    for name in &names {
        let result = std::panic::catch_unwind(|| load_variant(name));
        match result {
            Ok((variant, ms, ops)) => {
                loads.insert(name.clone(), serde_json::json!({"load_ms": ms, "ops": ops}));
                variants.insert(name.clone(), variant);
            }
            Err(_) => {
                loads.insert(
                    name.clone(),
                    serde_json::json!({"error": "failed to load, see stderr"}),
                );
            }
        }
    }
    // Load + optimise of the shipped config, 5 times.
    let mut load_ms: Vec<f64> = (0..5)
        .map(|_| {
            let c = Classifier::load(config(vec![1], 1)).expect("load");
            c.load_report().load_duration.as_secs_f64() * 1e3
        })
        .collect();
    load_ms.sort_by(f64::total_cmp);
    println!(
        "{}",
        serde_json::json!({"ready": loads, "load_fixed1_ms_sorted": load_ms})
    );
    let stdin = std::io::stdin();
    for line in stdin.lock().lines() {
        let line = line.expect("stdin");
        let parts: Vec<&str> = line.split_whitespace().collect();
        match parts.as_slice() {
            ["round", name, warmup, runs] => {
                let warmup: usize = warmup.parse().expect("warmup");
                let runs: usize = runs.parse().expect("runs");
                let Some(v) = variants.get_mut(*name) else {
                    println!(
                        "{}",
                        serde_json::json!({"error": format!("no variant {name}")})
                    );
                    continue;
                };
                for _ in 0..warmup {
                    v.run();
                }
                let mut wall = Vec::with_capacity(runs);
                let mut cpu = Vec::with_capacity(runs);
                for _ in 0..runs {
                    let (t0, c0) = (Instant::now(), thread_cpu_ns());
                    v.run();
                    cpu.push((thread_cpu_ns() - c0) as f64 / 1e6);
                    wall.push(t0.elapsed().as_secs_f64() * 1e3);
                }
                println!(
                    "{}",
                    serde_json::json!({"variant": name, "wall_ms": wall, "cpu_ms": cpu})
                );
            }
            ["quit"] => break,
            _ => println!(
                "{}",
                serde_json::json!({"error": format!("bad command {line:?}")})
            ),
        }
    }
}

fn memory(name: &str) {
    let before = rss_kib();
    let (mut variant, ms, _) = load_variant(name);
    let loaded = rss_kib();
    variant.run();
    let after_run = rss_kib();
    println!(
        "{}",
        serde_json::json!({
            "variant": name, "load_ms": ms,
            "rss_before_kib": before.0, "rss_loaded_kib": loaded.0, "hwm_loaded_kib": loaded.1,
            "rss_after_first_run_kib": after_run.0, "hwm_after_first_run_kib": after_run.1,
        })
    );
}

/// Per op type: wall time summed over `runs` runs of a raw variant (after 5 warm-up runs),
/// printed as one JSON line of milliseconds per run and shares of the whole run (read it on an
/// idle machine; reading the thread's CPU clock per node would cost more than small nodes).
fn profile(name: &str, runs: usize) {
    let (variant, _, _) = load_variant(name);
    let Variant::Raw { mut state, input } = variant else {
        eprintln!("profile needs a raw variant (fixed1raw, nhwc1, nnef1, ...)");
        return;
    };
    for _ in 0..5 {
        std::hint::black_box(
            state
                .run(tvec!(input.clone().into_tvalue()))
                .expect("warm-up"),
        );
    }
    let mut per_op = std::collections::BTreeMap::<String, u64>::new();
    let total_start = Instant::now();
    for _ in 0..runs {
        let out = state
            .run_plan_with_eval(
                tvec!(input.clone().into_tvalue()),
                |ctx, op_state, node, inputs| {
                    let start = Instant::now();
                    let result = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                    *per_op.entry(node.op.name().to_string()).or_default() +=
                        start.elapsed().as_nanos() as u64;
                    result
                },
            )
            .expect("profiled run");
        std::hint::black_box(out);
    }
    let total = total_start.elapsed().as_nanos() as f64;
    let table: serde_json::Map<String, serde_json::Value> = per_op
        .iter()
        .map(|(op, ns)| {
            let ms = *ns as f64 / runs as f64 / 1e6;
            (
                op.clone(),
                serde_json::json!({"ms": (ms * 1000.0).round() / 1000.0,
                    "share": (*ns as f64 / total * 1000.0).round() / 1000.0}),
            )
        })
        .collect();
    println!(
        "{}",
        serde_json::json!({"variant": name, "runs": runs,
            "ms_per_run": total / runs as f64 / 1e6, "ops": table})
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("serve") => serve(&args[1..]),
        Some("memory") => memory(args.get(1).map(String::as_str).unwrap_or("fixed1")),
        Some("profile") => profile(
            args.get(1).map(String::as_str).unwrap_or("fixed1raw"),
            args.get(2).and_then(|r| r.parse().ok()).unwrap_or(50),
        ),
        _ => eprintln!(
            "usage: bench_classify serve [VARIANT...] | memory VARIANT | profile VARIANT [RUNS]"
        ),
    }
}
