//! Integration tests of the map file: round trip, frustum query against brute force, hostile
//! and corrupted files.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::collections::HashMap;
use std::ops::Range;

use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::pose::{Camera as CameraFrame, Pose, World};
use mapdelta_map::format::{Header, Preamble, SectionKind, MAX_HEADER_LEN, PREAMBLE_LEN};
use mapdelta_map::synth::{synthetic_map_input, SplitMix64};
use mapdelta_map::{
    encode_map_to_bytes, AlignedBytes, Frustum, Map, MapError, MapInput, WriteOptions,
};
use nalgebra::{UnitQuaternion, Vector3};

fn small_map(n: usize, seed: u64) -> (MapInput, AlignedBytes) {
    let input = synthetic_map_input(n, seed);
    let (bytes, summary) = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap();
    assert_eq!(summary.point_count, n as u64);
    assert_eq!(summary.file_len, bytes.as_ref().len() as u64);
    (input, bytes)
}

#[test]
fn round_trip_keeps_every_point() {
    let (input, bytes) = small_map(5000, 7);
    let map = Map::from_bytes(bytes.as_ref()).unwrap();
    map.verify().unwrap();
    assert_eq!(map.len(), 5000);
    assert_eq!(map.format_version(), 1);
    let o = map.origin();
    assert_eq!(
        (o.lat_deg, o.lon_deg, o.h_ellipsoid_m),
        (30.2862, -97.7365, 180.0)
    );
    assert_eq!(map.camera_records(), &input.cameras[..]);
    let cams = map.cameras();
    assert_eq!(cams.len(), 1);
    assert_eq!(cams[0].model(), CameraModel::SimpleRadial);
    assert_eq!(cams[0].params(), &[1000.0, 641.3, 358.7, -0.035]);
    // Every stored point equals its input by COLMAP id.
    let by_id: HashMap<u64, usize> = input
        .point_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    assert_eq!(map.point_ids().len(), 5000);
    let mut seen = vec![false; 5000];
    for (k, id) in map.point_ids().iter().enumerate() {
        let i = by_id[id];
        assert!(!seen[i]);
        seen[i] = true;
        assert_eq!(map.positions_enu_m()[k], input.positions_enu_m[i]);
        assert_eq!(map.descriptors()[k], input.descriptors[i]);
        assert_eq!(map.visibility()[k], input.visibility[i]);
    }
    assert_eq!(
        map.descriptors().as_ptr() as usize % 16,
        0,
        "descriptors 16-byte aligned"
    );
    // Sorted by Morton code of the voxel, and the bounds hold every point.
    let (lo, hi) = map.bounds_enu_m();
    for p in map.positions_enu_m() {
        for a in 0..3 {
            assert!(lo[a] <= p[a] && p[a] <= hi[a]);
        }
    }
    let grid = *map.grid();
    let mut prev = 0;
    for p in map.positions_enu_m() {
        let k = grid.voxel_of(p).unwrap();
        let code = mapdelta_map::format::morton_encode(k[0], k[1], k[2]);
        assert!(code >= prev);
        prev = code;
    }
    // The auto voxel size aims at ~32 points per voxel.
    let mean = map.len() as f64 / map.voxels().len() as f64;
    assert!(
        (10.0..100.0).contains(&mean),
        "mean points per voxel {mean}"
    );
}

