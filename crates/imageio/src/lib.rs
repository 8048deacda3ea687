//! Decoding outside images (JPEG, PNG) strictly and within a pixel budget.
//!
//! Every image mapdelta reads from outside (camera frames in `replay` and `run`, images given
//! to `features extract` and `classify`) goes through [`decode`] or [`read_image`]:
//!
//! 1. the format is recognised by its signature (JPEG or PNG, nothing else);
//! 2. the file's structure is walked to its end marker (JPEG: marker segments and scan data
//!    up to EOI; PNG: chunks up to IEND): a truncated or cut file is an error
//!    ([`DecodeError::Truncated`]) instead of an image whose missing part decodes as grey;
//! 3. the size is read from the header and checked against [`ImageLimits`] (pixel budget,
//!    longest side, aspect ratio) **before** any pixel buffer is allocated;
//! 4. only then the pixels are decoded, with the decoder's own allocation limit set to the
//!    budget.
//!
//! The default budget, [`ImageLimits::DEFAULT`], is stated in `docs/formats.md`.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageFormat, ImageReader};
use mapdelta_files::FileError;

/// What an image may be before it is decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageLimits {
    /// Largest `width * height`, pixels.
    pub max_pixels: u64,
    /// Largest side, pixels.
    pub max_side_px: u32,
    /// Largest ratio of the longer side to the shorter one.
    pub max_aspect_ratio: f64,
    /// Largest encoded file, bytes (read whole into memory).
    pub max_file_bytes: u64,
}

impl ImageLimits {
    /// 50 Mpx (an 8192 x 6144 frame), sides up to 16384 px, aspect ratio up to 10:1, files up
    /// to 128 MiB: far above any camera frame mapdelta processes, far below what would exhaust
    /// a companion computer (a decoded 50 Mpx RGB image is 150 MB).
    pub const DEFAULT: Self = Self {
        max_pixels: 50_000_000,
        max_side_px: 16_384,
        max_aspect_ratio: 10.0,
        max_file_bytes: 128 << 20,
    };

    /// Checks a `width_px` x `height_px` image against the limits.
    pub fn check(&self, width_px: u32, height_px: u32) -> Result<(), DecodeError> {
        let size = || (width_px, height_px);
        if width_px == 0 || height_px == 0 {
            return Err(DecodeError::Empty {
                width_px,
                height_px,
            });
        }
        let pixels = u64::from(width_px) * u64::from(height_px);
        if pixels > self.max_pixels {
            let (width_px, height_px) = size();
            return Err(DecodeError::TooManyPixels {
                width_px,
                height_px,
                max_pixels: self.max_pixels,
            });
        }
        if width_px.max(height_px) > self.max_side_px {
            let (width_px, height_px) = size();
            return Err(DecodeError::SideTooLong {
                width_px,
                height_px,
                max_side_px: self.max_side_px,
            });
        }
        let ratio = f64::from(width_px.max(height_px)) / f64::from(width_px.min(height_px));
        if ratio > self.max_aspect_ratio {
            let (width_px, height_px) = size();
            return Err(DecodeError::AspectRatio {
                width_px,
                height_px,
                ratio,
                max_ratio: self.max_aspect_ratio,
            });
        }
        Ok(())
    }
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Why encoded bytes are not an acceptable image.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// Neither a JPEG nor a PNG signature.
    #[error("not a JPEG or PNG image (it starts with {head:02x?})")]
    UnknownFormat {
        /// The first bytes.
        head: Vec<u8>,
    },
    /// The file ends before its end marker.
    #[error(
        "truncated {format}: the data ends at byte {offset} inside {inside}, before the end marker"
    )]
    Truncated {
        /// `JPEG` or `PNG`.
        format: &'static str,
        /// The file's length, bytes.
        offset: usize,
        /// What was being read (`scan data`, `chunk IDAT`, ...).
        inside: String,
    },
    /// The structure is wrong.
    #[error("malformed {format} at byte {offset}: {message}")]
    Malformed {
        /// `JPEG` or `PNG`.
        format: &'static str,
        /// Where.
        offset: usize,
        /// What is wrong.
        message: String,
    },
    /// A side is zero.
    #[error("the image is {width_px}x{height_px} px: empty")]
    Empty {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
    },
    /// More pixels than the budget.
    #[error("the image is {width_px}x{height_px} px: more than the budget of {max_pixels} pixels")]
    TooManyPixels {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
        /// The budget.
        max_pixels: u64,
    },
    /// A side longer than allowed.
    #[error("the image is {width_px}x{height_px} px: a side is longer than {max_side_px} px")]
    SideTooLong {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
        /// The limit.
        max_side_px: u32,
    },
    /// Too elongated.
    #[error(
        "the image is {width_px}x{height_px} px: aspect ratio {ratio:.1}:1 is above {max_ratio}:1"
    )]
    AspectRatio {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
        /// Its ratio.
        ratio: f64,
        /// The limit.
        max_ratio: f64,
    },
    /// The header could not be read.
    #[error("reading the {format} header: {message}")]
    Header {
        /// `JPEG` or `PNG`.
        format: &'static str,
        /// The decoder's message.
        message: String,
    },
    /// The pixels could not be decoded.
    #[error("decoding the {format} pixels: {message}")]
    Pixels {
        /// `JPEG` or `PNG`.
        format: &'static str,
        /// The decoder's message.
        message: String,
    },
}

