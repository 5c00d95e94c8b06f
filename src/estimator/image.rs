//! Image crops for the 2D models: an affine map from crop pixels to image pixels,
//! bilinear sampling that reproduces OpenCV's `warpAffine` (`INTER_LINEAR`,
//! source coordinates quantized to 1/32 px, integer weights, uint8 result), so
//! the crops equal those MediaPipe makes (`docs/blazepose.md` §1.1, §3.1), and
//! the conversion of a crop to a model's input tensor.

use std::sync::Arc;

use image::RgbImage;
use nalgebra::{Matrix2, Vector2};
use ndarray::{ArrayD, IxDyn, ShapeError};
use rayon::prelude::*;

use crate::models::Preprocessing;

/// Fractional bits of a sampling coordinate (OpenCV `INTER_BITS`).
const SUBPIXEL_BITS: u32 = 5;
/// Subpixel steps per pixel.
const SUBPIXEL_STEPS: i64 = 1 << SUBPIXEL_BITS;
/// Sum of the four integer bilinear weights.
const WEIGHT_TOTAL_BITS: u32 = 2 * SUBPIXEL_BITS;
/// Channels of an RGB image.
pub const CHANNELS: usize = 3;
/// Largest value of an 8-bit channel.
const CHANNEL_MAX: f32 = 255.0;

/// What a sample outside the image reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// Black (0, 0, 0).
    Zero,
    /// The nearest edge pixel.
    Replicate,
}

/// `image_from_crop`: image pixel = `linear · crop pixel + offset` (pixel centres
/// at integers in both).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine {
    pub linear: Matrix2<f64>,
    pub offset: Vector2<f64>,
}

impl Affine {
    pub fn apply(&self, point: &Vector2<f64>) -> Vector2<f64> {
        self.linear * point + self.offset
    }
}

/// Samples `image` at `image_from_crop · (u, v)` for every crop pixel; the
/// result is `height × width × 3` RGB, row-major.
pub fn warp(
    image: &RgbImage,
    image_from_crop: &Affine,
    width: usize,
    height: usize,
    border: Border,
) -> Vec<u8> {
    let mut out = vec![0u8; width * height * CHANNELS];
    let (m, t) = (&image_from_crop.linear, &image_from_crop.offset);
    for (v, row) in out.chunks_exact_mut(width * CHANNELS).enumerate() {
        for (u, pixel) in row.chunks_exact_mut(CHANNELS).enumerate() {
            let (uf, vf) = (u as f64, v as f64);
            let xs = m[(0, 0)] * uf + m[(0, 1)] * vf + t.x;
            let ys = m[(1, 0)] * uf + m[(1, 1)] * vf + t.y;
            pixel.copy_from_slice(&sample(image, xs, ys, border));
        }
    }
    out
}

/// A coordinate in 1/32 px, rounded as OpenCV rounds it; saturates far outside.
fn quantized(coordinate: f64) -> i64 {
    let scaled = (coordinate * SUBPIXEL_STEPS as f64).round();
    scaled.clamp(i32::MIN as f64, i32::MAX as f64) as i64
}

/// One bilinear sample with 1/32-px weights; the result is rounded to uint8.
fn sample(image: &RgbImage, x: f64, y: f64, border: Border) -> [u8; CHANNELS] {
    let (xq, yq) = (quantized(x), quantized(y));
    let (x0, y0) = (xq >> SUBPIXEL_BITS, yq >> SUBPIXEL_BITS);
    let (fx, fy) = (xq & (SUBPIXEL_STEPS - 1), yq & (SUBPIXEL_STEPS - 1));
    let weights = [
        (SUBPIXEL_STEPS - fx) * (SUBPIXEL_STEPS - fy),
        fx * (SUBPIXEL_STEPS - fy),
        (SUBPIXEL_STEPS - fx) * fy,
        fx * fy,
    ];
    let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
    let mut acc = [0i64; CHANNELS];
    for ((cx, cy), w) in corners.into_iter().zip(weights) {
        if w == 0 {
            continue;
        }
        if let Some(rgb) = pixel_at(image, cx, cy, border) {
            for (a, &c) in acc.iter_mut().zip(rgb.iter()) {
                *a += w * i64::from(c);
            }
        }
    }
    let half = 1i64 << (WEIGHT_TOTAL_BITS - 1);
    acc.map(|a| ((a + half) >> WEIGHT_TOTAL_BITS).clamp(0, 255) as u8)
}

/// The pixel at integer `(x, y)`, or what the border gives outside the image.
fn pixel_at(image: &RgbImage, x: i64, y: i64, border: Border) -> Option<[u8; CHANNELS]> {
    let (w, h) = (i64::from(image.width()), i64::from(image.height()));
    if w == 0 || h == 0 {
        return None;
    }
    let inside = (0..w).contains(&x) && (0..h).contains(&y);
    let (x, y) = match (inside, border) {
        (true, _) => (x, y),
        (false, Border::Zero) => return None,
        (false, Border::Replicate) => (x.clamp(0, w - 1), y.clamp(0, h - 1)),
    };
    Some(image.get_pixel(x as u32, y as u32).0)
}

