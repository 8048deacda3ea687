//! [`PixelBox`]: an axis-aligned box in image pixels.

use thiserror::Error;

/// A box given with a non-finite or inverted edge.
#[derive(Debug, Error, Clone, Copy, PartialEq)]
#[error("box [{x_min_px}, {y_min_px}, {x_max_px}, {y_max_px}] px is not finite or is inverted")]
pub struct BoxError {
    /// Left edge as given.
    pub x_min_px: f64,
    /// Top edge as given.
    pub y_min_px: f64,
    /// Right edge as given.
    pub x_max_px: f64,
    /// Bottom edge as given.
    pub y_max_px: f64,
}

/// An axis-aligned box in image pixel coordinates: x to the right, y down, origin at the top-left
/// corner of the top-left pixel; `max` edges are exclusive (a pixel `i` spans `[i, i + 1)`).
///
/// Finite and not inverted by construction (`x_min_px <= x_max_px`, `y_min_px <= y_max_px`); it
/// may be empty (zero width or height).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelBox {
    x_min_px: f64,
    y_min_px: f64,
    x_max_px: f64,
    y_max_px: f64,
}

impl PixelBox {
    /// The box with these edges; an error when one is not finite or a `max` edge is less than
    /// its `min` edge.
    pub fn new(
        x_min_px: f64,
        y_min_px: f64,
        x_max_px: f64,
        y_max_px: f64,
    ) -> Result<PixelBox, BoxError> {
        let finite = [x_min_px, y_min_px, x_max_px, y_max_px]
            .iter()
            .all(|v| v.is_finite());
        if finite && x_min_px <= x_max_px && y_min_px <= y_max_px {
            Ok(PixelBox {
                x_min_px,
                y_min_px,
                x_max_px,
                y_max_px,
            })
        } else {
            Err(BoxError {
                x_min_px,
                y_min_px,
                x_max_px,
                y_max_px,
            })
        }
    }

    /// The box `[x_min, y_min, x_max, y_max]`, pixels (see [`PixelBox::new`]).
    pub fn from_array(b: [f64; 4]) -> Result<PixelBox, BoxError> {
        PixelBox::new(b[0], b[1], b[2], b[3])
    }

    /// The box `[x_min, y_min, x_max, y_max]`, pixels, in single precision (converted exactly).
    pub fn from_f32(b: [f32; 4]) -> Result<PixelBox, BoxError> {
        PixelBox::from_array(b.map(f64::from))
    }

    /// The whole of a `width_px` x `height_px` image.
    pub fn whole(width_px: u32, height_px: u32) -> PixelBox {
        PixelBox {
            x_min_px: 0.0,
            y_min_px: 0.0,
            x_max_px: f64::from(width_px),
            y_max_px: f64::from(height_px),
        }
    }

    /// Left edge, pixels.
    pub fn x_min_px(&self) -> f64 {
        self.x_min_px
    }
    /// Top edge, pixels.
    pub fn y_min_px(&self) -> f64 {
        self.y_min_px
    }
    /// Right edge (exclusive), pixels.
    pub fn x_max_px(&self) -> f64 {
        self.x_max_px
    }
    /// Bottom edge (exclusive), pixels.
    pub fn y_max_px(&self) -> f64 {
        self.y_max_px
    }
    /// `[x_min, y_min, x_max, y_max]`, pixels.
    pub fn to_array(&self) -> [f64; 4] {
        [self.x_min_px, self.y_min_px, self.x_max_px, self.y_max_px]
    }

    /// Width, pixels (>= 0).
    pub fn width_px(&self) -> f64 {
        self.x_max_px - self.x_min_px
    }
    /// Height, pixels (>= 0).
    pub fn height_px(&self) -> f64 {
        self.y_max_px - self.y_min_px
    }
    /// Area, square pixels (>= 0; infinite only when the product overflows).
    pub fn area_px2(&self) -> f64 {
        self.width_px() * self.height_px()
    }
    /// Whether the box has zero width or height.
    pub fn is_empty(&self) -> bool {
        !(self.width_px() > 0.0 && self.height_px() > 0.0)
    }
    /// Whether the box is non-empty and lies inside a `width_px` x `height_px` image.
    pub fn is_inside_image(&self, width_px: u32, height_px: u32) -> bool {
        !self.is_empty()
            && self.x_min_px >= 0.0
            && self.y_min_px >= 0.0
            && self.x_max_px <= f64::from(width_px)
            && self.y_max_px <= f64::from(height_px)
    }

