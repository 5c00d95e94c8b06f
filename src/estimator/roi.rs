//! Regions of interest: the rotated rectangle of the image a 2D model looks at,
//! where it comes from (detector keypoints, the previous frame's landmarks, a
//! given box), and the map between its crop and the image (`docs/blazepose.md` §2,
//! §3.1, §3.4).

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Matrix2, Vector2};
use serde::Serialize;

use super::image::Affine;

/// BlazePose enlarges the body circle's box by this factor (RectTransformationCalculator).
pub const BODY_ROI_SCALE: f64 = 1.25;
/// A given person box is enlarged by this factor before cropping.
pub const BOX_ROI_SCALE: f64 = 1.25;

/// A rectangle of the image: centre, size and rotation (radians; positive turns
/// the crop's axes clockwise on screen, y pointing down). Pixels follow the
/// convention of the crop sampler (`image::Affine`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Roi {
    pub centre: [f64; 2],
    pub width: f64,
    pub height: f64,
    pub rotation: f64,
}

/// `a − 2π·floor((a + π) / 2π)`: the angle in [−π, π).
pub fn normalize_radians(angle: f64) -> f64 {
    angle - 2.0 * PI * ((angle + PI) / (2.0 * PI)).floor()
}

impl Roi {
    /// BlazePose's body ROI from an alignment pair: `start` the hip centre, `end`
    /// the point on the body circle towards the head (image pixels). Square, side
    /// `2·|end − start|·1.25`, turned so that start → end points up in the crop.
    pub fn from_alignment(start: Vector2<f64>, end: Vector2<f64>) -> Self {
        let d = end - start;
        let side = 2.0 * d.norm() * BODY_ROI_SCALE;
        let rotation = normalize_radians(FRAC_PI_2 - (-d.y).atan2(d.x));
        Self {
            centre: [start.x, start.y],
            width: side,
            height: side,
            rotation,
        }
    }

    /// A person box `[x, y, w, h]` in image pixels → an upright ROI with the
    /// aspect ratio `width / height` of the model input that covers the box
    /// enlarged by [`BOX_ROI_SCALE`].
    pub fn from_box(bbox: [f64; 4], aspect: f64) -> Self {
        let [x, y, w, h] = bbox;
        let (mut width, mut height) = (w, h);
        if width > aspect * height {
            height = width / aspect;
        } else {
            width = height * aspect;
        }
        Self {
            centre: [x + w / 2.0, y + h / 2.0],
            width: width * BOX_ROI_SCALE,
            height: height * BOX_ROI_SCALE,
            rotation: 0.0,
        }
    }

    /// Whether the ROI can be cropped: finite, positive size.
    pub fn is_usable(&self) -> bool {
        self.centre.iter().all(|c| c.is_finite())
            && self.rotation.is_finite()
            && self.width.is_finite()
            && self.height.is_finite()
            && self.width > 0.0
            && self.height > 0.0
    }

    fn rotation_matrix(&self) -> Matrix2<f64> {
        let (s, c) = self.rotation.sin_cos();
        Matrix2::new(c, -s, s, c)
    }

    /// `image_from_crop` for a crop of `crop_width × crop_height` pixels: the
    /// crop's corners land on the ROI's corners (no half-pixel shift, as MediaPipe).
    pub fn image_from_crop(&self, crop_width: usize, crop_height: usize) -> Affine {
        let scale = Matrix2::new(
            self.width / crop_width as f64,
            0.0,
            0.0,
            self.height / crop_height as f64,
        );
        let linear = self.rotation_matrix() * scale;
        let centre = Vector2::from(self.centre);
        let half = Vector2::new(crop_width as f64 / 2.0, crop_height as f64 / 2.0);
        Affine {
            linear,
            offset: centre - linear * half,
        }
    }

    /// A point in crop coordinates normalized to [0, 1] → image pixels.
    pub fn image_from_normalized(&self, normalized: Vector2<f64>) -> Vector2<f64> {
        let local = Vector2::new(
            (normalized.x - 0.5) * self.width,
            (normalized.y - 0.5) * self.height,
        );
        Vector2::from(self.centre) + self.rotation_matrix() * local
    }

    /// A covariance in crop pixels of a `crop_width × crop_height` crop → image pixels².
    pub fn image_covariance(
        &self,
        covariance_in_crop: &Matrix2<f64>,
        crop_width: usize,
        crop_height: usize,
    ) -> Matrix2<f64> {
        let linear = self.image_from_crop(crop_width, crop_height).linear;
        linear * covariance_in_crop * linear.transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upright_body_gives_no_rotation() {
        // The head straight above the hips (y down): no rotation.
        let roi = Roi::from_alignment(Vector2::new(100.0, 200.0), Vector2::new(100.0, 120.0));
        assert!(roi.rotation.abs() < 1e-12);
        assert!((roi.width - 200.0).abs() < 1e-12);
        assert_eq!(roi.centre, [100.0, 200.0]);
        // Lying with the head to the right: the crop turns by +90°.
        let lying = Roi::from_alignment(Vector2::new(0.0, 0.0), Vector2::new(50.0, 0.0));
        assert!((lying.rotation - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn the_crop_map_and_the_normalized_map_agree() {
        let roi = Roi {
            centre: [400.0, 700.0],
            width: 1200.0,
            height: 1200.0,
            rotation: 0.92,
        };
        let affine = roi.image_from_crop(256, 256);
        for (u, v) in [(0.0, 0.0), (128.0, 128.0), (255.0, 17.0)] {
            let by_affine = affine.apply(&Vector2::new(u, v));
            let by_normalized = roi.image_from_normalized(Vector2::new(u / 256.0, v / 256.0));
            assert!((by_affine - by_normalized).norm() < 1e-9);
        }
        // The crop centre is the ROI centre.
        assert!(
            (affine.apply(&Vector2::new(128.0, 128.0)) - Vector2::new(400.0, 700.0)).norm() < 1e-9
        );
    }

    #[test]
    fn covariances_scale_and_turn_with_the_roi() {
        let roi = Roi {
            centre: [0.0, 0.0],
            width: 512.0,
            height: 512.0,
            rotation: FRAC_PI_2,
        };
        let along_u = Matrix2::new(4.0, 0.0, 0.0, 1.0);
        let cov = roi.image_covariance(&along_u, 256, 256);
        // Scale 2 (×4 in variance); u turns onto image y.
        assert!(
            (cov - Matrix2::new(4.0, 0.0, 0.0, 16.0)).norm() < 1e-9,
            "{cov}"
        );
    }

    #[test]
    fn boxes_grow_to_the_model_aspect() {
        let roi = Roi::from_box([10.0, 20.0, 100.0, 100.0], 0.75);
        assert_eq!(roi.centre, [60.0, 70.0]);
        assert!((roi.width - 125.0).abs() < 1e-9);
        assert!((roi.height - 100.0 / 0.75 * 1.25).abs() < 1e-9);
        assert!(roi.is_usable());
        assert!(!Roi { width: 0.0, ..roi }.is_usable());
    }

    #[test]
    fn radians_wrap_into_minus_pi_to_pi() {
        assert!((normalize_radians(3.0 * PI / 2.0) + FRAC_PI_2).abs() < 1e-12);
        assert!((normalize_radians(PI) + PI).abs() < 1e-12);
        assert!((normalize_radians(0.3) - 0.3).abs() < 1e-12);
    }
}