/// An image file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ReadImageError {
    /// Not a readable regular file of acceptable size.
    #[error(transparent)]
    File(#[from] FileError),
    /// Read, but not an acceptable image.
    #[error("{}: {source}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// Why.
        source: DecodeError,
    },
}

/// The two formats accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// JPEG (JFIF / EXIF).
    Jpeg,
    /// PNG.
    Png,
}

impl Format {
    /// Recognises the format by its signature.
    pub fn sniff(bytes: &[u8]) -> Result<Self, DecodeError> {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Ok(Self::Jpeg)
        } else if bytes.starts_with(&PNG_SIGNATURE) {
            Ok(Self::Png)
        } else {
            Err(DecodeError::UnknownFormat {
                head: bytes.iter().take(8).copied().collect(),
            })
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Jpeg => "JPEG",
            Self::Png => "PNG",
        }
    }

    fn image_format(self) -> ImageFormat {
        match self {
            Self::Jpeg => ImageFormat::Jpeg,
            Self::Png => ImageFormat::Png,
        }
    }
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// Walks a JPEG's marker segments and scan data up to its EOI marker. Bytes after EOI are
/// allowed (some cameras pad); an embedded EXIF thumbnail's EOI is inside its APP1 segment
/// and is skipped with the segment.
pub fn check_jpeg_structure(b: &[u8]) -> Result<(), DecodeError> {
    const F: &str = "JPEG";
    let truncated = |inside: &str| DecodeError::Truncated {
        format: F,
        offset: b.len(),
        inside: inside.to_string(),
    };
    let malformed = |offset: usize, message: String| DecodeError::Malformed {
        format: F,
        offset,
        message,
    };
    if !b.starts_with(&[0xFF, 0xD8]) {
        return Err(malformed(0, "no start-of-image marker".into()));
    }
    let mut i = 2;
    loop {
        match b.get(i) {
            None => return Err(truncated("the marker sequence")),
            Some(0xFF) => {}
            Some(other) => {
                return Err(malformed(
                    i,
                    format!("expected a marker (0xff), found 0x{other:02x}"),
                ))
            }
        }
        // Any number of 0xff fill bytes may precede a marker code.
        while b.get(i) == Some(&0xFF) {
            i += 1;
        }
        let Some(&code) = b.get(i) else {
            return Err(truncated("a marker"));
        };
        i += 1;
        match code {
            0xD9 => return Ok(()),
            0x01 | 0xD0..=0xD7 => continue,
            0x00 | 0xD8 => {
                return Err(malformed(
                    i - 1,
                    format!("unexpected marker 0xff{code:02x}"),
                ))
            }
            _ => {}
        }
        let what = format!("segment 0xff{code:02x}");
        let len_bytes = b.get(i..i + 2).ok_or_else(|| truncated(&what))?;
        let len = usize::from(u16::from_be_bytes([len_bytes[0], len_bytes[1]]));
        if len < 2 {
            return Err(malformed(i, format!("{what} has length {len}")));
        }
        let end = i + len;
        if end > b.len() {
            return Err(truncated(&what));
        }
        i = end;
        if code == 0xDA {
            // Entropy-coded scan data: 0xff is followed by 0x00 (a stuffed byte), a restart
            // marker, or a fill byte; anything else is the next marker.
            loop {
                let Some(p) = b
                    .get(i..)
                    .and_then(|rest| rest.iter().position(|&x| x == 0xFF))
                else {
                    return Err(truncated("scan data"));
                };
                let j = i + p;
                match b.get(j + 1) {
                    None => return Err(truncated("scan data")),
                    Some(0x00) | Some(0xD0..=0xD7) => i = j + 2,
                    Some(0xFF) => i = j + 1,
                    Some(_) => {
                        i = j;
                        break;
                    }
                }
            }
        }
    }
}

