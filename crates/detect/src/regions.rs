//! Change regions: clusters of unmatched features (owned by the cluster helper).

/// A region of the frame that looks new.
#[derive(Debug, Clone, PartialEq)]
pub struct ChangeRegion {
    /// Bounding box `[x_min, y_min, x_max, y_max]`, pixels.
    pub bbox_px: [f32; 4],
    /// Number of features in the cluster.
    pub feature_count: usize,
    /// Features per pixel² of the box.
    pub density: f32,
    /// Change score (higher = more likely a genuinely new object).
    pub score: f32,
    /// Indices of the frame features in the cluster.
    pub feature_indices: Vec<u32>,
}
