//! Times feature extraction on one image and prints one JSON line.
//!
//! `bench_sift IMAGE [--threads N] [--reps N] [--width W --height H] [--max-features N]`
//!
//! `--width/--height` resize the decoded image first (e.g. 3840x2160 from a 1280x720 frame).
//! The reported peak memory is the process's `VmHWM` (Linux); `digest` is an FNV-1a hash of
//! every keypoint, descriptor byte and response of the last run (equal digests = identical
//! output, e.g. before and after a speed change); `simd` is the compiled copy of the hot loops
//! in use (`avx2+fma` or `baseline`).

use std::path::Path;
use std::time::Instant;

use mapdelta_sift::{Extractor, GreyImage, SiftOptions};

fn vm_hwm_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// User + system CPU time of the whole process (all threads), seconds (`/proc/self/stat`,
/// clock ticks of 10 ms).
fn cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // fields after the parenthesised command name; utime and stime are fields 14 and 15
    let rest = s.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// FNV-1a 64 over the bit patterns of all keypoints, descriptors and responses.
fn digest(f: &mapdelta_sift::Features) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for ((k, d), r) in f.keypoints.iter().zip(&f.descriptors).zip(&f.responses) {
        for v in [k.x_px, k.y_px, k.scale_px, k.orientation_rad, *r] {
            eat(&v.to_bits().to_le_bytes());
        }
        eat(d);
    }
    h
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().ok_or("usage: bench_sift IMAGE [options]")?;
    let get = |name: &str| -> Option<usize> {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
    };
    let threads = get("--threads").unwrap_or(1);
    let reps = get("--reps").unwrap_or(3).max(1);
    let mut img = GreyImage::open(Path::new(path)).map_err(|e| e.to_string())?;
    if let (Some(w), Some(h)) = (get("--width"), get("--height")) {
        img = img.resize(w, h);
    }
    let opts = SiftOptions {
        num_threads: threads,
        max_image_size: img.width().max(img.height()).max(1),
        max_num_features: get("--max-features").unwrap_or(1 << 30),
        ..SiftOptions::default()
    };
    let mut ex = Extractor::new(opts).map_err(|e| e.to_string())?;
    let mut times = Vec::new();
    let mut cpu = Vec::new();
    let mut n = 0;
    let mut hash = 0;
    for _ in 0..reps {
        let c = cpu_s();
        let t = Instant::now();
        let f = ex.extract(&img).map_err(|e| e.to_string())?;
        times.push(t.elapsed().as_secs_f64());
        cpu.push(cpu_s() - c);
        n = f.len();
        hash = digest(&f);
    }
    times.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    println!(
        "{{\"impl\":\"mapdelta-sift\",\"simd\":\"{}\",\"width\":{},\"height\":{},\"threads\":{},\"features\":{},\"digest\":\"{:016x}\",\"median_s\":{:.4},\"min_s\":{:.4},\"cpu_s\":{:.3},\"peak_rss_mib\":{:.1}}}",
        ex.simd_path(),
        img.width(),
        img.height(),
        threads,
        n,
        hash,
        times[times.len() / 2],
        times[0],
        cpu[cpu.len() / 2],
        vm_hwm_kib().unwrap_or(0) as f64 / 1024.0
    );
    Ok(())
}