/// Walks a PNG's chunks up to IEND (lengths only; the decoder checks the CRCs).
pub fn check_png_structure(b: &[u8]) -> Result<(), DecodeError> {
    const F: &str = "PNG";
    if !b.starts_with(&PNG_SIGNATURE) {
        return Err(DecodeError::Malformed {
            format: F,
            offset: 0,
            message: "no PNG signature".into(),
        });
    }
    let mut i = PNG_SIGNATURE.len();
    loop {
        let Some(head) = b.get(i..i + 8) else {
            return Err(DecodeError::Truncated {
                format: F,
                offset: b.len(),
                inside: "a chunk header".into(),
            });
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]);
        let kind = String::from_utf8_lossy(&head[4..8]).into_owned();
        if len > 0x7FFF_FFFF {
            return Err(DecodeError::Malformed {
                format: F,
                offset: i,
                message: format!("chunk {kind} has length {len}"),
            });
        }
        let end = i + 12 + len as usize;
        if end > b.len() {
            return Err(DecodeError::Truncated {
                format: F,
                offset: b.len(),
                inside: format!("chunk {kind}"),
            });
        }
        if &head[4..8] == b"IEND" {
            return Ok(());
        }
        i = end;
    }
}

/// The format and size of an encoded image, from its header, after the structure check.
pub fn probe(bytes: &[u8]) -> Result<(Format, u32, u32), DecodeError> {
    let format = Format::sniff(bytes)?;
    match format {
        Format::Jpeg => check_jpeg_structure(bytes)?,
        Format::Png => check_png_structure(bytes)?,
    }
    let (w, h) = ImageReader::with_format(Cursor::new(bytes), format.image_format())
        .into_dimensions()
        .map_err(|e| DecodeError::Header {
            format: format.name(),
            message: e.to_string(),
        })?;
    Ok((format, w, h))
}

/// Decodes a JPEG or PNG held in memory, within `limits` (see the crate docs for the order
/// of the checks).
pub fn decode(bytes: &[u8], limits: &ImageLimits) -> Result<DynamicImage, DecodeError> {
    let (format, w, h) = probe(bytes)?;
    limits.check(w, h)?;
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format.image_format());
    let mut decoder_limits = image::Limits::default();
    decoder_limits.max_image_width = Some(w);
    decoder_limits.max_image_height = Some(h);
    // Room for the decoded pixels at up to 16 bits x 4 channels, plus the decoder's buffers.
    decoder_limits.max_alloc = Some(limits.max_pixels.saturating_mul(8).max(64 << 20));
    reader.limits(decoder_limits);
    reader.decode().map_err(|e| DecodeError::Pixels {
        format: format.name(),
        message: e.to_string(),
    })
}

