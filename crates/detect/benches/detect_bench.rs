//! Detection-core benchmark (run by `scripts/bench/bench_detect.py`, which adds the OpenCV FLANN
//! side on the same data).
//!
//! `cargo bench -p mapdelta-detect --bench detect_bench -- OUT_DIR [REPS [SCENARIO]]` (SCENARIO:
//! one of the names below; default all)
//!
//! Writes to OUT_DIR, per scenario `<name>`: `<name>_map.u8` (N x 128 map descriptors),
//! `<name>_feat.u8` (M x 128 frame descriptors), `<name>_truth.i32` (M: true map index or -1),
//! `<name>_directed.i32` (M: map index directed search matched, or -1), and `results.json`
//! with timings. Scenarios:
//! * `synthetic50k`: 50,000 map points all in view of a 1280x720 camera (worst case), real
//!   SIFT descriptors from the fixture database (track medoids first, then untriangulated
//!   keypoints); 10,000 frame features: 6,000 re-observations of map points (pixel noise
//!   0.7 px, descriptor noise uniform ±20) and 4,000 new ones; the reported pose is off by a
//!   CDGNSS-like 2 cm per axis / 0.2° per axis.
//! * `chimney_<id>`: fixture mapping image `<id>`'s COLMAP features against the map rebuilt
//!   without that image (leave-one-out), pose with the same CDGNSS-like error; truth is the
//!   image's track assignment.
//!
//! Timings are single-threaded, median over REPS runs (default 21), as wall clock and as the
//! thread's CPU time (the machine is shared; CPU time is what the drone's core would spend).
//!
//! `DETECT_BENCH_PROFILE=projection|first|refinement|reprojection|second|regions|chain` spins on
//! one stage of the first scenario run (for `perf record`) and stops with an error.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use mapdelta_change::{change_regions, RegionConfig};
use mapdelta_colmap::{read_model, Database, Reconstruction};
use mapdelta_detect::distance::{best_two_with, distance_sq_with, Kernel};
use mapdelta_detect::frame::{detect_frame, FirstPassPlan, FrameConfig, FrameDetector};
use mapdelta_detect::matching::{directed_match, MatchConfig};
use mapdelta_detect::projection::{
    project_map_in_windows, project_map_with_covariance, reproject, PoseCovariance,
    PoseUncertainty, ProjectedPoint, ProjectionConfig,
};
use mapdelta_detect::refine::{perturb_left, refine_pose, CamFromWorld, Correspondence};
use mapdelta_detect::testing::directed_match_reference;
use mapdelta_detect::{Descriptor, FrameFeatures, Keypoint, Stage};
use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::build::visibility_from_centers;
use mapdelta_map::{encode_map_to_bytes, AlignedBytes, Map, MapInput, WriteOptions};
use nalgebra::{UnitQuaternion, Vector2, Vector3, Vector6};

type BoxError = Box<dyn std::error::Error>;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * self.uniform()).cos()
    }
    fn noisy(&mut self, d: &Descriptor, amp: i32) -> Descriptor {
        std::array::from_fn(|k| {
            let n = (self.next() % (2 * amp as u64 + 1)) as i32 - amp;
            (i32::from(d[k]) + n).clamp(0, 255) as u8
        })
    }
}

/// CPU time of the calling thread, microseconds (robust against other processes on a shared
/// machine, unlike wall-clock time).
#[allow(unsafe_code)]
fn thread_cpu_us() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID is supported on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e6 + ts.tv_nsec as f64 / 1e3
}

/// Runs `f` `reps` times; returns the last result and the median wall and CPU microseconds.
fn timed<T>(
    reps: usize,
    mut f: impl FnMut() -> Result<T, BoxError>,
) -> Result<(T, f64, f64), BoxError> {
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    let mut last = None;
    for _ in 0..reps.max(1) {
        let c0 = thread_cpu_us();
        let t0 = Instant::now();
        let r = f()?;
        wall.push(t0.elapsed().as_secs_f64() * 1e6);
        cpu.push(thread_cpu_us() - c0);
        last = Some(r);
    }
    Ok((last.ok_or("no reps")?, median_us(wall), median_us(cpu)))
}

