//! Label-identity with scikit-learn: vectors written by `scripts/vectors/dbscan_gen_vectors.py`, and a
//! property test against the literal transcription of scikit-learn's algorithm.

use mapdelta_dbscan::testing::dbscan_reference;
use mapdelta_dbscan::{dbscan, Clustering, Dbscan, DbscanParams};
use proptest::prelude::*;
use serde::Deserialize;

#[derive(Deserialize)]
struct Vector {
    name: String,
    eps: f64,
    min_samples: usize,
    points: Vec<[f64; 2]>,
    labels: Vec<i32>,
    core: Vec<bool>,
}

fn load_vectors() -> Vec<Vector> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/vectors");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .expect("vector dir")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|p| {
            let text = std::fs::read_to_string(p).expect("read vector");
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        })
        .collect()
}

#[test]
fn labels_identical_to_sklearn() {
    let vectors = load_vectors();
    assert!(vectors.len() >= 15, "expected the committed vectors");
    let mut runner = Dbscan::new();
    let mut out = Clustering::default();
    for v in &vectors {
        let points: Vec<[f32; 2]> = v
            .points
            .iter()
            .map(|p| {
                let q = [p[0] as f32, p[1] as f32];
                assert_eq!(
                    f64::from(q[0]),
                    p[0],
                    "{}: coordinate not f32-exact",
                    v.name
                );
                assert_eq!(
                    f64::from(q[1]),
                    p[1],
                    "{}: coordinate not f32-exact",
                    v.name
                );
                q
            })
            .collect();
        let params = DbscanParams {
            eps: v.eps,
            min_points: v.min_samples,
        };
        // Reused runner (scratch buffers from the previous vector) and a fresh one agree.
        runner.run(&points, &params, &mut out).expect("dbscan");
        assert_eq!(
            out.labels, v.labels,
            "{}: labels differ from sklearn",
            v.name
        );
        assert_eq!(
            out.is_core, v.core,
            "{}: core flags differ from sklearn",
            v.name
        );
        let expected_clusters = v
            .labels
            .iter()
            .copied()
            .max()
            .map_or(0, |m| (m + 1) as usize);
        assert_eq!(out.num_clusters, expected_clusters, "{}", v.name);
        assert_eq!(dbscan(&points, &params).expect("dbscan"), out, "{}", v.name);
        if points.len() <= 3000 {
            assert_eq!(
                dbscan_reference(&points, &params).expect("reference"),
                out,
                "{}: reference",
                v.name
            );
        }
    }
}

fn point_strategy() -> impl Strategy<Value = Vec<[f32; 2]>> {
    // Quarter-pixel coordinates make exact-eps ties frequent.
    prop::collection::vec((0u16..400, 0u16..400), 0..300).prop_map(|v| {
        v.into_iter()
            .map(|(x, y)| [f32::from(x) * 0.25, f32::from(y) * 0.25])
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]
    #[test]
    fn grid_matches_reference(points in point_strategy(), eps_q in 1u8..24, min_points in 1usize..8) {
        let params = DbscanParams { eps: f64::from(eps_q) * 0.25, min_points };
        let fast = dbscan(&points, &params).expect("dbscan");
        let slow = dbscan_reference(&points, &params).expect("reference");
        prop_assert_eq!(fast, slow);
    }
}
