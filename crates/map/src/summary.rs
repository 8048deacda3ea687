//! A summary of a map for `mapdelta map inspect`: counts, bounds, cameras, statistics.

use mapdelta_geom::geodesy::LocalTangentFrame;
use nalgebra::Vector3;
use serde::Serialize;

use crate::free_space::FreeSpaceStats;
use crate::reader::Map;

/// Geodetic bounds (over the 8 corners of the ENU bounding box).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GeodeticBounds {
    /// Smallest latitude, degrees.
    pub lat_min_deg: f64,
    /// Largest latitude, degrees.
    pub lat_max_deg: f64,
    /// Smallest longitude, degrees.
    pub lon_min_deg: f64,
    /// Largest longitude, degrees.
    pub lon_max_deg: f64,
    /// Smallest ellipsoidal height, metres.
    pub h_min_m: f64,
    /// Largest ellipsoidal height, metres.
    pub h_max_m: f64,
}

/// Minimum, mean and maximum of a quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// Smallest value.
    pub min: f64,
    /// Mean value.
    pub mean: f64,
    /// Largest value.
    pub max: f64,
}

impl Stats {
    fn of(values: impl Iterator<Item = f64>) -> Option<Self> {
        let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0u64);
        for v in values {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v;
            n += 1;
        }
        (n > 0).then(|| Stats {
            min: lo,
            mean: sum / n as f64,
            max: hi,
        })
    }
}

/// A camera as shown by `inspect`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraSummary {
    /// COLMAP `CAMERA_ID`.
    pub camera_id: u32,
    /// Model name (`SIMPLE_RADIAL`, ...).
    pub model: String,
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Parameters in COLMAP's order.
    pub params: Vec<f64>,
}

/// A section as shown by `inspect`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SectionSummary {
    /// Name.
    pub name: String,
    /// Byte offset.
    pub offset: u64,
    /// Length, bytes.
    pub length: u64,
    /// Stored CRC-32.
    pub crc32: u32,
}

/// Everything `inspect` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapSummary {
    /// Format version of the file.
    pub format_version: u32,
    /// Who wrote it.
    pub created_by: String,
    /// File size, bytes.
    pub file_size_bytes: u64,
    /// Number of points.
    pub point_count: usize,
    /// Number of non-empty voxels.
    pub voxel_count: usize,
    /// Voxel edge length, metres.
    pub voxel_size_m: f64,
    /// Grid size in voxels (E, N, U).
    pub grid_dims: [u32; 3],
    /// WGS84 origin (lat deg, lon deg, ellipsoidal height m).
    pub origin: [f64; 3],
    /// ENU bounding box minimum, metres.
    pub bounds_min_enu_m: [f32; 3],
    /// ENU bounding box maximum, metres.
    pub bounds_max_enu_m: [f32; 3],
    /// The bounding box in WGS84.
    pub bounds_geodetic: GeodeticBounds,
    /// Cameras.
    pub cameras: Vec<CameraSummary>,
    /// L2 norm of the descriptors (COLMAP's are about 512).
    pub descriptor_l2_norm: Option<Stats>,
    /// Descriptors that are all zero (should be none).
    pub zero_descriptors: usize,
    /// Track lengths.
    pub track_len: Option<Stats>,
    /// Reprojection errors, pixels.
    pub reproj_error_px: Option<Stats>,
    /// Half-angle of the view cones, degrees.
    pub view_cone_half_angle_deg: Option<Stats>,
    /// Closest observing distance, metres.
    pub min_distance_m: Option<Stats>,
    /// Furthest observing distance, metres.
    pub max_distance_m: Option<Stats>,
    /// The section table.
    pub sections: Vec<SectionSummary>,
    /// The free-space map, if the file has one.
    pub free_space: Option<FreeSpaceStats>,
}

impl MapSummary {
    /// Summarises a map (one pass over the points).
    pub fn of<D: AsRef<[u8]>>(map: &Map<D>) -> Self {
        let (lo, hi) = map.bounds_enu_m();
        let frame = LocalTangentFrame::new(map.origin());
        let mut g = GeodeticBounds {
            lat_min_deg: f64::INFINITY,
            lat_max_deg: f64::NEG_INFINITY,
            lon_min_deg: f64::INFINITY,
            lon_max_deg: f64::NEG_INFINITY,
            h_min_m: f64::INFINITY,
            h_max_m: f64::NEG_INFINITY,
        };
        for corner in 0..8 {
            let pick = |axis: usize| {
                f64::from(if corner >> axis & 1 == 0 {
                    lo[axis]
                } else {
                    hi[axis]
                })
            };
            let p = frame.geodetic_from_enu(&Vector3::new(pick(0), pick(1), pick(2)));
            g.lat_min_deg = g.lat_min_deg.min(p.lat_deg);
            g.lat_max_deg = g.lat_max_deg.max(p.lat_deg);
            g.lon_min_deg = g.lon_min_deg.min(p.lon_deg);
            g.lon_max_deg = g.lon_max_deg.max(p.lon_deg);
            g.h_min_m = g.h_min_m.min(p.h_ellipsoid_m);
            g.h_max_m = g.h_max_m.max(p.h_ellipsoid_m);
        }
        let cameras = map
            .camera_records()
            .iter()
            .zip(map.cameras())
            .map(|(rec, cam)| CameraSummary {
                camera_id: rec.camera_id,
                model: cam.model().name().to_string(),
                width_px: rec.width_px,
                height_px: rec.height_px,
                params: rec.params.clone(),
            })
            .collect();
        let descs = map.descriptors();
        let norms = || {
            descs.iter().map(|d| {
                f64::from(d.iter().map(|&x| u32::from(x) * u32::from(x)).sum::<u32>()).sqrt()
            })
        };
        let vis = map.visibility();
        let o = map.origin();
        let grid = map.grid();
        MapSummary {
            format_version: map.format_version(),
            created_by: map.created_by().to_string(),
            file_size_bytes: map.as_bytes().len() as u64,
            point_count: map.len(),
            voxel_count: map.voxels().len(),
            voxel_size_m: grid.voxel_size_m,
            grid_dims: grid.dims,
            origin: [o.lat_deg, o.lon_deg, o.h_ellipsoid_m],
            bounds_min_enu_m: lo,
            bounds_max_enu_m: hi,
            bounds_geodetic: g,
            cameras,
            descriptor_l2_norm: Stats::of(norms()),
            zero_descriptors: norms().filter(|&n| n == 0.0).count(),
            track_len: Stats::of(vis.iter().map(|v| f64::from(v.track_len))),
            reproj_error_px: Stats::of(vis.iter().map(|v| f64::from(v.reproj_error_px))),
            view_cone_half_angle_deg: Stats::of(vis.iter().map(|v| {
                f64::from(v.cos_max_view_angle)
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees()
            })),
            min_distance_m: Stats::of(vis.iter().map(|v| f64::from(v.min_distance_m))),
            max_distance_m: Stats::of(vis.iter().map(|v| f64::from(v.max_distance_m))),
            sections: map
                .sections()
                .into_iter()
                .map(|s| SectionSummary {
                    name: s.name,
                    offset: s.entry.offset,
                    length: s.entry.length,
                    crc32: s.entry.crc32,
                })
                .collect(),
            free_space: map.free_space().map(|f| f.stats()),
        }
    }
}
