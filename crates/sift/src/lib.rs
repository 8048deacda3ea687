//! A pure-Rust SIFT extractor whose keypoints and descriptors match COLMAP's (VLFeat) CPU SIFT.