    /// The box clipped to a `width_px` x `height_px` image (empty when it lies outside).
    pub fn clip(&self, width_px: u32, height_px: u32) -> PixelBox {
        let (w, h) = (f64::from(width_px), f64::from(height_px));
        // Clamping is monotone, so the edges stay ordered.
        PixelBox {
            x_min_px: self.x_min_px.clamp(0.0, w),
            y_min_px: self.y_min_px.clamp(0.0, h),
            x_max_px: self.x_max_px.clamp(0.0, w),
            y_max_px: self.y_max_px.clamp(0.0, h),
        }
    }

    /// Intersection over union, in `[0, 1]`: 0 when the union is empty or its area overflows.
    pub fn iou(&self, other: &PixelBox) -> f64 {
        let (a, b) = (self, other);
        let iw = (a.x_max_px.min(b.x_max_px) - a.x_min_px.max(b.x_min_px)).max(0.0);
        let ih = (a.y_max_px.min(b.y_max_px) - a.y_min_px.max(b.y_min_px)).max(0.0);
        let inter = iw * ih;
        let union = a.area_px2() + b.area_px2() - inter;
        if union > 0.0 && inter.is_finite() && union.is_finite() {
            inter / union
        } else {
            0.0
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn b(x0: f64, y0: f64, x1: f64, y1: f64) -> PixelBox {
        PixelBox::new(x0, y0, x1, y1).unwrap()
    }

    #[test]
    fn construction_rejects_non_finite_and_inverted_edges() {
        assert!(PixelBox::new(f64::NAN, 0.0, 1.0, 1.0).is_err());
        assert!(PixelBox::new(0.0, f64::INFINITY, 1.0, 1.0).is_err());
        assert!(PixelBox::new(0.0, 0.0, f64::NEG_INFINITY, 1.0).is_err());
        assert!(PixelBox::new(2.0, 0.0, 1.0, 1.0).is_err());
        assert!(PixelBox::new(0.0, 2.0, 1.0, 1.0).is_err());
        assert!(PixelBox::from_f32([0.0, 0.0, f32::NAN, 1.0]).is_err());
        let e = b(3.0, 0.0, 3.0, 5.0);
        assert!(e.is_empty());
        assert_eq!(e.area_px2(), 0.0);
        assert_eq!(b(1.0, 2.0, 4.0, 8.0).to_array(), [1.0, 2.0, 4.0, 8.0]);
    }

    #[test]
    fn size_and_inside() {
        let r = b(1.0, 2.0, 4.0, 8.0);
        assert_eq!(
            (r.width_px(), r.height_px(), r.area_px2()),
            (3.0, 6.0, 18.0)
        );
        assert!(r.is_inside_image(4, 8));
        assert!(!r.is_inside_image(3, 8));
        assert!(!b(3.0, 0.0, 3.0, 5.0).is_inside_image(10, 10));
        assert!(!b(-1.0, 0.0, 3.0, 5.0).is_inside_image(10, 10));
        assert_eq!(PixelBox::whole(7, 5).to_array(), [0.0, 0.0, 7.0, 5.0]);
    }

    #[test]
    fn clip_keeps_edges_ordered() {
        assert_eq!(
            b(-5.0, 2.0, 12.0, 20.0).clip(10, 8).to_array(),
            [0.0, 2.0, 10.0, 8.0]
        );
        let outside = b(20.0, 20.0, 30.0, 30.0).clip(10, 10);
        assert!(outside.is_empty());
        assert_eq!(outside.to_array(), [10.0, 10.0, 10.0, 10.0]);
    }

    #[test]
    fn iou_by_hand() {
        let a = b(0.0, 0.0, 10.0, 10.0);
        assert_eq!(a.iou(&a), 1.0);
        assert!((a.iou(&b(5.0, 0.0, 15.0, 10.0)) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(b(0.0, 0.0, 1.0, 1.0).iou(&b(2.0, 2.0, 3.0, 3.0)), 0.0);
        let empty = b(0.0, 0.0, 0.0, 0.0);
        assert_eq!(empty.iou(&empty), 0.0);
        // Areas that overflow give 0, not NaN.
        let huge = b(-1e200, -1e200, 1e200, 1e200);
        assert_eq!(huge.iou(&huge), 0.0);
        // Symmetric.
        let c = b(2.0, 3.0, 7.0, 12.0);
        assert_eq!(a.iou(&c), c.iou(&a));
    }
}
