//! Hostile counts must not turn into huge allocations: a counting global allocator measures
//! the peak heap use while parsing files whose counts were replaced by large values.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use mapdelta_colmap::{
    encode_binary_model, parse_binary_model, Camera, Image, Point2D, Point3D, Reconstruction,
    TrackElement,
};

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every method forwards to the system allocator with the caller's arguments unchanged;
// the counters are only bookkeeping and never affect the returned memory.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: same contract as GlobalAlloc::alloc, passed through.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = CURRENT.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was returned by `alloc`/`realloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) };
        CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Peak heap growth (bytes) while running `f`.
fn peak_during(f: impl FnOnce()) -> usize {
    let base = CURRENT.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    f();
    PEAK.load(Ordering::Relaxed).saturating_sub(base)
}

fn model() -> Reconstruction {
    let mut r = Reconstruction::default();
    r.cameras.insert(
        1,
        Camera {
            camera_id: 1,
            model_id: 0,
            width_px: 64,
            height_px: 48,
            params: vec![50.0, 32.0, 24.0],
        },
    );
    let points2d = (0..200u64)
        .map(|i| Point2D {
            xy_px: [i as f64, 1.0],
            point3d_id: (i < 100).then_some(i),
        })
        .collect();
    r.images.insert(
        1,
        Image {
            image_id: 1,
            q_cam_from_world_wxyz: [1.0, 0.0, 0.0, 0.0],
            t_cam_from_world_m: [0.0; 3],
            camera_id: 1,
            name: "x.jpg".into(),
            points2d,
        },
    );
    let points2d = (0..200u64)
        .map(|i| Point2D {
            xy_px: [1.0, i as f64],
            point3d_id: (i < 100).then_some(i),
        })
        .collect();
    r.images.insert(
        2,
        Image {
            image_id: 2,
            q_cam_from_world_wxyz: [1.0, 0.0, 0.0, 0.0],
            t_cam_from_world_m: [1.0; 3],
            camera_id: 1,
            name: "y.jpg".into(),
            points2d,
        },
    );
    for i in 0..100u32 {
        let track = vec![
            TrackElement {
                image_id: 1,
                point2d_idx: i,
            },
            TrackElement {
                image_id: 2,
                point2d_idx: i,
            },
        ];
        r.points3d.insert(
            i.into(),
            Point3D {
                point3d_id: i.into(),
                xyz_world_m: [0.0, 0.0, 1.0],
                rgb: [0; 3],
                error_px: 0.1,
                track,
            },
        );
    }
    r
}

#[test]
fn hostile_counts_allocate_at_most_a_small_multiple_of_the_input() {
    let b = encode_binary_model(&model()).unwrap();
    let input = b.cameras.len() + b.images.len() + b.points3d.len();
    // The valid model itself: parsed structures are ~1.4x the file bytes.
    let valid = peak_during(|| {
        parse_binary_model(&b.cameras, &b.images, &b.points3d).unwrap();
    });
    assert!(
        valid < 4 * input + 65536,
        "valid parse peak {valid} for {input} input bytes"
    );

    // Offsets of every count: cameras@0, images@0, image 1 num_points2D @ 8+4+56+4+6 = 78,
    // points@0, point 0 track length @ 8+8+24+3+8 = 51.
    let counts: [(usize, usize); 5] = [(0, 0), (1, 0), (1, 78), (2, 0), (2, 51)];
    for (file, offset) in counts {
        for v in [
            u64::MAX,
            u64::MAX / 24,
            1 << 40,
            1 << 32,
            1_000_000,
            100_000,
        ] {
            let mut m = b.clone();
            let bytes = match file {
                0 => &mut m.cameras,
                1 => &mut m.images,
                _ => &mut m.points3d,
            };
            bytes[offset..offset + 8].copy_from_slice(&v.to_le_bytes());
            let peak = peak_during(|| {
                assert!(parse_binary_model(&m.cameras, &m.images, &m.points3d).is_err());
            });
            assert!(
                peak < 4 * input + 65536,
                "file {file} count@{offset} = {v}: peak {peak} bytes for {input} input bytes"
            );
        }
    }
}