fn median_us(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

fn cdgnss_error(pose: &CamFromWorld, rng: &mut Rng) -> CamFromWorld {
    let dc = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
    let a = 0.2f64.to_radians();
    let dt = -(pose.rotation * dc);
    let xi = Vector6::new(
        dt.x,
        dt.y,
        dt.z,
        rng.normal() * a,
        rng.normal() * a,
        rng.normal() * a,
    );
    perturb_left(pose, &xi)
}

fn write_u8(path: &Path, rows: &[Descriptor]) -> Result<(), BoxError> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for r in rows {
        f.write_all(r)?;
    }
    Ok(())
}

fn write_i32(path: &Path, v: &[i32]) -> Result<(), BoxError> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for x in v {
        f.write_all(&x.to_le_bytes())?;
    }
    Ok(())
}

fn fixture_camera(recon: &Reconstruction) -> Result<Camera, BoxError> {
    let cam = recon.cameras.values().next().ok_or("no camera")?;
    Ok(Camera::new(
        CameraModel::from_colmap_id(cam.model_id)?,
        u32::try_from(cam.width_px)?,
        u32::try_from(cam.height_px)?,
        cam.params.clone(),
    )?)
}

fn origin() -> Geodetic {
    Geodetic {
        lat_deg: 30.2862,
        lon_deg: -97.7365,
        h_ellipsoid_m: 180.0,
    }
}

fn build(input: &MapInput) -> Result<Map<AlignedBytes>, BoxError> {
    let (bytes, _) = encode_map_to_bytes(input, &WriteOptions::default())?;
    Ok(Map::from_bytes(bytes)?)
}

struct Scenario {
    name: String,
    map: Map<AlignedBytes>,
    camera: Camera,
    truth_pose: CamFromWorld,
    reported: CamFromWorld,
    features: FrameFeatures,
    /// True map index per feature, -1 for none.
    truth: Vec<i32>,
}

/// Real descriptors: track medoids of the fixture map, then untriangulated keypoints.
fn real_descriptor_pool(
    recon: &Reconstruction,
    db: &Database,
    medoids: &[Descriptor],
) -> Result<Vec<Descriptor>, BoxError> {
    let mut pool = medoids.to_vec();
    for img in recon.images.values() {
        let d = db.descriptors(img.image_id)?;
        for (p2, desc) in img.points2d.iter().zip(&d.data) {
            if p2.point3d_id.is_none() {
                pool.push(*desc);
            }
        }
    }
    Ok(pool)
}

