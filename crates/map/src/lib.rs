//! The mapdelta binary map: compiled from a COLMAP model, memory-mapped, validated, with a spatial index for frustum queries.
