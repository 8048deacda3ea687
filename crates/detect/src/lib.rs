//! Change detection: project the map into a frame, directed-search matching, pose refinement, change regions.