/// Writes one crop (`height × width × 3` RGB) into `out`, one batch row of the
/// model input, normalized as `(pixel / 255 − mean) / std` in the model's layout.
pub fn write_input(crop: &[u8], preprocessing: &Preprocessing, out: &mut [f32]) {
    let [height, width] = preprocessing.input_size;
    let plane = height * width;
    let channel = |c: usize| {
        let mean = preprocessing.mean.get(c).copied().unwrap_or(0.0);
        let std = preprocessing.std.get(c).copied().unwrap_or(1.0);
        (mean, std)
    };
    let norms: [(f32, f32); CHANNELS] = std::array::from_fn(channel);
    let nchw = preprocessing.layout == "NCHW";
    for (i, rgb) in crop.chunks_exact(CHANNELS).enumerate().take(plane) {
        for (c, (&value, (mean, std))) in rgb.iter().zip(norms).enumerate() {
            let index = if nchw {
                c * plane + i
            } else {
                i * CHANNELS + c
            };
            out[index] = (f32::from(value) / CHANNEL_MAX - mean) / std;
        }
    }
}

/// The model input for a batch of crops `(image, image_from_crop)`, each the
/// size of the model input, sampled with `border` and normalized; shaped
/// `[N, H, W, 3]` or `[N, 3, H, W]` after the model's layout. Crops run in parallel.
pub fn input_batch(
    crops: &[(Arc<RgbImage>, Affine)],
    preprocessing: &Preprocessing,
    border: Border,
) -> Result<ArrayD<f32>, ShapeError> {
    let [height, width] = preprocessing.input_size;
    let row = height * width * CHANNELS;
    let mut data = vec![0.0f32; crops.len() * row];
    data.par_chunks_mut(row).enumerate().for_each(|(i, out)| {
        let (image, affine) = &crops[i];
        write_input(
            &warp(image, affine, width, height, border),
            preprocessing,
            out,
        );
    });
    let shape = if preprocessing.layout == "NCHW" {
        [crops.len(), CHANNELS, height, width]
    } else {
        [crops.len(), height, width, CHANNELS]
    };
    ArrayD::from_shape_vec(IxDyn(&shape), data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x * 10) as u8, (y * 10) as u8, 200])
        })
    }

    fn identity() -> Affine {
        Affine {
            linear: Matrix2::identity(),
            offset: Vector2::zeros(),
        }
    }

    #[test]
    fn the_identity_map_copies_the_image() {
        let image = gradient(6, 4);
        let crop = warp(&image, &identity(), 6, 4, Border::Zero);
        assert_eq!(crop, image.as_raw().clone());
    }

    #[test]
    fn half_pixel_samples_average_their_neighbours() {
        let image = gradient(6, 4);
        let shift = Affine {
            offset: Vector2::new(0.5, 0.0),
            ..identity()
        };
        let crop = warp(&image, &shift, 2, 1, Border::Replicate);
        // x = 0.5 → (0 + 10) / 2 = 5; x = 1.5 → 15.
        assert_eq!(&crop[..], &[5, 0, 200, 15, 0, 200]);
    }

    #[test]
    fn outside_samples_follow_the_border_mode() {
        let image = gradient(6, 4);
        let far = Affine {
            offset: Vector2::new(-10.0, 100.0),
            ..identity()
        };
        assert_eq!(warp(&image, &far, 1, 1, Border::Zero), vec![0, 0, 0]);
        // The nearest edge pixel is (0, 3).
        assert_eq!(
            warp(&image, &far, 1, 1, Border::Replicate),
            vec![0, 30, 200]
        );
    }

    #[test]
    fn inputs_are_normalized_in_the_model_layout() {
        let crop = [255u8, 0, 51, 0, 255, 102];
        let pre = |layout: &str| Preprocessing {
            input_size: [1, 2],
            layout: layout.into(),
            mean: vec![0.5; 3],
            std: vec![0.5; 3],
        };
        let mut nhwc = vec![0.0; 6];
        write_input(&crop, &pre("NHWC"), &mut nhwc);
        let close =
            |got: &[f32], want: &[f32]| got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6);
        assert!(
            close(&nhwc, &[1.0, -1.0, -0.6, -1.0, 1.0, -0.2]),
            "{nhwc:?}"
        );
        let mut nchw = vec![0.0; 6];
        write_input(&crop, &pre("NCHW"), &mut nchw);
        assert!(
            close(&nchw, &[1.0, -1.0, -1.0, 1.0, -0.6, -0.2]),
            "{nchw:?}"
        );
    }
}