fn synthetic(pool: &[Descriptor], camera: &Camera) -> Result<Scenario, BoxError> {
    const N_MAP: usize = 50_000;
    const N_REOBS: usize = 6_000;
    const N_NEW: usize = 4_000;
    if pool.len() < N_MAP + N_NEW {
        return Err(format!("descriptor pool too small: {}", pool.len()).into());
    }
    let mut rng = Rng(2026);
    // Camera at the ENU origin, 1.5 m up, looking north: cam z = +y, x = +x, y = -z.
    let r_wc = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(
        nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0),
    ));
    let center = Vector3::new(0.0, 0.0, 1.5);
    let r_cw = r_wc.inverse();
    let truth_pose = CamFromWorld::new(r_cw, -(r_cw * center));
    let (w, h) = (f64::from(camera.width_px()), f64::from(camera.height_px()));
    let mut positions = Vec::with_capacity(N_MAP);
    let mut visibility = Vec::with_capacity(N_MAP);
    let mut pixels = Vec::with_capacity(N_MAP);
    for _ in 0..N_MAP {
        let px = Vector2::new(rng.uniform() * w, rng.uniform() * h);
        let ray = camera.unproject(&px).ok_or("unproject")?;
        let depth = 3.0 + 5.0 * rng.uniform();
        let pw = truth_pose.inverse().transform_point(&(ray * depth));
        positions.push([pw.x as f32, pw.y as f32, pw.z as f32]);
        // Seen from the true camera and two mapping cameras 0.5 m to either side.
        let cams = [
            center,
            center + Vector3::new(0.5, -0.2, 0.1),
            center + Vector3::new(-0.5, -0.2, 0.0),
        ];
        visibility.push(visibility_from_centers(&pw, &cams, 0.5, 3));
        pixels.push(px);
    }
    // Map descriptors: distinct real descriptors (ordered as points; the map reorders them).
    let descriptors: Vec<Descriptor> = pool[..N_MAP].to_vec();
    let input = MapInput {
        origin: origin(),
        cameras: vec![mapdelta_map::synth::synthetic_camera()],
        positions_enu_m: positions,
        descriptors: descriptors.clone(),
        visibility,
        point_ids: (1..=N_MAP as u64).collect(),
    };
    let map = build(&input)?;
    // Map index of each input point, through its COLMAP id.
    let index_of: HashMap<u64, i32> = map
        .point_ids()
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as i32))
        .collect();
    let mut features = FrameFeatures::default();
    let mut truth = Vec::new();
    let mut chosen = std::collections::HashSet::new();
    while chosen.len() < N_REOBS {
        chosen.insert((rng.next() % N_MAP as u64) as usize);
    }
    let mut chosen: Vec<usize> = chosen.into_iter().collect();
    chosen.sort_unstable();
    for &i in &chosen {
        let px = pixels[i];
        features.keypoints.push(Keypoint {
            x_px: (px.x + rng.normal() * 0.7) as f32,
            y_px: (px.y + rng.normal() * 0.7) as f32,
            scale_px: 2.0,
            orientation_rad: 0.0,
        });
        features.descriptors.push(rng.noisy(&descriptors[i], 20));
        truth.push(*index_of.get(&(i as u64 + 1)).ok_or("id")?);
    }
    for k in 0..N_NEW {
        features.keypoints.push(Keypoint {
            x_px: (rng.uniform() * w) as f32,
            y_px: (rng.uniform() * h) as f32,
            scale_px: 2.0,
            orientation_rad: 0.0,
        });
        features.descriptors.push(rng.noisy(&pool[N_MAP + k], 20));
        truth.push(-1);
    }
    let reported = cdgnss_error(&truth_pose, &mut rng);
    Ok(Scenario {
        name: "synthetic50k".into(),
        map,
        camera: camera.clone(),
        truth_pose,
        reported,
        features,
        truth,
    })
}

fn chimney(
    recon: &Reconstruction,
    db: &Database,
    camera: &Camera,
    image_id: u32,
) -> Result<Scenario, BoxError> {
    let mut r = recon.clone();
    r.images.remove(&image_id);
    let mut dropped = Vec::new();
    for (id, p) in r.points3d.iter_mut() {
        p.track.retain(|t| t.image_id != image_id);
        if p.track.len() < 2 {
            dropped.push(*id);
        }
    }
    for id in &dropped {
        r.points3d.remove(id);
    }
    for img in r.images.values_mut() {
        for p2 in img.points2d.iter_mut() {
            if p2
                .point3d_id
                .is_some_and(|id| !r.points3d.contains_key(&id))
            {
                p2.point3d_id = None;
            }
        }
    }
    let input = mapdelta_map::build::build_map_input(
        &r,
        origin(),
        |id| db.descriptors(id).map(|d| d.data),
        &mut |_, _, _| {},
    )?;
    let map = build(&input)?;
    let index_of: HashMap<u64, i32> = map
        .point_ids()
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as i32))
        .collect();
    let img = recon.images.get(&image_id).ok_or("image")?;
    let kps = db.keypoints(image_id)?;
    let descs = db.descriptors(image_id)?;
    let mut features = FrameFeatures::default();
    let mut truth = Vec::new();
    for i in 0..kps.len() {
        let xy = kps.xy(i).ok_or("xy")?;
        features.keypoints.push(Keypoint {
            x_px: xy[0],
            y_px: xy[1],
            scale_px: kps.scale(i).unwrap_or(1.0),
            orientation_rad: kps.orientation_rad(i).unwrap_or(0.0),
        });
        truth.push(
            img.points2d
                .get(i)
                .and_then(|p| p.point3d_id)
                .and_then(|id| index_of.get(&id).copied())
                .unwrap_or(-1),
        );
    }
    features.descriptors = descs.data;
    let truth_pose =
        CamFromWorld::from_wxyz_translation(img.q_cam_from_world_wxyz, img.t_cam_from_world_m)?;
    let mut rng = Rng(u64::from(image_id));
    let reported = cdgnss_error(&truth_pose, &mut rng);
    Ok(Scenario {
        name: format!("chimney_{image_id}"),
        map,
        camera: camera.clone(),
        truth_pose,
        reported,
        features,
        truth,
    })
}

