//! Times `sift_features::sift` on one grey image: `sift-features-peer IMAGE REPS` prints one JSON
//! line (features, median wall and process CPU seconds, peak RSS). The crate has no thread
//! setting; it runs its own code on the calling thread.

use std::time::Instant;

fn process_cpu_s() -> f64 {
    // utime + stime of this process, in clock ticks (fields 14 and 15 of /proc/self/stat).
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kib| kib / 1024.0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (Some(path), Some(reps)) = (args.get(1), args.get(2).and_then(|r| r.parse::<usize>().ok()))
    else {
        eprintln!("usage: sift-features-peer IMAGE REPS");
        std::process::exit(2);
    };
    let img = match image::open(path) {
        Ok(i) => i.to_luma8(),
        Err(e) => {
            eprintln!("{path}: {e}");
            std::process::exit(1);
        }
    };
    let (mut wall, mut cpu, mut features) = (Vec::new(), Vec::new(), 0);
    for _ in 0..reps.max(1) {
        let (t, c) = (Instant::now(), process_cpu_s());
        let result = sift_features::sift(&img, None);
        wall.push(t.elapsed().as_secs_f64());
        cpu.push(process_cpu_s() - c);
        features = result.keypoints.len();
    }
    wall.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    println!(
        "{{\"impl\": \"sift-features 0.1.0\", \"width\": {}, \"height\": {}, \"features\": {features}, \"median_s\": {}, \"min_s\": {}, \"cpu_s\": {}, \"peak_rss_mib\": {}}}",
        img.width(),
        img.height(),
        wall[wall.len() / 2],
        wall[0],
        cpu[cpu.len() / 2],
        peak_rss_mib()
    );
}
