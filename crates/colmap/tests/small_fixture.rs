//! The bundled small fixture `tests/fixtures/colmap/chimney-small` (made by
//! `scripts/vectors/gen_colmap_small_fixture.py`): loads on its own, and is an exact subset of the
//! real chimney model.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::PathBuf;

use mapdelta_colmap::{read_binary_model, read_model, Database};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn small() -> PathBuf {
    root().join("tests/fixtures/colmap/chimney-small")
}

#[test]
fn small_fixture_loads_and_every_track_resolves() {
    let recon = read_model(&small().join("sparse")).unwrap();
    assert_eq!(recon.cameras.len(), 1);
    assert_eq!(recon.images.len(), 6);
    assert_eq!(recon.points3d.len(), 2410);
    assert_eq!(
        recon
            .points3d
            .values()
            .map(|p| p.track.len())
            .sum::<usize>(),
        7135
    );
    assert!(recon.points3d.values().all(|p| p.track.len() >= 2));
    let db = Database::open(&small().join("database.db")).unwrap();
    assert_eq!(db.images().unwrap().len(), 6);
    let td = db.track_descriptors(&recon).unwrap();
    assert_eq!(td.len(), 2410);
    assert_eq!(td.all().len(), 7135);
    for im in recon.images.values() {
        assert_eq!(db.keypoints(im.image_id).unwrap().len(), im.points2d.len());
    }
}

#[test]
fn small_fixture_is_an_exact_subset_of_the_shared_model() {
    let shared = mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let full = read_binary_model(&shared.join("sparse")).unwrap();
    let small_recon = read_binary_model(&small().join("sparse")).unwrap();
    let kept: BTreeSet<u32> = small_recon.images.keys().copied().collect();

    assert!(small_recon.cameras == full.cameras);
    for (id, im) in &small_recon.images {
        let f = &full.images[id];
        assert_eq!(
            (
                &im.name,
                im.camera_id,
                im.q_cam_from_world_wxyz,
                im.t_cam_from_world_m
            ),
            (
                &f.name,
                f.camera_id,
                f.q_cam_from_world_wxyz,
                f.t_cam_from_world_m
            )
        );
        assert_eq!(im.points2d.len(), f.points2d.len());
        for (a, b) in im.points2d.iter().zip(&f.points2d) {
            assert_eq!(a.xy_px, b.xy_px);
            // Either the same point, or dropped because it lost its track.
            match a.point3d_id {
                Some(pid) => assert_eq!(b.point3d_id, Some(pid)),
                None => {
                    if let Some(pid) = b.point3d_id {
                        assert!(!small_recon.points3d.contains_key(&pid));
                    }
                }
            }
        }
    }
    // Every full-model point with >= 2 observations in the kept images is in the small model,
    // with its track restricted in order, and nothing else is.
    let mut expected = 0;
    for (pid, p) in &full.points3d {
        let track: Vec<_> = p
            .track
            .iter()
            .copied()
            .filter(|te| kept.contains(&te.image_id))
            .collect();
        if track.len() < 2 {
            assert!(!small_recon.points3d.contains_key(pid));
            continue;
        }
        expected += 1;
        let s = &small_recon.points3d[pid];
        assert_eq!(
            (s.xyz_world_m, s.rgb, s.error_px),
            (p.xyz_world_m, p.rgb, p.error_px)
        );
        assert_eq!(s.track, track);
    }
    assert_eq!(expected, small_recon.points3d.len());

    let (db_full, db_small) = (
        Database::open(&shared.join("database.db")).unwrap(),
        Database::open(&small().join("database.db")).unwrap(),
    );
    assert_eq!(db_full.cameras().unwrap(), db_small.cameras().unwrap());
    for id in &kept {
        assert_eq!(
            db_full.keypoints(*id).unwrap(),
            db_small.keypoints(*id).unwrap()
        );
        assert_eq!(
            db_full.descriptors(*id).unwrap(),
            db_small.descriptors(*id).unwrap()
        );
    }
}