fn run(s: &Scenario, out: &Path, reps: usize) -> Result<serde_json::Value, BoxError> {
    let cfg = FrameConfig::default();
    // The chain as the pipeline runs it: detection, then the change regions (mapdelta-change).
    let regions_cfg = RegionConfig::default();
    let dims = (s.camera.width_px(), s.camera.height_px());
    let unc = PoseUncertainty::CDGNSS;
    // Warm-up and the result that is scored.
    let det = detect_frame(&s.map, &s.camera, &s.reported, &unc, &s.features, &cfg)?;
    let mut t_proj = Vec::new();
    let mut t_match = Vec::new();
    let mut t_refine = Vec::new();
    let mut t_second = Vec::new();
    let mut t_regions = Vec::new();
    let mut t_total = Vec::new();
    for _ in 0..reps {
        let d = detect_frame(&s.map, &s.camera, &s.reported, &unc, &s.features, &cfg)?;
        let stage_us = |s: Stage| d.timings.get(s).unwrap_or(0) as f64;
        t_proj.push(stage_us(Stage::Project));
        t_match.push(stage_us(Stage::Match));
        t_refine.push(stage_us(Stage::Refine));
        t_second.push(stage_us(Stage::SecondPass));
        let t = Instant::now();
        let regions = change_regions(
            &s.features,
            &d.projection.points,
            &d.matches,
            dims,
            &regions_cfg,
        )?;
        std::hint::black_box(regions);
        let regions_us = t.elapsed().as_secs_f64() * 1e6;
        t_regions.push(regions_us);
        t_total.push(d.total_us as f64 + regions_us);
    }
    // Stages alone, wall and thread-CPU time.
    let cov = PoseCovariance::from_uncertainty(&unc, &s.reported.rotation_matrix())?;
    let (proj, proj_wall, proj_cpu) = timed(reps, || {
        Ok(project_map_with_covariance(
            &s.map,
            &s.camera,
            &s.reported,
            &cov,
            &cfg.projection,
        )?)
    })?;
    let (first, match_wall, match_cpu) = timed(reps, || {
        Ok(directed_match(
            &proj.points,
            s.map.descriptors(),
            &s.features,
            &MatchConfig::default(),
        )?)
    })?;
    let (_, regions_wall, regions_cpu) = timed(reps, || {
        Ok(change_regions(
            &s.features,
            &proj.points,
            &first,
            (s.camera.width_px(), s.camera.height_px()),
            &regions_cfg,
        )?)
    })?;
    // The chain as the service runs it (one detector, its scratch space kept from frame to
    // frame), and with fresh scratch space each time (`detect_frame`).
    let mut detector = FrameDetector::new();
    let mut chain = || detector.detect(&s.map, &s.camera, &s.reported, &unc, &s.features, &cfg);
    let (_, chain_wall, chain_cpu) = timed(reps, || Ok(chain()?))?;
    let (_, fresh_wall, fresh_cpu) = timed(reps, || {
        Ok(detect_frame(
            &s.map,
            &s.camera,
            &s.reported,
            &unc,
            &s.features,
            &cfg,
        )?)
    })?;
    // The chain's stages one by one (same code path as detect_frame), thread-CPU time.
    let plan =
        FirstPassPlan::for_frame(&s.camera, &s.features, &cfg).ok_or("no first-pass plan")?;
    let sub = plan.select(&s.features);
    let project_windowed = || {
        project_map_in_windows(
            &s.map,
            &s.camera,
            &s.reported,
            &cov,
            &cfg.projection,
            &plan.searched_px,
        )
    };
    let (proj_w, projw_wall, projw_cpu) = timed(reps, || Ok(project_windowed()?))?;
    let searched: Vec<ProjectedPoint> = proj_w.with_radius();
    let (sub_matches, sub_wall, sub_cpu) = timed(reps, || {
        Ok(directed_match(
            &searched,
            s.map.descriptors(),
            &sub,
            &cfg.matching,
        )?)
    })?;
    let corr: Vec<Correspondence> = sub_matches
        .matches
        .iter()
        .map(|m| {
            let p = s.map.positions_enu_m()[m.map_index as usize];
            let k = sub.keypoints[m.feature_index as usize];
            Correspondence {
                point_in_world: Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])),
                pixel_px: Vector2::new(f64::from(k.x_px), f64::from(k.y_px)),
            }
        })
        .collect();
    let (refined, refine_wall, refine_cpu) = timed(reps, || {
        Ok(refine_pose(&s.camera, &s.reported, &corr, &cfg.refine)?)
    })?;
    let rcov = refined.covariance.ok_or("no covariance")?;
    let scaled = PoseCovariance {
        cov: rcov.cov * cfg.second_pass_covariance_scale,
    };
    let second_cfg = ProjectionConfig {
        radius: cfg.second_pass_radius,
        ..cfg.projection.clone()
    };
    let reproject_refined = || {
        reproject(
            &proj_w,
            &s.map,
            &s.camera,
            &refined.pose,
            &scaled,
            &second_cfg,
        )
    };
    let (proj2, reproj_wall, reproj_cpu) = timed(reps, || Ok(reproject_refined()?))?;
    if let Ok(stage) = std::env::var("DETECT_BENCH_PROFILE") {
        // Profiling aid (`perf record`): spin on one chain stage, then stop.
        let final_matches = if stage == "regions" {
            Some(directed_match(
                &proj2.points,
                s.map.descriptors(),
                &s.features,
                &cfg.matching,
            )?)
        } else {
            None
        };
        for _ in 0..300 {
            match stage.as_str() {
                "projection" => drop(std::hint::black_box(project_windowed()?)),
                "first" => drop(std::hint::black_box(directed_match(
                    &searched,
                    s.map.descriptors(),
                    &sub,
                    &cfg.matching,
                )?)),
                "refinement" => drop(std::hint::black_box(refine_pose(
                    &s.camera,
                    &s.reported,
                    &corr,
                    &cfg.refine,
                )?)),
                "reprojection" => drop(std::hint::black_box(reproject_refined()?)),
                "chain" => drop(std::hint::black_box(chain()?)),
                "second" => drop(std::hint::black_box(directed_match(
                    &proj2.points,
                    s.map.descriptors(),
                    &s.features,
                    &cfg.matching,
                )?)),
                "regions" => {
                    if let Some(m) = &final_matches {
                        drop(std::hint::black_box(change_regions(
                            &s.features,
                            &proj2.points,
                            m,
                            (s.camera.width_px(), s.camera.height_px()),
                            &regions_cfg,
                        )?))
                    }
                }
                other => return Err(format!("DETECT_BENCH_PROFILE={other}: expected projection, first, refinement, reprojection, second, regions or chain").into()),
            }
        }
        return Err("profiling run".into());
    }
    let (second, match2_wall, match2_cpu) = timed(reps, || {
        Ok(directed_match(
            &proj2.points,
            s.map.descriptors(),
            &s.features,
            &cfg.matching,
        )?)
    })?;
    // The straightforward implementation on the same two passes: same result, and its time.
    let (sub_ref, sub_ref_wall, sub_ref_cpu) = timed(reps, || {
        Ok(directed_match_reference(
            &searched,
            s.map.descriptors(),
            &sub,
            &cfg.matching,
        )?)
    })?;
    let (second_ref, match2_ref_wall, match2_ref_cpu) = timed(reps, || {
        Ok(directed_match_reference(
            &proj2.points,
            s.map.descriptors(),
            &s.features,
            &cfg.matching,
        )?)
    })?;
    if sub_ref != sub_matches || second_ref != second {
        return Err(format!("{}: optimised matching differs from the reference", s.name).into());
    }
    // The planned first pass (points near the windows) pairs exactly as a pass over every point.
    let pairs = |points: &[ProjectedPoint], r: &mapdelta_detect::matching::MatchResult| {
        r.matches
            .iter()
            .map(|m| {
                (
                    m.feature_index,
                    points[m.projected_index as usize].map_index,
                )
            })
            .collect::<Vec<_>>()
    };
    let every = directed_match(&proj.points, s.map.descriptors(), &sub, &cfg.matching)?;
    if pairs(&searched, &sub_matches) != pairs(&proj.points, &every) {
        return Err(format!("{}: the planned first pass differs from a full one", s.name).into());
    }
    let (_, regions2_wall, regions2_cpu) = timed(reps, || {
        Ok(change_regions(
            &s.features,
            &proj2.points,
            &second,
            (s.camera.width_px(), s.camera.height_px()),
            &regions_cfg,
        )?)
    })?;
    let stages = serde_json::json!({
        "projection": {"wall": projw_wall, "cpu": projw_cpu, "with_radius": searched.len()},
        "first_match_subset": {"wall": sub_wall, "cpu": sub_cpu, "features": sub.len(), "distances": sub_matches.stats.distances_computed},
        "refinement": {"wall": refine_wall, "cpu": refine_cpu},
        "reprojection": {"wall": reproj_wall, "cpu": reproj_cpu},
        "second_match": {"wall": match2_wall, "cpu": match2_cpu, "distances": second.stats.distances_computed},
        "regions": {"wall": regions2_wall, "cpu": regions2_cpu},
        "first_match_subset_reference": {"wall": sub_ref_wall, "cpu": sub_ref_cpu, "equal": true},
        "second_match_reference": {"wall": match2_ref_wall, "cpu": match2_ref_cpu, "equal": true},
    });
    let mut directed = vec![-1i32; s.features.len()];
    for m in &det.matches.matches {
        if let Some(d) = directed.get_mut(m.feature_index as usize) {
            *d = m.map_index as i32;
        }
    }
    let mut directed_first = vec![-1i32; s.features.len()];
    for m in &first.matches {
        if let Some(d) = directed_first.get_mut(m.feature_index as usize) {
            *d = m.map_index as i32;
        }
    }
    write_u8(&out.join(format!("{}_map.u8", s.name)), s.map.descriptors())?;
    write_u8(
        &out.join(format!("{}_feat.u8", s.name)),
        &s.features.descriptors,
    )?;
    write_i32(&out.join(format!("{}_truth.i32", s.name)), &s.truth)?;
    write_i32(&out.join(format!("{}_directed.i32", s.name)), &directed)?;
    write_i32(
        &out.join(format!("{}_directed_first.i32", s.name)),
        &directed_first,
    )?;
    let r = det.refinement.as_ref();
    let dc0 = (s.reported.center_in_a() - s.truth_pose.center_in_a()).norm();
    let dc1 = (det.pose.center_in_a() - s.truth_pose.center_in_a()).norm();
    let da0 = s
        .reported
        .rotation
        .angle_to(&s.truth_pose.rotation)
        .to_degrees();
    let da1 = det
        .pose
        .rotation
        .angle_to(&s.truth_pose.rotation)
        .to_degrees();
    let mean_r = proj
        .points
        .iter()
        .map(|p| f64::from(p.radius_px))
        .sum::<f64>()
        / proj.points.len().max(1) as f64;
    Ok(serde_json::json!({
        "name": s.name,
        "map_points": s.map.len(),
        "features": s.features.len(),
        "projected": proj.points.len(),
        "mean_radius_px_first": mean_r,
        "distances_first": first.stats.distances_computed,
        "matches_first": first.matches.len(),
        "matches_final": det.matches.matches.len(),
        "second_pass": det.second_pass,
        "refine_outcome": r.map(|r| format!("{:?}", r.outcome)),
        "refine_hypotheses": r.map(|r| r.hypotheses),
        "refine_inliers": r.map(|r| r.inliers.len()),
        "first_pass_matches": det.first_pass_matches,
        "pose_error_reported": [dc0, da0],
        "pose_error_final": [dc1, da1],
        "regions": change_regions(&s.features, &det.projection.points, &det.matches, dims, &regions_cfg)?.len(),
        "chain_stages_us": stages,
        "stage_us": {
            "projection": {"wall": proj_wall, "cpu": proj_cpu},
            "matching": {"wall": match_wall, "cpu": match_cpu},
            "regions_first_pass": {"wall": regions_wall, "cpu": regions_cpu},
            "chain": {"wall": chain_wall, "cpu": chain_cpu},
            "chain_fresh": {"wall": fresh_wall, "cpu": fresh_cpu},
        },
        "median_us": {
            "projection": median_us(t_proj),
            "matching": median_us(t_match),
            "refinement": median_us(t_refine),
            "second_pass": median_us(t_second),
            "regions": median_us(t_regions),
            "total": median_us(t_total),
        }
    }))
}

