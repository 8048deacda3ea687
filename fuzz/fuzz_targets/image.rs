//! Image decoding within the pixel budget: any bytes as a JPEG or PNG. The budget is the
//! default's aspect ratio with a smaller pixel count, so a hostile header cannot make a run
//! slow by asking for 50 Mpx of pixels.

use mapdelta_imageio::{decode, ImageLimits};

fn main() {
    let limits = ImageLimits {
        max_pixels: 4_000_000,
        ..ImageLimits::DEFAULT
    };
    afl::fuzz!(|data: &[u8]| {
        if let Ok(img) = decode(data, &limits) {
            let (w, h) = (img.width(), img.height());
            assert!(u64::from(w) * u64::from(h) <= limits.max_pixels);
            let _ = img.to_rgb8();
        }
    });
}