#[test]
fn open_reads_a_file_and_names_missing_ones() {
    let (input, _) = small_map(300, 3);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.mdm");
    mapdelta_map::write_map_file(&input, &WriteOptions::default(), &path).unwrap();
    let map = Map::open(&path).unwrap();
    map.verify().unwrap();
    assert_eq!(map.len(), 300);
    // No temporary file left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let missing = dir.path().join("nope.mdm");
    match Map::open(&missing) {
        Err(MapError::File(mapdelta_files::FileError::Io { path, action, .. })) => {
            assert_eq!(path, missing);
            assert_eq!(action, "open");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn replacing_by_rename_leaves_an_open_map_intact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.mdm");
    let a = synthetic_map_input(500, 1);
    let b = synthetic_map_input(800, 2);
    mapdelta_map::write_map_file(&a, &WriteOptions::default(), &path).unwrap();
    let old = Map::open(&path).unwrap();
    mapdelta_map::write_map_file(&b, &WriteOptions::default(), &path).unwrap();
    // The open map still sees the old, intact file; a new open sees the new one.
    old.verify().unwrap();
    assert_eq!(old.len(), 500);
    assert_eq!(Map::open(&path).unwrap().len(), 800);
}

#[test]
fn empty_and_tiny_files_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mdm");
    std::fs::write(&path, b"").unwrap();
    assert!(Map::open(&path).is_err());
    std::fs::write(&path, b"\x89MDMAP\r\n").unwrap();
    assert!(matches!(Map::open(&path), Err(MapError::Truncated { .. })));
    std::fs::write(
        &path,
        b"PK\x03\x04 definitely not a map, but longer than the preamble",
    )
    .unwrap();
    assert!(matches!(Map::open(&path), Err(MapError::BadMagic { .. })));
}

/// A random camera pose looking at the synthetic block, and a random field of view.
fn random_frustum(rng: &mut SplitMix64) -> (Frustum, UnitQuaternion<f64>, Vector3<f64>) {
    let center = Vector3::new(
        rng.range(-250.0, 250.0),
        rng.range(-250.0, 250.0),
        rng.range(-10.0, 120.0),
    );
    let axis = Vector3::new(
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
        rng.range(-1.0, 1.0),
    );
    let angle = rng.range(0.0, std::f64::consts::PI);
    let rot = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
    let t = -(rot * center);
    let hx = rng.range(0.05, 1.5);
    let hy = rng.range(0.05, 1.5);
    let cx = rng.range(-0.3, 0.3);
    let near = rng.range(0.1, 20.0);
    let far = near + rng.range(1.0, 400.0);
    let f = Frustum::from_tan_bounds(&rot, &t, [cx - hx, cx + hx], [-hy, hy], near, far).unwrap();
    (f, rot, t)
}

fn check_query_against_brute_force<D: AsRef<[u8]>>(map: &Map<D>, f: &Frustum) -> (usize, usize) {
    let ranges: Vec<Range<u32>> = map.query_frustum(f).collect();
    let n = map.len() as u32;
    let mut covered = vec![false; map.len()];
    let mut last_end = 0;
    for r in &ranges {
        assert!(r.start < r.end && r.end <= n, "bad range {r:?}");
        assert!(r.start >= last_end, "ranges must be ascending and disjoint");
        // Adjacent ranges are merged.
        assert!(
            last_end == 0 || r.start > last_end,
            "unmerged adjacent ranges"
        );
        last_end = r.end;
        for i in r.clone() {
            covered[i as usize] = true;
        }
    }
    let mut inside = 0;
    for (i, p) in map.positions_enu_m().iter().enumerate() {
        let v = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if f.contains_point_enu(&v) {
            inside += 1;
            assert!(
                covered[i],
                "point {i} at {p:?} is inside the frustum but was not returned"
            );
        }
    }
    (inside, covered.iter().filter(|&&c| c).count())
}

#[test]
fn frustum_query_misses_no_point_50k() {
    let (_, bytes) = small_map(50_000, 11);
    let map = Map::from_bytes(bytes).unwrap();
    let mut rng = SplitMix64::new(99);
    let (mut total_inside, mut total_returned, mut nonempty) = (0, 0, 0);
    for _ in 0..100 {
        let (f, _, _) = random_frustum(&mut rng);
        let (inside, returned) = check_query_against_brute_force(&map, &f);
        total_inside += inside;
        total_returned += returned;
        nonempty += usize::from(inside > 0);
        // Expanded frustums contain the original, and still miss nothing.
        check_query_against_brute_force(&map, &f.expanded(2.0));
    }
    assert!(nonempty > 20, "too few frustums saw anything ({nonempty})");
    // Culling works: far fewer points returned than 200 full scans, and not wildly more than
    // the points truly inside.
    assert!(
        total_returned < 100 * 50_000 / 3,
        "returned {total_returned}"
    );
    assert!(total_returned >= total_inside);
}

#[test]
fn frustum_query_with_a_real_camera_and_fixed_voxel_sizes() {
    let input = synthetic_map_input(20_000, 5);
    let cam = Camera::new(
        CameraModel::SimpleRadial,
        1280,
        720,
        vec![1000.0, 641.3, 358.7, -0.035],
    )
    .unwrap();
    for voxel in [0.5, 3.0, 50.0, 1000.0] {
        let opts = WriteOptions {
            voxel_size_m: Some(voxel),
            ..WriteOptions::default()
        };
        let (bytes, _) = encode_map_to_bytes(&input, &opts).unwrap();
        let map = Map::from_bytes(bytes).unwrap();
        map.verify_index().unwrap();
        let mut rng = SplitMix64::new(1234);
        for _ in 0..40 {
            let (_, rot, t) = random_frustum(&mut rng);
            let pose = Pose::<CameraFrame, World>::new(rot, t);
            let f = Frustum::new(&cam, &pose, 0.5, 150.0).unwrap();
            check_query_against_brute_force(&map, &f);
            // Every point that projects into the image within near..far is inside.
            for p in map.positions_enu_m().iter().step_by(37) {
                let x = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let xc = pose.transform_point(&x);
                if xc.z > 0.5 && xc.z < 150.0 {
                    if let Some(px) = cam.project(&xc) {
                        if cam.contains_pixel(&px) {
                            assert!(
                                f.contains_point_enu(&x),
                                "{px:?} projects in, frustum says out"
                            );
                        }
                    }
                }
            }
        }
    }
}

// ---------------------------------------------------------------- hostile and corrupted files

fn header_of(bytes: &[u8]) -> (Preamble, Header) {
    let pre = Preamble::from_bytes(bytes[..PREAMBLE_LEN].try_into().unwrap());
    let hb = &bytes[PREAMBLE_LEN..PREAMBLE_LEN + pre.header_len as usize];
    let (h, _): (Header, usize) =
        bincode::serde::decode_from_slice(hb, bincode::config::standard()).unwrap();
    (pre, h)
}

/// Re-encodes a modified header in place (valid CRC), keeping the section offsets.
fn with_header(bytes: &[u8], edit: impl FnOnce(&mut Header)) -> AlignedBytes {
    let (mut pre, mut h) = header_of(bytes);
    edit(&mut h);
    let hb = bincode::serde::encode_to_vec(&h, bincode::config::standard()).unwrap();
    pre.header_len = hb.len() as u32;
    pre.header_crc32 = crc32fast::hash(&hb);
    let mut out = bytes.to_vec();
    out[..PREAMBLE_LEN].copy_from_slice(&pre.to_bytes());
    let end = PREAMBLE_LEN + hb.len();
    if out.len() < end {
        out.resize(end, 0);
    }
    out[PREAMBLE_LEN..end].copy_from_slice(&hb);
    AlignedBytes::copy_from(&out)
}

#[test]
fn cut_at_every_section_boundary_and_random_offsets() {
    let (_, bytes) = small_map(2000, 21);
    let full = bytes.as_ref();
    let (pre, h) = header_of(full);
    let mut cuts: Vec<usize> = vec![0, 1, 7, 8, 12, 31, 32, 33];
    let header_end = PREAMBLE_LEN + pre.header_len as usize;
    cuts.extend([header_end - 1, header_end, header_end + 1]);
    for s in &h.sections {
        for c in [
            s.offset as i64 - 1,
            s.offset as i64,
            s.offset as i64 + 1,
            (s.offset + s.length) as i64 - 1,
            (s.offset + s.length) as i64,
        ] {
            if c >= 0 && (c as usize) < full.len() {
                cuts.push(c as usize);
            }
        }
    }
    let mut rng = SplitMix64::new(5);
    for _ in 0..300 {
        cuts.push((rng.next_u64() % full.len() as u64) as usize);
    }
    for cut in cuts {
        let part = AlignedBytes::copy_from(&full[..cut]);
        match Map::from_bytes(part) {
            Err(MapError::Truncated { .. } | MapError::LengthMismatch { .. }) => {}
            other => panic!("cut at {cut}: expected a truncation error, got {other:?}"),
        }
    }
    // Appended bytes are caught too.
    let mut longer = full.to_vec();
    longer.push(0);
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&longer)),
        Err(MapError::LengthMismatch { .. })
    ));
}

