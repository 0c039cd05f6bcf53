//! Ground-truth density maps: normalised Gaussian kernels at head positions.
//!
//! Every kernel is separable and truncated at `3 sigma` (at least the nearest cell), and each
//! 1D factor is renormalised over the cells that lie inside the map, so that **every head
//! contributes exactly 1** to the map it falls in, even next to the border. Hence:
//!
//! - an image density map sums to the number of heads whose pixel lies inside that view
//!   (the *view count*);
//! - the ground-plane map and the 3D volume sum to the number of heads inside the scene box
//!   (the *scene count*).
//!
//! Coordinates here are continuous *cell* coordinates: cell `i` has its centre at `i`, so a cell
//! covers `[i - 0.5, i + 0.5)`.

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, GroundGrid, VoxelGrid};

use crate::array::{Map2, Volume3};
use crate::error::DataError;

/// How ground-truth density maps are built (saved in the dataset manifest).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DensitySpec {
    /// Downsampling stride of image density maps: a `W x H` view has a map of
    /// `ceil(H / stride) x ceil(W / stride)` cells.
    pub image_stride: u32,
    /// Gaussian sigma of image density kernels, in map cells.
    pub image_sigma_cells: f64,
    /// Side of a ground-plane cell, metres.
    pub ground_cell_m: f64,
    /// Gaussian sigma of ground-plane kernels, in cells.
    pub ground_sigma_cells: f64,
    /// Cells of the 3D density volume along `[x, y, z]` over the scene box.
    pub volume_cells: [usize; 3],
    /// Gaussian sigma of volume kernels, in cells (per axis, so anisotropic in metres when
    /// voxels are).
    pub volume_sigma_cells: f64,
}

impl DensitySpec {
    /// Checks that every value is usable.
    pub fn validate(&self) -> Result<(), DataError> {
        if self.image_stride == 0 {
            return Err(DataError::config("density.image_stride", "must be at least 1"));
        }
        for (name, v) in [
            ("density.image_sigma_cells", self.image_sigma_cells),
            ("density.ground_sigma_cells", self.ground_sigma_cells),
            ("density.volume_sigma_cells", self.volume_sigma_cells),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(DataError::config(name, format!("must be finite and >= 0, got {v}")));
            }
        }
        if !(self.ground_cell_m.is_finite() && self.ground_cell_m > 0.0) {
            return Err(DataError::config(
                "density.ground_cell_m",
                format!("must be > 0, got {}", self.ground_cell_m),
            ));
        }
        if self.volume_cells.contains(&0) {
            return Err(DataError::config("density.volume_cells", "every axis needs at least one cell"));
        }
        Ok(())
    }

    /// Shape `[H', W']` of the image density map of a `width x height` view.
    pub fn image_map_shape(&self, width: u32, height: u32) -> [usize; 2] {
        let s = self.image_stride.max(1) as usize;
        [(height as usize).div_ceil(s), (width as usize).div_ceil(s)]
    }

    /// Shape `[ny, nx]` of the ground-plane map over `scene_box` (cells of `ground_cell_m`,
    /// rounded up so the grid covers the box; the grid starts at `scene_box.min`).
    pub fn ground_map_shape(&self, scene_box: &Aabb) -> [usize; 2] {
        let e = scene_box.max - scene_box.min;
        let n = |len: f64| ((len / self.ground_cell_m) - 1e-9).ceil().max(1.0) as usize;
        [n(e.y), n(e.x)]
    }

    /// Shape `[Z, Y, X]` of the density volume.
    pub fn volume_shape(&self) -> [usize; 3] {
        [self.volume_cells[2], self.volume_cells[1], self.volume_cells[0]]
    }
}

/// A 1D Gaussian over cells `0..n` centred at `c` (cell coordinates), truncated at `3 sigma`
/// and normalised to sum 1 over the cells inside the map. Returns `(first cell, weights)`, or
/// `None` when `c` lies outside `[-0.5, n - 0.5)`.
fn kernel_1d(c: f64, sigma: f64, n: usize) -> Option<(usize, Vec<f64>)> {
    if !(c >= -0.5 && c < n as f64 - 0.5) || n == 0 {
        return None;
    }
    let nearest = (c.round().max(0.0) as usize).min(n - 1);
    if sigma <= 0.0 {
        return Some((nearest, vec![1.0]));
    }
    let reach = (3.0 * sigma).ceil() as isize;
    let lo = (nearest as isize - reach).max(0) as usize;
    let hi = ((nearest as isize + reach) as usize).min(n - 1);
    let mut w: Vec<f64> = (lo..=hi)
        .map(|i| {
            let d = i as f64 - c;
            (-0.5 * d * d / (sigma * sigma)).exp()
        })
        .collect();
    let sum: f64 = w.iter().sum();
    if sum > 0.0 && sum.is_finite() {
        w.iter_mut().for_each(|v| *v /= sum);
        Some((lo, w))
    } else {
        Some((nearest, vec![1.0]))
    }
}

