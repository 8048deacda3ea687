//! COLMAP's `database.db`: any bytes as an SQLite file, then every table the map build reads.

fn main() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let path = dir.path().join("database.db");
    afl::fuzz!(|data: &[u8]| {
        if std::fs::write(&path, data).is_err() {
            return;
        }
        let Ok(db) = mapdelta_colmap::database::Database::open(&path) else {
            return;
        };
        let _ = db.cameras();
        if let Ok(images) = db.images() {
            for img in images.iter().take(8) {
                if let Ok(k) = db.keypoints(img.image_id) {
                    for j in 0..k.len().min(64) {
                        let _ = (k.xy(j), k.scale(j), k.orientation_rad(j));
                    }
                }
                let _ = db.descriptors(img.image_id);
            }
        }
    });
}