#[test]
fn every_cut_prefix_of_a_tiny_map_errors() {
    let (_, bytes) = small_map(40, 2);
    let full = bytes.as_ref();
    for cut in 0..full.len() {
        assert!(
            Map::from_bytes(AlignedBytes::copy_from(&full[..cut])).is_err(),
            "cut {cut}"
        );
    }
}

#[test]
fn flipped_bytes_are_caught() {
    let (_, bytes) = small_map(3000, 31);
    let full = bytes.as_ref().to_vec();
    let mut rng = SplitMix64::new(77);
    let mut positions: Vec<usize> = (0..400)
        .map(|_| (rng.next_u64() % full.len() as u64) as usize)
        .collect();
    positions.extend(0..PREAMBLE_LEN + 40);
    let (_, h) = header_of(&full);
    for s in &h.sections {
        positions.push(s.offset as usize);
        positions.push((s.offset + s.length) as usize - 1);
    }
    let header_end = PREAMBLE_LEN + header_of(&full).0.header_len as usize;
    let mut caught_by_verify = 0;
    for pos in positions {
        let mut b = AlignedBytes::copy_from(&full);
        b.as_mut_bytes()[pos] ^= 1 << (rng.next_u64() % 8);
        // Padding bytes between sections are not covered by any checksum; every other byte is.
        let in_section = h
            .sections
            .iter()
            .any(|s| (s.offset..s.offset + s.length).contains(&(pos as u64)));
        match Map::from_bytes(b) {
            Err(_) => {}
            Ok(map) => {
                assert!(
                    pos >= header_end,
                    "flip at {pos} in the preamble/header not caught at open"
                );
                let r = map.verify_checksums();
                if in_section {
                    assert!(
                        matches!(r, Err(MapError::ChecksumMismatch { .. })),
                        "flip at {pos}: {r:?}"
                    );
                    caught_by_verify += 1;
                } else {
                    assert!(r.is_ok());
                }
            }
        }
    }
    assert!(caught_by_verify > 100);
}

