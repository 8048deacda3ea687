//! COLMAP camera model ids, names and parameter counts (COLMAP 3.8 `src/base/camera_models.h`).
//!
//! `mapdelta-geom` implements the projection of these models; this table only validates what a
//! model file or database declares, so that this crate does not depend on the geometry crate.

/// One COLMAP camera model: id as stored in BIN files and the database, name as in TXT files,
/// and the number of parameters COLMAP stores for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraModelInfo {
    /// Model id (`CAMERA_MODEL_DEFINITIONS(id, ...)`).
    pub model_id: i32,
    /// Model name as written in `cameras.txt`.
    pub name: &'static str,
    /// Number of `params` in COLMAP's order.
    pub num_params: usize,
}

/// Every camera model COLMAP 3.8 writes, indexed by model id.
pub const CAMERA_MODELS: [CameraModelInfo; 11] = [
    CameraModelInfo {
        model_id: 0,
        name: "SIMPLE_PINHOLE",
        num_params: 3,
    },
    CameraModelInfo {
        model_id: 1,
        name: "PINHOLE",
        num_params: 4,
    },
    CameraModelInfo {
        model_id: 2,
        name: "SIMPLE_RADIAL",
        num_params: 4,
    },
    CameraModelInfo {
        model_id: 3,
        name: "RADIAL",
        num_params: 5,
    },
    CameraModelInfo {
        model_id: 4,
        name: "OPENCV",
        num_params: 8,
    },
    CameraModelInfo {
        model_id: 5,
        name: "OPENCV_FISHEYE",
        num_params: 8,
    },
    CameraModelInfo {
        model_id: 6,
        name: "FULL_OPENCV",
        num_params: 12,
    },
    CameraModelInfo {
        model_id: 7,
        name: "FOV",
        num_params: 5,
    },
    CameraModelInfo {
        model_id: 8,
        name: "SIMPLE_RADIAL_FISHEYE",
        num_params: 4,
    },
    CameraModelInfo {
        model_id: 9,
        name: "RADIAL_FISHEYE",
        num_params: 5,
    },
    CameraModelInfo {
        model_id: 10,
        name: "THIN_PRISM_FISHEYE",
        num_params: 12,
    },
];

/// The model with this COLMAP id, or `None` for an id COLMAP 3.8 does not define.
pub fn camera_model_by_id(model_id: i32) -> Option<CameraModelInfo> {
    CAMERA_MODELS
        .iter()
        .copied()
        .find(|m| m.model_id == model_id)
}

/// The model with this COLMAP name (exact, upper case as COLMAP writes it).
pub fn camera_model_by_name(name: &str) -> Option<CameraModelInfo> {
    CAMERA_MODELS.iter().copied().find(|m| m.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_indices_and_names_unique() {
        for (i, m) in CAMERA_MODELS.iter().enumerate() {
            assert_eq!(m.model_id as usize, i);
            assert_eq!(camera_model_by_name(m.name), Some(*m));
            assert_eq!(camera_model_by_id(m.model_id), Some(*m));
        }
        assert_eq!(camera_model_by_id(11), None);
        assert_eq!(camera_model_by_id(-1), None);
        assert_eq!(camera_model_by_name("simple_radial"), None);
    }
}
