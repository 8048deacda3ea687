//! Exact, deterministic, grid-accelerated DBSCAN over 2D points, label-identical to scikit-learn.
