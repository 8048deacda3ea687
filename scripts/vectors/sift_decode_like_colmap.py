#!/usr/bin/env python3
"""Decode JPEGs the way COLMAP 3.8 does (FreeImage -> libjpeg(-turbo) with its default flags:
fast integer IDCT, no fancy chroma upsampling; then FreeImage's Rec.709 grey conversion) and
write binary PGMs, to measure how much of the SIFT difference comes from the JPEG decoder.

usage: sift_decode_like_colmap.py [--png] OUT_DIR IMAGE.jpg...   (needs `pip install simplejpeg`)

--png writes `<stem>_colmap_grey.png` (lossless, smaller) instead of `<stem>.pgm`; that is how
tests/fixtures/sift/map_0000_colmap_grey.png was made.
"""
import pathlib
import sys

import numpy as np
import simplejpeg


def main() -> None:
    args = sys.argv[1:]
    png = bool(args) and args[0] == "--png"
    if png:
        args = args[1:]
    out = pathlib.Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    for p in map(pathlib.Path, args[1:]):
        rgb = simplejpeg.decode_jpeg(p.read_bytes(), colorspace="RGB", fastdct=True, fastupsample=True)
        rgb = rgb.astype(np.float32)
        grey = (np.float32(0.2126) * rgb[..., 0] + np.float32(0.7152) * rgb[..., 1]
                + np.float32(0.0722) * rgb[..., 2] + np.float32(0.5))
        grey = np.clip(grey, 0, 255).astype(np.uint8)
        h, w = grey.shape
        if png:
            import cv2

            cv2.imwrite(str(out / (p.stem + "_colmap_grey.png")), grey, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        else:
            (out / (p.stem + ".pgm")).write_bytes(b"P5\n%d %d\n255\n" % (w, h) + grey.tobytes())


if __name__ == "__main__":
    main()
