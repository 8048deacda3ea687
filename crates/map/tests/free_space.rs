//! The free-space map: a constructed scene (a wall seen by cameras in front of it), round trip,
//! maps without free space, corrupted and hostile sections.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::sync::OnceLock;

use mapdelta_map::format::{
    FreeSpaceParams, FreeSpaceVoxel, Header, Preamble, SectionKind, PREAMBLE_LEN,
};
use mapdelta_map::free_space::{
    FREE_MAX_LOG_ODDS, LOG_ODDS_HIT, LOG_ODDS_MAX, LOG_ODDS_MIN, LOG_ODDS_MISS,
};
use mapdelta_map::synth::{synthetic_camera, SplitMix64};
use mapdelta_map::{
    encode_map_to_bytes, encode_map_to_bytes_with_free_space, AlignedBytes, FreeSpaceOptions, Map,
    MapError, MapInput, Observations, Occupancy, PointVisibility, WriteOptions,
};

/// Wall plane: y = WALL_Y, x in -2..2, z in 0..3, a point every 5 cm.
const WALL_Y: f32 = 10.03;

/// A wall of points seen by a 4 x 2 grid of cameras 10 m in front of it (at y = 0).
fn wall_scene() -> (MapInput, Observations) {
    let mut positions = Vec::new();
    for ix in 0..=80 {
        for iz in 0..=60 {
            positions.push([-2.0 + ix as f32 * 0.05, WALL_Y, iz as f32 * 0.05]);
        }
    }
    let n = positions.len();
    let mut centers = Vec::new();
    for cx in [-1.5, -0.5, 0.5, 1.5] {
        for cz in [1.0, 2.0] {
            centers.push([cx, 0.0, cz]);
        }
    }
    let n_cams = centers.len() as u32;
    let obs = Observations::from_tracks(centers, (0..n).map(|_| 0..n_cams));
    let vis = PointVisibility {
        mean_view_dir_enu: [0.0, -1.0, 0.0],
        cos_max_view_angle: 0.9,
        min_distance_m: 9.0,
        max_distance_m: 11.0,
        reproj_error_px: 0.5,
        track_len: n_cams as u16,
        reserved: 0,
    };
    let input = MapInput {
        origin: mapdelta_geom::geodesy::Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        },
        cameras: vec![synthetic_camera()],
        positions_enu_m: positions,
        descriptors: vec![[7u8; 128]; n],
        visibility: vec![vis; n],
        point_ids: (1..=n as u64).collect(),
    };
    (input, obs)
}

/// The wall scene encoded with its free-space map (built once: debug builds are slow).
fn wall_map() -> (MapInput, Observations, AlignedBytes) {
    static WALL: OnceLock<(MapInput, Observations, AlignedBytes)> = OnceLock::new();
    WALL.get_or_init(|| {
        let (input, obs) = wall_scene();
        let (bytes, summary) =
            encode_map_to_bytes_with_free_space(&input, &obs, &WriteOptions::default()).unwrap();
        let fs = summary.free_space.unwrap();
        assert_eq!(fs.ray_count, (input.positions_enu_m.len() * 8) as u64);
        assert!(fs.free_count > 0 && fs.occupied_count > 0);
        (input, obs, bytes)
    })
    .clone()
}

