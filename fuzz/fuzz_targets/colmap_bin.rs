//! COLMAP's BIN model: `cameras.bin`, `images.bin`, `points3D.bin` in one input, the first two
//! preceded by their length (u32 little-endian).

fn take<'a>(data: &mut &'a [u8]) -> Option<&'a [u8]> {
    let len = u32::from_le_bytes(data.get(..4)?.try_into().ok()?) as usize;
    let part = data.get(4..4usize.checked_add(len)?)?;
    *data = &data[4 + len..];
    Some(part)
}

fn main() {
    afl::fuzz!(|data: &[u8]| {
        let mut rest = data;
        let (Some(c), Some(i)) = (take(&mut rest), take(&mut rest)) else {
            return;
        };
        if let Ok(model) = mapdelta_colmap::binary::parse_binary_model(c, i, rest) {
            let _ = mapdelta_colmap::binary::encode_binary_model(&model);
        }
    });
}