/// Splats unit-mass Gaussians at `points` (cell coordinates `(x, y)`) into a `[h, w]` map.
///
/// Points outside the map are skipped; each point inside adds exactly 1 to the map's sum.
pub fn splat_2d(points: &[Point2<f64>], h: usize, w: usize, sigma: f64) -> Map2 {
    let mut acc = vec![0.0f64; h * w];
    for p in points {
        let (Some((x0, kx)), Some((y0, ky))) = (kernel_1d(p.x, sigma, w), kernel_1d(p.y, sigma, h)) else {
            continue;
        };
        for (dy, wy) in ky.iter().enumerate() {
            let row = (y0 + dy) * w;
            for (dx, wx) in kx.iter().enumerate() {
                acc[row + x0 + dx] += wy * wx;
            }
        }
    }
    Map2 { height: h, width: w, data: acc.into_iter().map(|v| v as f32).collect() }
}

/// Splats unit-mass Gaussians at `points` (cell coordinates `(x, y, z)`) into a `[nz, ny, nx]`
/// volume; points outside are skipped, each point inside adds exactly 1.
pub fn splat_3d(points: &[Point3<f64>], shape: [usize; 3], sigma: f64) -> Volume3 {
    let [nz, ny, nx] = shape;
    let mut acc = vec![0.0f64; nz * ny * nx];
    for p in points {
        let (Some((x0, kx)), Some((y0, ky)), Some((z0, kz))) =
            (kernel_1d(p.x, sigma, nx), kernel_1d(p.y, sigma, ny), kernel_1d(p.z, sigma, nz))
        else {
            continue;
        };
        for (dz, wz) in kz.iter().enumerate() {
            for (dy, wy) in ky.iter().enumerate() {
                let row = ((z0 + dz) * ny + y0 + dy) * nx;
                for (dx, wx) in kx.iter().enumerate() {
                    acc[row + x0 + dx] += wz * wy * wx;
                }
            }
        }
    }
    Volume3 { nz, ny, nx, data: acc.into_iter().map(|v| v as f32).collect() }
}

/// The image density map of a view: heads at `pixels` (OpenCV pixel coordinates of a
/// `width x height` image; pass only heads inside the image) splatted at the spec's stride.
///
/// Map cell `j` is centred on pixel `stride * j`, the centre of the encoder's feature cell `j`
/// (its stride-2, pad-1 convolutions; `sslcounter_model::encoder::pixel_to_feature`): pixel `u`
/// is at cell coordinate `u / stride`. Heads in the last `stride / 2` pixels of a row or column,
/// past the last cell's centre by more than half a cell, are clamped into the last cell, so the
/// map has shape [`DensitySpec::image_map_shape`] and sums to `pixels.len()` (the view count) up
/// to `f32` rounding.
pub fn image_density(pixels: &[Point2<f64>], width: u32, height: u32, spec: &DensitySpec) -> Map2 {
    let [h, w] = spec.image_map_shape(width, height);
    let s = spec.image_stride.max(1) as f64;
    let inside = |c: f64, n: usize| c.clamp(-0.5, n as f64 - 0.5 - 1e-9);
    let cells: Vec<Point2<f64>> =
        pixels.iter().map(|p| Point2::new(inside(p.x / s, w), inside(p.y / s, h))).collect();
    splat_2d(&cells, h, w, spec.image_sigma_cells)
}