#[test]
fn wall_scene_free_in_front_occupied_on_unknown_behind() {
    let (input, _, bytes) = wall_map();
    let map = Map::from_bytes(bytes.as_ref()).unwrap();
    map.verify().unwrap();
    let fs = map.free_space().unwrap();
    assert!((fs.voxel_size_m() - 0.1).abs() < 1e-7);
    // Every wall point's voxel is Occupied (hit by 8 images, crossed by none).
    for p in &input.positions_enu_m {
        assert_eq!(fs.occupancy_at(*p), Occupancy::Occupied, "{p:?}");
        let l = fs.log_odds_at(*p).unwrap();
        assert!((l - LOG_ODDS_MAX).abs() < 1e-5, "{p:?}: {l}");
    }
    let mut rng = SplitMix64::new(11);
    for _ in 0..2000 {
        // Where at least two cameras see through to the wall: x in -1..1, z in 0.8..2.2,
        // from 4 m in front of the cameras (nearer, the views of the 1 m apart cameras do not
        // overlap yet) to the wall.
        let x = rng.range(-1.0, 1.0) as f32;
        let z = rng.range(0.8, 2.2) as f32;
        let y = rng.range(4.0, 9.0) as f32;
        assert_eq!(fs.occupancy_at([x, y, z]), Occupancy::Free, "{x} {y} {z}");
        assert!(fs.log_odds_at([x, y, z]).unwrap() <= FREE_MAX_LOG_ODDS);
        // A point 0.5 m in front of the wall is Free.
        let front = [x, WALL_Y - 0.5, z];
        assert_eq!(fs.occupancy_at(front), Occupancy::Free, "{front:?}");
        // Behind the wall: never observed.
        let y = WALL_Y + rng.range(0.15, 3.0) as f32;
        assert_eq!(
            fs.occupancy_at([x, y, z]),
            Occupancy::Unknown,
            "{x} {y} {z}"
        );
        assert_eq!(fs.log_odds_at([x, y, z]), None);
    }
    // Far from everything, or outside the grid, or not finite: Unknown.
    assert_eq!(fs.occupancy_at([40.0, 5.0, 1.0]), Occupancy::Unknown);
    assert_eq!(fs.occupancy_at([1.9, 5.0, 2.9]), Occupancy::Unknown);
    assert_eq!(fs.occupancy_at([f32::NAN, 5.0, 1.0]), Occupancy::Unknown);
    assert_eq!(fs.log_odds_at([0.0, -50.0, 1.0]), None);

    // Segments: through free space only; through the wall into the space behind it.
    let s = fs.segment_occupancy([0.0, 4.0, 1.5], [0.2, 8.0, 1.2]);
    assert!(s.free > 0.99 && s.occupied == 0.0, "{s:?}");
    let s = fs.segment_occupancy([0.0, 5.03, 1.5], [0.0, 15.03, 1.5]);
    assert!((s.free - 0.48).abs() < 0.03, "{s:?}");
    assert!(s.occupied > 0.0 && s.occupied <= 0.02, "{s:?}");
    assert!(
        (s.free + s.occupied + s.unknown - 1.0).abs() < 1e-6,
        "{s:?}"
    );
    assert!(s.unknown > 0.45, "{s:?}");
    // Outside the grid entirely; zero length; non-finite.
    let s = fs.segment_occupancy([50.0, 50.0, 50.0], [60.0, 50.0, 50.0]);
    assert_eq!((s.free, s.occupied, s.unknown), (0.0, 0.0, 1.0));
    let p = input.positions_enu_m[100];
    let s = fs.segment_occupancy(p, p);
    assert_eq!((s.free, s.occupied, s.unknown), (0.0, 1.0, 0.0));
    let s = fs.segment_occupancy([f32::INFINITY, 0.0, 0.0], [0.0; 3]);
    assert_eq!(s.unknown, 1.0);
}