fn kernels(reps: usize) -> serde_json::Value {
    let mut rng = Rng(1);
    let descs: Vec<Descriptor> = (0..4096)
        .map(|_| std::array::from_fn(|_| (rng.next() % 256) as u8))
        .collect();
    let idx: Vec<u32> = (0..4096).collect();
    let mut out = serde_json::Map::new();
    for k in Kernel::available() {
        let mut single = Vec::new();
        let mut batched = Vec::new();
        let mut sink = 0u64;
        for _ in 0..reps {
            let t = Instant::now();
            for (i, d) in descs.iter().enumerate() {
                sink += u64::from(distance_sq_with(k, &descs[(i * 7) % 4096], d));
            }
            single.push(t.elapsed().as_secs_f64() * 1e9 / 4096.0);
            let t = Instant::now();
            for q in descs.iter().take(16) {
                sink += u64::from(best_two_with(k, q, &descs, &idx).best_distance_sq);
            }
            batched.push(t.elapsed().as_secs_f64() * 1e9 / (16.0 * 4096.0));
        }
        std::hint::black_box(sink);
        out.insert(
            format!("{k:?}"),
            serde_json::json!({"ns_per_distance": median_us(single), "ns_per_distance_best_two": median_us(batched)}),
        );
    }
    serde_json::Value::Object(out)
}