/// Reads and decodes an image file: a regular file of at most `limits.max_file_bytes`,
/// decoded by [`decode`].
pub fn read_image(path: &Path, limits: &ImageLimits) -> Result<DynamicImage, ReadImageError> {
    let bytes = mapdelta_files::read_regular(path, limits.max_file_bytes, "an image")?;
    decode(&bytes, limits).map_err(|source| ReadImageError::Decode {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encoded(w: u32, h: u32, format: ImageFormat) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 13 % 256) as u8,
                ((x + y) % 256) as u8,
            ])
        });
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, format).expect("encode");
        out.into_inner()
    }

    /// A 1 x `h` grey PNG: tiny on disk, huge if resized by its aspect ratio.
    fn thin_png(h: u32) -> Vec<u8> {
        let img = image::GrayImage::from_pixel(1, h, image::Luma([128]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, ImageFormat::Png).expect("encode");
        out.into_inner()
    }

    #[test]
    fn whole_jpeg_and_png_decode() {
        for f in [ImageFormat::Jpeg, ImageFormat::Png] {
            let bytes = encoded(64, 48, f);
            let img = decode(&bytes, &ImageLimits::DEFAULT).expect("decodes");
            assert_eq!((img.width(), img.height()), (64, 48));
        }
    }

    #[test]
    fn every_cut_of_a_jpeg_is_refused() {
        let bytes = encoded(96, 64, ImageFormat::Jpeg);
        // The image crate alone decodes most of these cuts, filling the rest with grey.
        for cut in (1..bytes.len()).step_by(7).chain([bytes.len() - 1]) {
            let e =
                decode(&bytes[..cut], &ImageLimits::DEFAULT).expect_err("a cut JPEG is no image");
            assert!(
                matches!(
                    e,
                    DecodeError::Truncated { .. }
                        | DecodeError::Malformed { .. }
                        | DecodeError::UnknownFormat { .. }
                ),
                "cut at {cut}: {e}"
            );
        }
        // Padding after EOI is fine.
        let mut padded = bytes.clone();
        padded.extend_from_slice(&[0, 0, 0, 0]);
        decode(&padded, &ImageLimits::DEFAULT).expect("padding after EOI");
    }

    #[test]
    fn every_cut_of_a_png_is_refused() {
        let bytes = encoded(40, 30, ImageFormat::Png);
        for cut in 1..bytes.len() {
            assert!(
                decode(&bytes[..cut], &ImageLimits::DEFAULT).is_err(),
                "cut at {cut}"
            );
        }
    }

    #[test]
    fn a_tiny_file_of_a_huge_or_thin_image_is_refused_before_decoding() {
        // 1 x 16000: a few KB; a resize to 256 px on the short side would take GBs.
        let thin = thin_png(16_000);
        assert!(thin.len() < 64 << 10, "{} bytes", thin.len());
        let e = decode(&thin, &ImageLimits::DEFAULT).expect_err("too thin");
        assert!(matches!(e, DecodeError::AspectRatio { .. }), "{e}");
        assert!(e.to_string().contains("1x16000 px"), "{e}");
        let small = ImageLimits {
            max_pixels: 1000,
            ..ImageLimits::DEFAULT
        };
        let e = decode(&encoded(40, 30, ImageFormat::Png), &small).expect_err("budget");
        assert!(matches!(e, DecodeError::TooManyPixels { .. }), "{e}");
        let side = ImageLimits {
            max_side_px: 39,
            ..ImageLimits::DEFAULT
        };
        let e = decode(&encoded(40, 30, ImageFormat::Jpeg), &side).expect_err("side");
        assert!(matches!(e, DecodeError::SideTooLong { .. }), "{e}");
    }

    #[test]
    fn limits_check_every_bound() {
        let l = ImageLimits::DEFAULT;
        l.check(1280, 720).expect("a camera frame");
        l.check(8192, 6103).expect("within 50 Mpx");
        assert!(matches!(l.check(0, 5), Err(DecodeError::Empty { .. })));
        assert!(matches!(
            l.check(16_000, 16_000),
            Err(DecodeError::TooManyPixels { .. })
        ));
        assert!(matches!(
            l.check(20_000, 2_100),
            Err(DecodeError::SideTooLong { .. })
        ));
        assert!(matches!(
            l.check(1101, 110),
            Err(DecodeError::AspectRatio { .. })
        ));
        l.check(1100, 110).expect("exactly 10:1");
    }

    #[test]
    fn other_formats_and_garbage_are_refused() {
        let e = decode(b"GIF89a....", &ImageLimits::DEFAULT).expect_err("gif");
        assert!(matches!(e, DecodeError::UnknownFormat { .. }), "{e}");
        let e = decode(b"\xff\xd8\xff garbage", &ImageLimits::DEFAULT).expect_err("garbage");
        assert!(
            matches!(
                e,
                DecodeError::Malformed { .. } | DecodeError::Truncated { .. }
            ),
            "{e}"
        );
        assert!(decode(&[], &ImageLimits::DEFAULT).is_err());
    }

    #[test]
    fn a_jpeg_with_an_embedded_thumbnail_is_walked_past_the_thumbnail_eoi() {
        let main = encoded(32, 24, ImageFormat::Jpeg);
        let thumb = encoded(8, 8, ImageFormat::Jpeg);
        // APP1 segment holding the thumbnail (as EXIF does), inserted after SOI.
        let mut app1 = vec![0xFF, 0xE1];
        let len = (thumb.len() + 2) as u16;
        app1.extend_from_slice(&len.to_be_bytes());
        app1.extend_from_slice(&thumb);
        let mut with_thumb = main[..2].to_vec();
        with_thumb.extend_from_slice(&app1);
        with_thumb.extend_from_slice(&main[2..]);
        check_jpeg_structure(&with_thumb).expect("whole");
        // Cut inside the main scan: the thumbnail's EOI must not make it look whole.
        let cut = with_thumb.len() - 40;
        assert!(matches!(
            check_jpeg_structure(&with_thumb[..cut]),
            Err(DecodeError::Truncated { .. })
        ));
    }

    #[test]
    fn read_image_names_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("frame_0001.jpg");
        let bytes = encoded(64, 48, ImageFormat::Jpeg);
        std::fs::write(&p, &bytes[..bytes.len() / 2]).expect("write");
        let e = read_image(&p, &ImageLimits::DEFAULT).expect_err("truncated");
        assert!(
            e.to_string().contains("frame_0001.jpg: truncated JPEG"),
            "{e}"
        );
        let e = read_image(dir.path(), &ImageLimits::DEFAULT).expect_err("a directory");
        assert!(e.to_string().contains("not a regular file"), "{e}");
    }
}
