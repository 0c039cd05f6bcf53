//! Host arrays: row-major images and maps that the training crate turns into tensors.
//!
//! These are plain `Vec`s with their shape; nothing here depends on a tensor library. The
//! training crate converts them at the batch boundary (`TensorData::new(map.data, map.shape())`).

use serde::{Deserialize, Serialize};

/// A single-channel `f32` map, row-major `[H, W]` (density maps, depth, depth priors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Map2 {
    /// Number of rows.
    pub height: usize,
    /// Number of columns.
    pub width: usize,
    /// `height * width` values, row-major: `data[y * width + x]`.
    pub data: Vec<f32>,
}

impl Map2 {
    /// A map of zeros, `[height, width]`.
    pub fn zeros(height: usize, width: usize) -> Self {
        Self { height, width, data: vec![0.0; height * width] }
    }

    /// Wraps existing data; `None` when `data.len() != height * width`.
    pub fn from_vec(height: usize, width: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == height * width).then_some(Self { height, width, data })
    }

    /// The shape `[H, W]`.
    pub fn shape(&self) -> [usize; 2] {
        [self.height, self.width]
    }

    /// The value at row `y`, column `x` (panics when out of range, like slice indexing).
    pub fn get(&self, y: usize, x: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// A mutable reference to the value at row `y`, column `x`.
    pub fn get_mut(&mut self, y: usize, x: usize) -> &mut f32 {
        &mut self.data[y * self.width + x]
    }

    /// Sum of all values, accumulated in `f64`.
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }

    /// The map resampled bilinearly to `[height, width]` (pixel-centre convention, edges
    /// clamped); a copy when the size already matches, zeros when the map is empty.
    pub fn resampled(&self, height: usize, width: usize) -> Map2 {
        if self.data.is_empty() || self.data.len() != self.height * self.width {
            return Map2::zeros(height, width);
        }
        crate::loaders::resample(self, height, width)
    }
}

/// A single-channel `f32` volume, row-major `[Z, Y, X]` (the 3D density over the scene box).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Volume3 {
    /// Cells along z (slowest axis).
    pub nz: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cells along x (fastest axis).
    pub nx: usize,
    /// `nz * ny * nx` values: `data[(z * ny + y) * nx + x]`.
    pub data: Vec<f32>,
}

impl Volume3 {
    /// A volume of zeros, `[nz, ny, nx]`.
    pub fn zeros(nz: usize, ny: usize, nx: usize) -> Self {
        Self { nz, ny, nx, data: vec![0.0; nz * ny * nx] }
    }

    /// Wraps existing data; `None` when the length does not match.
    pub fn from_vec(nz: usize, ny: usize, nx: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == nz * ny * nx).then_some(Self { nz, ny, nx, data })
    }

    /// The shape `[Z, Y, X]`.
    pub fn shape(&self) -> [usize; 3] {
        [self.nz, self.ny, self.nx]
    }

    /// The value at cell `(z, y, x)`.
    pub fn get(&self, z: usize, y: usize, x: usize) -> f32 {
        self.data[(z * self.ny + y) * self.nx + x]
    }

    /// Sum of all values, accumulated in `f64`.
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }
}

/// An 8-bit RGB image, row-major `[H, W, 3]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// `height * width * 3` bytes: `data[(y * width + x) * 3 + c]`.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A black image.
    pub fn black(width: u32, height: u32) -> Self {
        Self { width, height, data: vec![0; width as usize * height as usize * 3] }
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// The image as `f32` in `[0, 1]`, channel-first `[3, H, W]` (the layout of an image tensor).
    pub fn to_chw_f32(&self) -> Vec<f32> {
        let n = self.width as usize * self.height as usize;
        let mut out = vec![0.0f32; 3 * n];
        for i in 0..n {
            for c in 0..3 {
                out[c * n + i] = self.data[i * 3 + c] as f32 / 255.0;
            }
        }
        out
    }
}

/// Value of [`InstanceMask`] where a ray hits nothing (sky).
pub const MASK_SKY: u16 = 0;
/// Value of [`InstanceMask`] on the ground plane.
pub const MASK_GROUND: u16 = 1;
/// Static occluder `k` has mask value `MASK_OCCLUDER_BASE + k`.
pub const MASK_OCCLUDER_BASE: u16 = 2;
/// Person with track id `p` has mask value `MASK_PERSON_BASE + p` (body and head alike).
pub const MASK_PERSON_BASE: u16 = 1000;

/// A per-pixel instance id, row-major `[H, W]`: [`MASK_SKY`], [`MASK_GROUND`],
/// `MASK_OCCLUDER_BASE + k` for occluder `k`, `MASK_PERSON_BASE + p` for person `p`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceMask {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// `height * width` ids, row-major.
    pub data: Vec<u16>,
}

impl InstanceMask {
    /// The id at column `x`, row `y`.
    pub fn get(&self, x: u32, y: u32) -> u16 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// The person track id at a pixel, if a person is visible there.
    pub fn person_at(&self, x: u32, y: u32) -> Option<u32> {
        let v = self.get(x, y);
        (v >= MASK_PERSON_BASE).then(|| (v - MASK_PERSON_BASE) as u32)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn map_indexing_is_row_major() {
        let mut m = Map2::zeros(2, 3);
        *m.get_mut(1, 2) = 5.0;
        assert_eq!(m.data[5], 5.0);
        assert_eq!(m.get(1, 2), 5.0);
        assert!(Map2::from_vec(2, 2, vec![0.0; 3]).is_none());
    }

    #[test]
    fn chw_conversion_splits_channels() {
        let mut img = RgbImage::black(2, 1);
        img.data = vec![255, 0, 0, 0, 255, 51];
        let chw = img.to_chw_f32();
        assert_eq!(chw, vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.2]);
    }
}