#[test]
fn log_odds_follow_the_sensor_model() {
    // One point seen by one camera, then by two: the point's voxel gets one hit per image,
    // a voxel on the ray one miss per image; with margin 0 the ray runs up to the point.
    let (mut input, _) = wall_scene();
    input.positions_enu_m.truncate(1);
    input.descriptors.truncate(1);
    input.visibility.truncate(1);
    input.point_ids.truncate(1);
    let p = [0.03f32, 5.05, 1.03];
    input.positions_enu_m[0] = p;
    let opts = WriteOptions {
        free_space: FreeSpaceOptions {
            voxel_size_m: 0.1,
            surface_margin_m: Some(0.0),
        },
        ..WriteOptions::default()
    };
    for n_cams in [1u32, 2, 3, 6] {
        // All on the line through the point, along North.
        let centers = (0..n_cams)
            .map(|i| [f64::from(p[0]), 0.001 * f64::from(i), f64::from(p[2])])
            .collect();
        let obs = Observations::from_tracks(centers, std::iter::once(0..n_cams));
        let (bytes, _) = encode_map_to_bytes_with_free_space(&input, &obs, &opts).unwrap();
        let map = Map::from_bytes(bytes).unwrap();
        map.verify().unwrap();
        let fs = map.free_space().unwrap();
        let k = n_cams as f32;
        let hit = (LOG_ODDS_HIT * k).clamp(LOG_ODDS_MIN, LOG_ODDS_MAX);
        let miss = (LOG_ODDS_MISS * k).clamp(LOG_ODDS_MIN, LOG_ODDS_MAX);
        assert!((fs.log_odds_at(p).unwrap() - hit).abs() < 1e-3);
        assert!((fs.log_odds_at([p[0], 4.7, p[2]]).unwrap() - miss).abs() < 1e-3);
        assert_eq!(fs.log_odds_at([p[0], 5.25, p[2]]), None, "behind the point");
        let expect = if n_cams >= 2 {
            Occupancy::Free
        } else {
            Occupancy::Unknown
        };
        assert_eq!(
            fs.occupancy_at([p[0], 2.5, p[2]]),
            expect,
            "{n_cams} cameras"
        );
        // The whole ray, y 0..5.1: about 51 voxels (the cameras sit on a voxel boundary).
        let n = fs.voxels().len();
        assert!((51..=52).contains(&n), "{n}");
        assert_eq!(fs.stats().voxel_count, n as u64);
    }
}

#[test]
fn each_image_updates_a_voxel_once_and_hits_win() {
    // One camera sees two points on one line: the voxels both rays cross get one miss (one
    // image), and the nearer point's voxel, which the ray to the further point crosses, stays
    // a hit.
    let (mut input, _) = wall_scene();
    input.positions_enu_m.truncate(2);
    input.descriptors.truncate(2);
    input.visibility.truncate(2);
    input.point_ids.truncate(2);
    let (near, far) = ([0.03f32, 5.05, 1.03], [0.03f32, 6.05, 1.03]);
    input.positions_enu_m.copy_from_slice(&[near, far]);
    let camera = [f64::from(near[0]), 0.0, f64::from(near[2])];
    let obs = Observations::from_tracks(vec![camera], [[0u32], [0]]);
    let opts = WriteOptions {
        free_space: FreeSpaceOptions {
            voxel_size_m: 0.1,
            surface_margin_m: Some(0.0),
        },
        ..WriteOptions::default()
    };
    let (bytes, _) = encode_map_to_bytes_with_free_space(&input, &obs, &opts).unwrap();
    let map = Map::from_bytes(bytes).unwrap();
    let fs = map.free_space().unwrap();
    assert!((fs.log_odds_at([0.03, 2.5, 1.03]).unwrap() - LOG_ODDS_MISS).abs() < 1e-3);
    assert!((fs.log_odds_at(near).unwrap() - LOG_ODDS_HIT).abs() < 1e-3);
    assert!((fs.log_odds_at(far).unwrap() - LOG_ODDS_HIT).abs() < 1e-3);
    assert!((fs.log_odds_at([0.03, 5.55, 1.03]).unwrap() - LOG_ODDS_MISS).abs() < 1e-3);
}