fn main() -> Result<(), BoxError> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let out = PathBuf::from(args.first().map_or("target/bench_detect", |s| s.as_str()));
    let reps: usize = args.get(1).map_or(Ok(21), |s| s.parse())?;
    std::fs::create_dir_all(&out)?;
    let dir = fixture();
    let recon = read_model(&dir.join("map/sparse"))?;
    let db = Database::open(&dir.join("map/database.db"))?;
    let camera = fixture_camera(&recon)?;
    let full_input = mapdelta_map::build::build_map_input(
        &recon,
        origin(),
        |id| db.descriptors(id).map(|d| d.data),
        &mut |_, _, _| {},
    )?;
    let pool = real_descriptor_pool(&recon, &db, &full_input.descriptors)?;
    let mut results = Vec::new();
    // A third argument picks one scenario: `synthetic` or `chimney_5|22|41`.
    let only = args.get(2).cloned().unwrap_or_default();
    let mut scenarios = Vec::new();
    if only.is_empty() || only == "synthetic" {
        scenarios.push(synthetic(&pool, &camera)?);
    }
    for id in [5u32, 22, 41] {
        if only.is_empty() || only == format!("chimney_{id}") {
            scenarios.push(chimney(&recon, &db, &camera, id)?);
        }
    }
    if scenarios.is_empty() {
        return Err(format!(
            "unknown scenario {only:?}: synthetic, chimney_5, chimney_22 or chimney_41"
        )
        .into());
    }
    for s in &scenarios {
        let r = run(s, &out, reps)?;
        eprintln!("{r}");
        results.push(r);
    }
    let all = serde_json::json!({
        "kernel": kernels(reps),
        "best_kernel": format!("{:?}", Kernel::best_available()),
        "scenarios": results,
    });
    std::fs::write(
        out.join("results.json"),
        serde_json::to_string_pretty(&all)?,
    )?;
    println!("{}", out.join("results.json").display());
    Ok(())
}
