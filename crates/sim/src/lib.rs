//! The thesis change-detection simulator: simulated views of a map with a new object, under trial noise levels.