#[test]
fn round_trip_through_a_file() {
    let (input, obs, bytes) = wall_map();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wall.mdm");
    let summary =
        mapdelta_map::write_map_file_with_free_space(&input, &obs, &WriteOptions::default(), &path)
            .unwrap();
    let on_disk = std::fs::read(&path).unwrap();
    assert_eq!(on_disk, bytes.as_ref(), "file and buffer encodings agree");
    let map = Map::open(&path).unwrap();
    map.verify().unwrap();
    let fs = map.free_space().unwrap();
    let stats = fs.stats();
    assert_eq!(Some(stats), summary.free_space);
    assert_eq!(stats.voxel_count as usize, fs.voxels().len());
    assert_eq!(
        stats.bytes,
        104 + 8 * stats.voxel_count,
        "params record + 8 bytes per voxel"
    );
    assert!(fs
        .voxels()
        .windows(2)
        .all(|w| w[0].morton() < w[1].morton()));
    let names: Vec<String> = map.sections().into_iter().map(|s| s.name).collect();
    assert_eq!(names[5..], ["free_space_params", "free_space"]);
    // The point data is the same as without free space.
    let (plain, _) = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap();
    let plain = Map::from_bytes(plain).unwrap();
    assert_eq!(plain.positions_enu_m(), map.positions_enu_m());
    assert_eq!(plain.voxels(), map.voxels());
    assert!(plain.free_space().is_none());
}

// ---------------------------------------------------------------- files without free space

fn header_of(bytes: &[u8]) -> (Preamble, Header) {
    let pre = Preamble::from_bytes(bytes[..PREAMBLE_LEN].try_into().unwrap());
    let hb = &bytes[PREAMBLE_LEN..PREAMBLE_LEN + pre.header_len as usize];
    let (h, _): (Header, usize) =
        bincode::serde::decode_from_slice(hb, bincode::config::standard()).unwrap();
    (pre, h)
}

/// Re-encodes a modified header in place (valid CRC), keeping the section offsets.
fn with_header(bytes: &[u8], edit: impl FnOnce(&mut Header)) -> Vec<u8> {
    let (mut pre, mut h) = header_of(bytes);
    edit(&mut h);
    let hb = bincode::serde::encode_to_vec(&h, bincode::config::standard()).unwrap();
    pre.header_len = hb.len() as u32;
    pre.header_crc32 = crc32fast::hash(&hb);
    let mut out = bytes.to_vec();
    out[..PREAMBLE_LEN].copy_from_slice(&pre.to_bytes());
    out[PREAMBLE_LEN..PREAMBLE_LEN + hb.len()].copy_from_slice(&hb);
    out
}

#[test]
fn maps_without_free_space_open_with_none() {
    let (input, _, bytes) = wall_map();
    // Written without observations: the layout of every map before the free-space sections.
    let (plain, _) = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap();
    let (pre, h) = header_of(plain.as_ref());
    assert_eq!(pre.format_version, 1);
    assert_eq!(h.sections.len(), 5);
    let map = Map::from_bytes(plain.as_ref()).unwrap();
    map.verify().unwrap();
    assert!(map.free_space().is_none());
    map.verify_free_space().unwrap();
    // A map with free space whose two entries are dropped from the table (what a reader that
    // predates them sees, minus the bytes it skips) also opens, with None.
    let stripped = with_header(bytes.as_ref(), |h| {
        h.sections
            .retain(|s| SectionKind::from_id(s.kind).is_some_and(|k| k.required()));
    });
    let map = Map::from_bytes(AlignedBytes::copy_from(&stripped)).unwrap();
    map.verify().unwrap();
    assert!(map.free_space().is_none());
    // One of the two without the other is an error naming the missing one.
    for (drop, missing) in [
        (SectionKind::FreeSpace, "free_space"),
        (SectionKind::FreeSpaceParams, "free_space_params"),
    ] {
        let b = with_header(bytes.as_ref(), |h| {
            h.sections.retain(|s| s.kind != drop.id())
        });
        match Map::from_bytes(AlignedBytes::copy_from(&b)) {
            Err(MapError::MissingSection { section }) => assert_eq!(section, missing),
            other => panic!("{other:?}"),
        }
    }
}

// ---------------------------------------------------------------- corrupted and hostile files

fn section_range(bytes: &[u8], kind: SectionKind) -> std::ops::Range<usize> {
    let (_, h) = header_of(bytes);
    let s = h.sections.iter().find(|s| s.kind == kind.id()).unwrap();
    s.offset as usize..(s.offset + s.length) as usize
}