/// The ground-plane density map `[ny, nx]` over `scene_box`: heads' `(x, y)` splatted on cells of
/// `ground_cell_m` starting at the box's minimum corner. Only heads inside the box count, so the
/// map sums to the scene count.
pub fn ground_density(heads: &[Point3<f64>], scene_box: &Aabb, spec: &DensitySpec) -> Map2 {
    let [ny, nx] = spec.ground_map_shape(scene_box);
    let cells: Vec<Point2<f64>> = match GroundGrid::new(*scene_box, spec.ground_cell_m) {
        Ok(grid) => heads
            .iter()
            .filter(|p| scene_box.contains(p))
            .map(|p| {
                let (x, y) = grid.to_cell_coords(p.x, p.y);
                Point2::new(x, y)
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    splat_2d(&cells, ny, nx, spec.ground_sigma_cells)
}

/// The 3D density volume `[Z, Y, X]` over `scene_box` (`volume_cells` voxels spanning the box
/// exactly, voxel centres at `min + (i + 0.5) * size`). Only heads inside the box count, so the
/// volume sums to the scene count.
pub fn volume_density(heads: &[Point3<f64>], scene_box: &Aabb, spec: &DensitySpec) -> Volume3 {
    let cells: Vec<Point3<f64>> = match VoxelGrid::new(*scene_box, spec.volume_cells) {
        Ok(grid) => heads
            .iter()
            .filter(|p| scene_box.contains(p))
            .map(|p| Point3::from(grid.world_to_index(p)))
            .collect(),
        Err(_) => Vec::new(),
    };
    splat_3d(&cells, spec.volume_shape(), spec.volume_sigma_cells)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {

    #[test]
    fn image_cell_j_is_centred_on_pixel_stride_times_j() {
        let spec = DensitySpec { image_sigma_cells: 0.0, ..spec() };
        let s = spec.image_stride as f64;
        // A head on pixel (8, 4) at stride 4 is all in cell (2, 1); one on the last pixel of a
        // 64 x 48 image (past the last cell's centre 60 by more than half a cell) stays in the map.
        let m = image_density(&[Point2::new(2.0 * s, s), Point2::new(63.0, 47.0)], 64, 48, &spec);
        assert_eq!(m.get(1, 2), 1.0);
        assert_eq!(m.get(11, 15), 1.0);
        assert!((m.sum() - 2.0).abs() < 1e-6);
        // Half a cell either side of a centre is the cell's edge.
        let m = image_density(&[Point2::new(2.0 * s + 1.9, s - 1.9)], 64, 48, &spec);
        assert_eq!(m.get(1, 2), 1.0);
    }

    use super::*;
    use proptest::prelude::*;

    fn spec() -> DensitySpec {
        DensitySpec {
            image_stride: 4,
            image_sigma_cells: 1.5,
            ground_cell_m: 0.5,
            ground_sigma_cells: 2.0,
            volume_cells: [8, 6, 4],
            volume_sigma_cells: 1.0,
        }
    }

    #[test]
    fn head_at_the_border_still_sums_to_one() {
        let m = image_density(&[Point2::new(-0.4, 47.4)], 64, 48, &spec());
        assert_eq!(m.shape(), [12, 16]);
        assert!((m.sum() - 1.0).abs() < 1e-5, "{}", m.sum());
    }

    #[test]
    fn zero_sigma_is_a_point_count() {
        let mut s = spec();
        s.image_sigma_cells = 0.0;
        // Cell 1 is centred on pixel 4 and covers pixels [2, 6) at stride 4.
        let m = image_density(&[Point2::new(3.0, 3.0), Point2::new(5.0, 5.0)], 64, 48, &s);
        assert_eq!(m.get(1, 1), 2.0);
    }

    #[test]
    fn heads_outside_the_box_do_not_count() {
        let b = Aabb::new(Point3::new(0.0, 0.0, 0.0), Point3::new(4.0, 3.0, 2.0)).unwrap();
        let heads = [Point3::new(1.0, 1.0, 1.7), Point3::new(5.0, 1.0, 1.7), Point3::new(3.9, 2.9, 1.6)];
        let g = ground_density(&heads, &b, &spec());
        assert_eq!(g.shape(), [6, 8]);
        assert!((g.sum() - 2.0).abs() < 1e-5);
        let v = volume_density(&heads, &b, &spec());
        assert_eq!(v.shape(), [4, 6, 8]);
        assert!((v.sum() - 2.0).abs() < 1e-5);
    }

    #[test]
    fn kernel_peaks_at_the_head_cell() {
        let m = image_density(&[Point2::new(30.0, 22.0)], 64, 48, &spec());
        let (argmax, _) =
            m.data.iter().enumerate().fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
        // Pixel (30, 22) at stride 4 lies in cell (7, 5) (cell coordinates 7.125, 5.125).
        assert_eq!(argmax, 5 * 16 + 7);
    }

    proptest! {
        #[test]
        fn image_maps_sum_to_the_number_of_heads(
            pts in proptest::collection::vec((-0.5f64..63.49, -0.5f64..47.49), 0..40),
            sigma in 0.0f64..4.0,
        ) {
            let mut s = spec();
            s.image_sigma_cells = sigma;
            let pixels: Vec<_> = pts.iter().map(|&(x, y)| Point2::new(x, y)).collect();
            let m = image_density(&pixels, 64, 48, &s);
            prop_assert!((m.sum() - pixels.len() as f64).abs() < 1e-3);
            prop_assert!(m.data.iter().all(|v| *v >= 0.0));
        }
    }
}
