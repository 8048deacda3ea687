//! The map reader: `Map::from_bytes` on any bytes, then every accessor, the verifiers and a
//! frustum query. Nothing may panic or read out of bounds, whatever the bytes.

use mapdelta_map::{AlignedBytes, Frustum, Map};
use nalgebra::{UnitQuaternion, Vector3};

fn frustum() -> Option<Frustum> {
    let fwd = Vector3::new(1.0, 1.0, -0.8).normalize();
    let right = fwd.cross(&Vector3::z()).normalize();
    let down = fwd.cross(&right);
    let m = nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
    let rot = UnitQuaternion::from_matrix(&m);
    let t = -(rot * Vector3::new(-20.0, -20.0, 15.0));
    Frustum::from_tan_bounds(&rot, &t, [-0.6, 0.6], [-0.4, 0.4], 0.5, 200.0).ok()
}

fn main() {
    let frustum = frustum();
    afl::fuzz!(|data: &[u8]| {
        let bytes = AlignedBytes::copy_from(data);
        let Ok(map) = Map::from_bytes(bytes.as_ref()) else {
            return;
        };
        let _ = map.verify();
        let n = map.len();
        let positions = map.positions_enu_m();
        let _ = (map.descriptors().len(), map.visibility().len(), map.point_ids().len());
        let _ = (map.voxels().len(), map.grid(), map.origin(), map.sections());
        let _ = (map.cameras(), map.camera_records().len(), map.is_empty());
        if let Some(fs) = map.free_space() {
            let _ = fs.stats();
            for p in positions.iter().take(16) {
                let _ = fs.occupancy_at(*p);
                let _ = fs.segment_occupancy(*p, [0.0, 0.0, 10.0]);
            }
        }
        if let Some(f) = &frustum {
            let mut seen = 0usize;
            for r in map.query_frustum(f) {
                let (a, b) = (r.start as usize, r.end as usize);
                assert!(a <= b && b <= n, "range {a}..{b} of {n} points");
                seen += positions.get(a..b).map_or(0, <[_]>::len);
            }
            assert!(seen <= n.saturating_mul(8));
        }
    });
}