/// Rewrites a section's bytes and fixes its CRC, so only the content checks can notice.
fn with_section(bytes: &[u8], kind: SectionKind, edit: impl FnOnce(&mut [u8])) -> AlignedBytes {
    let r = section_range(bytes, kind);
    let mut out = bytes.to_vec();
    edit(&mut out[r.clone()]);
    let crc = crc32fast::hash(&out[r]);
    AlignedBytes::copy_from(&with_header(&out, |h| {
        for e in &mut h.sections {
            if e.kind == kind.id() {
                e.crc32 = crc;
            }
        }
    }))
}

#[test]
fn a_flipped_byte_in_the_free_space_section_fails_verify_naming_it() {
    let (_, _, bytes) = wall_map();
    for kind in [SectionKind::FreeSpace, SectionKind::FreeSpaceParams] {
        let r = section_range(bytes.as_ref(), kind);
        for at in [r.start, r.start + r.len() / 2, r.end - 1] {
            let mut b = bytes.as_ref().to_vec();
            b[at] ^= 0x04;
            let b = AlignedBytes::copy_from(&b);
            // Either open refuses the parameters, or verify catches the checksum.
            let err = match Map::from_bytes(b.as_ref()) {
                Ok(map) => map.verify().unwrap_err(),
                Err(e) => e,
            };
            let text = err.to_string();
            assert!(text.contains(kind.name()), "{text}");
            if let MapError::ChecksumMismatch { section, .. } = &err {
                assert_eq!(section, kind.name());
            }
        }
    }
}

#[test]
fn verify_free_space_catches_bad_entries_with_valid_checksums() {
    let (_, _, bytes) = wall_map();
    type Edit = Box<dyn Fn(&mut [FreeSpaceVoxel])>;
    let edits: Vec<(&str, Edit, &str)> = vec![
        ("swapped", Box::new(|v| v.swap(3, 4)), "not above"),
        ("duplicate", Box::new(|v| v[4] = v[3]), "not above"),
        (
            "outside the grid",
            Box::new(|v| {
                let last = v.len() - 1;
                v[last] = FreeSpaceVoxel::new((1 << 48) - 1, 0);
            }),
            "outside the grid",
        ),
        (
            "beyond the clamp",
            Box::new(|v| v[10].log_odds_milli = 3501),
            "clamp",
        ),
        (
            "below the clamp",
            Box::new(|v| v[10].log_odds_milli = i16::MIN),
            "clamp",
        ),
        (
            "class changed",
            Box::new(|v| {
                let i = v.iter().position(|x| x.log_odds_milli < -800).unwrap();
                v[i].log_odds_milli = 500;
            }),
            "free and",
        ),
    ];
    for (name, edit, needle) in edits {
        let b = with_section(bytes.as_ref(), SectionKind::FreeSpace, |s| {
            edit(bytemuck::cast_slice_mut(s))
        });
        let map = Map::from_bytes(b.as_ref()).unwrap();
        map.verify_checksums().unwrap();
        match map.verify() {
            Err(e @ MapError::InvalidFreeSpace { .. }) => {
                let t = e.to_string();
                assert!(
                    t.contains("free_space") && t.contains(needle),
                    "{name}: {t}"
                );
            }
            other => panic!("{name}: {other:?}"),
        }
    }
}