#[test]
fn bad_magic_version_and_flags() {
    let (_, bytes) = small_map(100, 1);
    let full = bytes.as_ref();
    let mut b = full.to_vec();
    b[0] = b'X';
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::BadMagic { .. })
    ));
    let mut b = full.to_vec();
    b[8..12].copy_from_slice(&2u32.to_le_bytes());
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::UnsupportedVersion { found: 2, .. })
    ));
    let mut b = full.to_vec();
    b[20] = 1;
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::UnsupportedFlags { .. })
    ));
    let mut b = full.to_vec();
    b[12..16].copy_from_slice(&(MAX_HEADER_LEN as u32 + 1).to_le_bytes());
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::HeaderTooLarge { .. })
    ));
    let mut b = full.to_vec();
    b[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(Map::from_bytes(AlignedBytes::copy_from(&b)).is_err());
    // Garbage header with a matching checksum.
    let mut b = full.to_vec();
    let hl = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
    for x in &mut b[PREAMBLE_LEN..PREAMBLE_LEN + hl] {
        *x = 0xff;
    }
    let crc = crc32fast::hash(&b[PREAMBLE_LEN..PREAMBLE_LEN + hl]);
    b[16..20].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::HeaderDecode { .. })
    ));
}

#[test]
fn hostile_headers_give_typed_errors() {
    let (_, bytes) = small_map(500, 4);
    let full = bytes.as_ref();
    let check = |name: &str, edit: &dyn Fn(&mut Header), ok: &dyn Fn(&MapError) -> bool| {
        let b = with_header(full, |h| edit(h));
        match Map::from_bytes(b) {
            Err(e) if ok(&e) => {}
            other => panic!("{name}: unexpected {other:?}"),
        }
    };
    check("huge point count", &|h| h.point_count = u64::MAX, &|e| {
        matches!(
            e,
            MapError::InvalidHeader {
                field: "point_count",
                ..
            }
        )
    });
    check(
        "point count u32::MAX",
        &|h| h.point_count = u32::MAX as u64,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check(
        "more voxels than points",
        &|h| h.voxel_count = h.point_count + 1,
        &|e| {
            matches!(
                e,
                MapError::InvalidHeader {
                    field: "voxel_count",
                    ..
                }
            )
        },
    );
    check(
        "huge voxel count",
        &|h| {
            h.point_count = u32::MAX as u64;
            h.voxel_count = u32::MAX as u64
        },
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check("zero voxel size", &|h| h.grid.voxel_size_m = 0.0, &|e| {
        matches!(e, MapError::InvalidHeader { .. })
    });
    check(
        "NaN voxel size",
        &|h| h.grid.voxel_size_m = f64::NAN,
        &|e| matches!(e, MapError::InvalidHeader { .. }),
    );
    check(
        "grid too large",
        &|h| h.grid.dims[1] = (1 << 21) + 1,
        &|e| {
            matches!(
                e,
                MapError::InvalidHeader {
                    field: "grid.dims",
                    ..
                }
            )
        },
    );
    check("bad latitude", &|h| h.origin.lat_deg = 91.0, &|e| {
        matches!(e, MapError::InvalidHeader { .. })
    });
    check(
        "overlapping sections",
        &|h| h.sections[1].offset = h.sections[0].offset,
        &|e| {
            matches!(
                e,
                MapError::OverlappingSections { .. } | MapError::InvalidSection { .. }
            )
        },
    );
    check(
        "overlap by one element",
        &|h| {
            let s0 = h.sections[0];
            h.sections[1].offset = (s0.offset + s0.length).saturating_sub(16) & !15;
            h.sections[1].alignment = 16;
        },
        &|e| matches!(e, MapError::OverlappingSections { .. }),
    );
    check(
        "section past the end",
        &|h| h.sections[4].offset += 1 << 40,
        &|e| matches!(e, MapError::Truncated { .. }),
    );
    check(
        "offset overflow",
        &|h| h.sections[4].offset = u64::MAX - 63,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check(
        "section inside header",
        &|h| h.sections[0].offset = 0,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check("misaligned offset", &|h| h.sections[1].offset += 4, &|e| {
        matches!(e, MapError::InvalidSection { .. })
    });
    check(
        "alignment not a power of two",
        &|h| h.sections[1].alignment = 48,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check(
        "descriptor alignment too small",
        &|h| h.sections[1].alignment = 4,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check(
        "wrong element size",
        &|h| h.sections[0].element_size = 16,
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check("wrong length", &|h| h.sections[2].length -= 32, &|e| {
        matches!(e, MapError::InvalidSection { .. })
    });
    check(
        "duplicate section",
        &|h| {
            let s = h.sections[0];
            h.sections.push(s)
        },
        &|e| matches!(e, MapError::InvalidSection { .. }),
    );
    check(
        "missing section",
        &|h| {
            h.sections.remove(3);
        },
        &|e| {
            matches!(
                e,
                MapError::MissingSection {
                    section: "point_ids"
                }
            )
        },
    );
    check(
        "too many sections",
        &|h| {
            let s = h.sections[0];
            h.sections.extend(std::iter::repeat_n(s, 80))
        },
        &|e| {
            matches!(
                e,
                MapError::InvalidHeader {
                    field: "sections",
                    ..
                }
            )
        },
    );
    check("bad camera model", &|h| h.cameras[0].model_id = 99, &|e| {
        matches!(e, MapError::InvalidCamera { camera_id: 1, .. })
    });
    check(
        "bad camera params",
        &|h| {
            h.cameras[0].params.pop();
        },
        &|e| matches!(e, MapError::InvalidCamera { .. }),
    );
    // An unknown extra section is fine if it is in bounds and does not overlap.
    let b = with_header(full, |h| {
        let last = *h.sections.last().unwrap();
        h.sections.push(mapdelta_map::format::SectionEntry {
            kind: 77,
            offset: last.offset,
            length: 0,
            crc32: 0,
            ..last
        });
    });
    Map::from_bytes(b).unwrap().verify_checksums().unwrap();
}

#[test]
fn misaligned_buffer_is_rejected() {
    let (_, bytes) = small_map(100, 9);
    let mut shifted = vec![0u8; 1];
    shifted.extend_from_slice(bytes.as_ref());
    let holder = AlignedBytes::copy_from(&shifted);
    match Map::from_bytes(&holder.as_ref()[1..]) {
        Err(MapError::Misaligned { .. }) => {}
        other => panic!("{other:?}"),
    }
}

/// Rewrites a section's bytes and fixes its CRC, so only the index checks can notice.
fn with_section(bytes: &[u8], kind: SectionKind, edit: impl FnOnce(&mut [u8])) -> AlignedBytes {
    let (_, h) = header_of(bytes);
    let s = *h.sections.iter().find(|s| s.kind == kind.id()).unwrap();
    let mut out = bytes.to_vec();
    edit(&mut out[s.offset as usize..(s.offset + s.length) as usize]);
    let crc = crc32fast::hash(&out[s.offset as usize..(s.offset + s.length) as usize]);
    with_header(&out, |h| {
        for e in &mut h.sections {
            if e.kind == kind.id() {
                e.crc32 = crc;
            }
        }
    })
}

type Edit = Box<dyn Fn(&mut [u8])>;

#[test]
fn hostile_voxel_tables_never_panic_and_verify_index_catches_them() {
    let (_, bytes) = small_map(4000, 8);
    let full = bytes.as_ref();
    let mut rng = SplitMix64::new(3);
    let frustums: Vec<Frustum> = (0..20).map(|_| random_frustum(&mut rng).0).collect();
    let edits: Vec<(&str, Edit)> = vec![
        (
            "random garbage",
            Box::new(|s: &mut [u8]| {
                let mut r = SplitMix64::new(1);
                for x in s.iter_mut() {
                    *x = r.next_u64() as u8;
                }
            }),
        ),
        (
            "reversed entries",
            Box::new(|s: &mut [u8]| {
                let v: &mut [[u8; 16]] = bytemuck::cast_slice_mut(s);
                v.reverse();
            }),
        ),
        (
            "huge point range",
            Box::new(|s: &mut [u8]| {
                s[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
                s[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
            }),
        ),
        (
            "all same code",
            Box::new(|s: &mut [u8]| {
                for e in s.chunks_mut(16) {
                    e[..8].copy_from_slice(&5u64.to_le_bytes());
                }
            }),
        ),
        (
            "code outside grid",
            Box::new(|s: &mut [u8]| {
                let n = s.len();
                s[n - 16..n - 8].copy_from_slice(&(u64::MAX >> 1).to_le_bytes());
            }),
        ),
    ];
    for (name, edit) in edits {
        let b = with_section(full, SectionKind::Voxels, |s| edit(s));
        let map = Map::from_bytes(b).unwrap();
        map.verify_checksums().unwrap();
        assert!(
            matches!(map.verify_index(), Err(MapError::InvalidIndex { .. })),
            "{name}"
        );
        for f in &frustums {
            for r in map.query_frustum(f) {
                assert!(
                    r.start < r.end && r.end as usize <= map.len(),
                    "{name}: {r:?}"
                );
            }
        }
    }
    // A point moved out of its voxel.
    let b = with_section(full, SectionKind::Positions, |s| {
        s[0..4].copy_from_slice(&1.0e4f32.to_le_bytes());
    });
    let map = Map::from_bytes(b).unwrap();
    assert!(matches!(
        map.verify_index(),
        Err(MapError::InvalidIndex { .. })
    ));
}

#[test]
fn writer_rejects_bad_input() {
    let mut input = synthetic_map_input(10, 1);
    input.positions_enu_m[3] = [f32::NAN, 0.0, 0.0];
    assert!(matches!(
        encode_map_to_bytes(&input, &WriteOptions::default()),
        Err(MapError::InvalidPoint {
            index: 3,
            point_id: 4,
            ..
        })
    ));
    let mut input = synthetic_map_input(10, 1);
    input.positions_enu_m[2] = [2.0e5, 0.0, 0.0];
    assert!(encode_map_to_bytes(&input, &WriteOptions::default()).is_err());
    let mut input = synthetic_map_input(10, 1);
    input.descriptors.pop();
    assert!(matches!(
        encode_map_to_bytes(&input, &WriteOptions::default()),
        Err(MapError::InvalidInput { .. })
    ));
    let input = synthetic_map_input(10, 1);
    let tiny = WriteOptions {
        voxel_size_m: Some(1e-9),
        ..WriteOptions::default()
    };
    assert!(matches!(
        encode_map_to_bytes(&input, &tiny),
        Err(MapError::InvalidInput { .. })
    ));
    let mut input = synthetic_map_input(10, 1);
    input.cameras[0].params = vec![1.0];
    assert!(matches!(
        encode_map_to_bytes(&input, &WriteOptions::default()),
        Err(MapError::InvalidCamera { .. })
    ));
}

#[test]
fn verify_refuses_bad_visibility_values_and_an_empty_map() {
    let (_, mut bytes) = small_map(300, 11);
    let vis = {
        let map = Map::from_bytes(bytes.as_ref()).unwrap();
        map.verify_visibility().unwrap();
        let s = map
            .sections()
            .into_iter()
            .find(|s| s.name == "visibility")
            .unwrap();
        s.entry.offset as usize
    };
    // Point 0's first view-direction component becomes NaN (the checksum is not fixed: the
    // visibility check stands on its own).
    bytes.as_mut_bytes()[vis..vis + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let map = Map::from_bytes(bytes.as_ref()).unwrap();
    let e = map.verify_visibility().unwrap_err();
    assert!(matches!(e, MapError::InvalidPoint { index: 0, .. }), "{e}");
    assert!(e.to_string().contains("non-finite"), "{e}");
    assert!(map.verify().is_err());

    // The writer refuses an empty model: there is no empty map to open.
    let mut input = synthetic_map_input(10, 3);
    input.positions_enu_m.clear();
    input.descriptors.clear();
    input.visibility.clear();
    input.point_ids.clear();
    let e = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap_err();
    assert!(e.to_string().contains("no 3D points"), "{e}");
}
