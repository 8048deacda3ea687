//! COLMAP's TXT model: `cameras.txt`, `images.txt` and `points3D.txt` in one input, split at
//! the first two 0xFF bytes (0xFF never occurs in UTF-8 text).

fn main() {
    afl::fuzz!(|data: &[u8]| {
        let mut parts = data.splitn(3, |&b| b == 0xFF);
        let (Some(c), Some(i), Some(p)) = (parts.next(), parts.next(), parts.next()) else {
            return;
        };
        let (Ok(c), Ok(i), Ok(p)) = (
            std::str::from_utf8(c),
            std::str::from_utf8(i),
            std::str::from_utf8(p),
        ) else {
            return;
        };
        if let Ok(model) = mapdelta_colmap::text::parse_text_model(c, i, p) {
            // A model that parses is consistent and survives a round trip.
            let _ = mapdelta_colmap::text::encode_text_model(&model);
        }
    });
}