#[test]
fn bad_parameters_are_refused_at_open() {
    let (_, _, bytes) = wall_map();
    type Edit = Box<dyn Fn(&mut FreeSpaceParams)>;
    let edits: Vec<(&str, Edit)> = vec![
        ("nan origin", Box::new(|p| p.origin_enu_m[1] = f64::NAN)),
        ("zero voxel", Box::new(|p| p.voxel_size_m = 0.0)),
        ("dims 0", Box::new(|p| p.dims[2] = 0)),
        ("dims too big", Box::new(|p| p.dims[0] = (1 << 16) + 1)),
        ("count", Box::new(|p| p.voxel_count += 1)),
        ("free count", Box::new(|p| p.free_count = p.voxel_count + 1)),
        (
            "counts overflow",
            Box::new(|p| {
                p.free_count = u64::MAX;
                p.occupied_count = 2;
            }),
        ),
        ("clamp", Box::new(|p| p.log_odds_max = f32::INFINITY)),
        ("clamp sign", Box::new(|p| p.log_odds_min = 1.0)),
        ("hit sign", Box::new(|p| p.log_odds_hit = -0.1)),
        ("margin", Box::new(|p| p.surface_margin_m = -1.0)),
        ("reserved", Box::new(|p| p.reserved = 1)),
    ];
    for (name, edit) in edits {
        let b = with_section(bytes.as_ref(), SectionKind::FreeSpaceParams, |s| {
            let p: &mut FreeSpaceParams = bytemuck::from_bytes_mut(s);
            edit(p);
        });
        match Map::from_bytes(b.as_ref()) {
            Err(e @ MapError::InvalidSection { .. }) => {
                assert!(e.to_string().contains("free_space_params"), "{name}: {e}");
            }
            other => panic!("{name}: {other:?}"),
        }
    }
    // A free_space section that is not a whole number of entries.
    let b = with_header(bytes.as_ref(), |h| {
        for e in &mut h.sections {
            if e.kind == SectionKind::FreeSpace.id() {
                e.length -= 3;
            }
        }
    });
    assert!(matches!(
        Map::from_bytes(AlignedBytes::copy_from(&b)),
        Err(MapError::InvalidSection { .. })
    ));
}

#[test]
fn hostile_free_space_entries_never_panic() {
    let (_, _, bytes) = wall_map();
    let mut rng = SplitMix64::new(5);
    for round in 0..4 {
        let b = with_section(bytes.as_ref(), SectionKind::FreeSpace, |s| {
            if round == 0 {
                let v: &mut [FreeSpaceVoxel] = bytemuck::cast_slice_mut(s);
                v.reverse();
            } else {
                for x in s.iter_mut() {
                    *x = rng.next_u64() as u8;
                }
            }
        });
        let map = Map::from_bytes(b.as_ref()).unwrap();
        assert!(matches!(
            map.verify(),
            Err(MapError::InvalidFreeSpace { .. })
        ));
        let fs = map.free_space().unwrap();
        for _ in 0..500 {
            let p = [
                rng.range(-3.0, 3.0) as f32,
                rng.range(-1.0, 12.0) as f32,
                rng.range(-1.0, 4.0) as f32,
            ];
            let _ = fs.occupancy_at(p);
            let _ = fs.log_odds_at(p);
            let s = fs.segment_occupancy(p, [0.0, 0.0, 1.0]);
            assert!((s.free + s.occupied + s.unknown - 1.0).abs() < 1e-5);
        }
    }
}

#[test]
fn bad_observations_are_refused() {
    let (input, obs) = wall_scene();
    let opts = WriteOptions::default();
    let mut o = obs.clone();
    o.track_cameras[5] = 99;
    assert!(matches!(
        encode_map_to_bytes_with_free_space(&input, &o, &opts),
        Err(MapError::InvalidInput { .. })
    ));
    let mut o = obs.clone();
    o.track_offsets.pop();
    assert!(encode_map_to_bytes_with_free_space(&input, &o, &opts).is_err());
    let mut o = obs.clone();
    o.camera_centers_enu_m[0][2] = f64::NAN;
    assert!(encode_map_to_bytes_with_free_space(&input, &o, &opts).is_err());
    // Too many voxels along an axis.
    let tiny = WriteOptions {
        free_space: FreeSpaceOptions {
            voxel_size_m: 1e-5,
            surface_margin_m: None,
        },
        ..WriteOptions::default()
    };
    match encode_map_to_bytes_with_free_space(&input, &obs, &tiny) {
        Err(MapError::InvalidInput { message }) => assert!(message.contains("larger"), "{message}"),
        other => panic!("{other:?}"),
    }
}
