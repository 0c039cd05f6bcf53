//! Pixel selection: which pixels of which views become rays.
//!
//! Host-side and deterministic under a seed (a ChaCha8 stream), so that a run is reproducible on
//! every backend. Pixels are integer pixel centres in the OpenCV convention (`x` = column,
//! `y` = row), sampled with replacement.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{RenderError, Result};

/// The size of one view's image, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ViewSize {
    /// Image width (columns).
    pub width: u32,
    /// Image height (rows).
    pub height: u32,
}

/// One selected pixel: the view it belongs to and its integer pixel centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PixelSample {
    /// Index of the view (camera) in the batch.
    pub view: usize,
    /// Column of the pixel centre.
    pub x: u32,
    /// Row of the pixel centre.
    pub y: u32,
}

/// A non-negative per-pixel sampling weight over a grid that covers one view's image.
///
/// The grid may be coarser than the image (a density map at 1/4 resolution): a cell is chosen by
/// weight and then a pixel uniformly inside the image region that the cell covers.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightMap {
    width: u32,
    height: u32,
    values: Vec<f32>,
}

impl WeightMap {
    /// Wraps row-major weights `[height, width]`; every value must be finite and `>= 0`.
    pub fn new(width: u32, height: u32, values: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(RenderError::Invalid {
                name: "weight map size",
                detail: format!("{width}x{height} has no cells"),
            });
        }
        let cells = width as usize * height as usize;
        if values.len() != cells {
            return Err(RenderError::Shape {
                what: "weight map values",
                expected: format!("[{height} * {width}]"),
                got: vec![values.len()],
            });
        }
        if let Some(bad) = values.iter().find(|v| !v.is_finite() || **v < 0.0) {
            return Err(RenderError::Invalid {
                name: "weight map value",
                detail: format!("{bad} is not a finite non-negative weight"),
            });
        }
        Ok(Self { width, height, values })
    }

    /// A weight map from the colour gradient magnitude of an RGB image, row-major
    /// `[height, width, 3]` (any value range): central differences of the luminance
    /// `0.299 R + 0.587 G + 0.114 B`, clamped at the border, magnitude `sqrt(gx^2 + gy^2)`.
    pub fn from_colour_gradient(width: u32, height: u32, rgb: &[f32]) -> Result<Self> {
        let (w, h) = (width as usize, height as usize);
        if rgb.len() != w * h * 3 {
            return Err(RenderError::Shape {
                what: "rgb image",
                expected: format!("[{height} * {width} * 3]"),
                got: vec![rgb.len()],
            });
        }
        let lum: Vec<f32> = rgb.chunks_exact(3).map(|p| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]).collect();
        let at = |x: usize, y: usize| lum[y * w + x];
        let mut values = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w.saturating_sub(1)));
                let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h.saturating_sub(1)));
                let gx = 0.5 * (at(xr, y) - at(xl, y));
                let gy = 0.5 * (at(x, yd) - at(x, yu));
                let g = (gx * gx + gy * gy).sqrt();
                values.push(if g.is_finite() { g } else { 0.0 });
            }
        }
        Self::new(width, height, values)
    }

    /// Grid width (cells).
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Grid height (cells).
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The row-major weights `[height, width]`.
    pub fn values(&self) -> &[f32] {
        &self.values
    }
}

/// How pixels are chosen.
#[derive(Debug, Clone, Copy)]
pub enum PixelSampling<'a> {
    /// Every pixel of a view equally likely.
    Uniform,
    /// Pixels drawn in proportion to a per-view weight map (crowd density, colour gradient),
    /// mixed with a uniform draw so that every pixel keeps a chance.
    Weighted {
        /// One map per view, in view order.
        maps: &'a [WeightMap],
        /// Probability in `[0, 1]` that a ray is drawn uniformly instead of by weight. A view
        /// whose map sums to zero is always drawn uniformly.
        uniform_fraction: f64,
    },
}

/// Draws `rays_per_view` pixels from every view (with replacement), views in order, so the
/// result has `views.len() * rays_per_view` entries. Identical seeds give identical pixels.
pub fn sample_pixels(
    views: &[ViewSize],
    rays_per_view: usize,
    sampling: &PixelSampling<'_>,
    seed: u64,
) -> Result<Vec<PixelSample>> {
    if let Some((i, v)) = views.iter().enumerate().find(|(_, v)| v.width == 0 || v.height == 0) {
        return Err(RenderError::Invalid {
            name: "view size",
            detail: format!("view {i} is {}x{}", v.width, v.height),
        });
    }
    let cdfs = match sampling {
        PixelSampling::Uniform => None,
        PixelSampling::Weighted { maps, uniform_fraction } => {
            if maps.len() != views.len() {
                return Err(RenderError::Invalid {
                    name: "weight maps",
                    detail: format!("{} maps for {} views", maps.len(), views.len()),
                });
            }
            if !(0.0..=1.0).contains(uniform_fraction) {
                return Err(RenderError::Invalid {
                    name: "uniform_fraction",
                    detail: format!("{uniform_fraction} is not in [0, 1]"),
                });
            }
            Some((maps.iter().map(cumulative).collect::<Vec<_>>(), *uniform_fraction))
        }
    };

    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(views.len() * rays_per_view);
    for (view, size) in views.iter().enumerate() {
        for _ in 0..rays_per_view {
            let weighted = cdfs.as_ref().and_then(|(cdfs, uniform_fraction)| {
                let cdf = &cdfs[view];
                let total = cdf.last().copied().unwrap_or(0.0);
                let use_map = total > 0.0 && rng.random::<f64>() >= *uniform_fraction;
                use_map.then_some((cdf, total))
            });
            let (x, y) = match (weighted, sampling) {
                (Some((cdf, total)), PixelSampling::Weighted { maps, .. }) => {
                    let map = &maps[view];
                    let target = rng.random::<f64>() * total;
                    let cell = cdf.partition_point(|c| *c <= target).min(cdf.len() - 1);
                    let (cx, cy) = (cell % map.width as usize, cell / map.width as usize);
                    let x = cell_to_pixel(cx, map.width, size.width, rng.random::<f64>());
                    let y = cell_to_pixel(cy, map.height, size.height, rng.random::<f64>());
                    (x, y)
                }
                _ => (rng.random_range(0..size.width), rng.random_range(0..size.height)),
            };
            out.push(PixelSample { view, x, y });
        }
    }
    Ok(out)
}

/// Inclusive prefix sums of a map's weights in f64.
fn cumulative(map: &WeightMap) -> Vec<f64> {
    let mut acc = 0.0f64;
    map.values
        .iter()
        .map(|v| {
            acc += f64::from(*v);
            acc
        })
        .collect()
}

/// A pixel uniformly inside the image span of grid cell `cell` (of `cells` along the axis).
fn cell_to_pixel(cell: usize, cells: u32, pixels: u32, u: f64) -> u32 {
    let pos = (cell as f64 + u) * f64::from(pixels) / f64::from(cells);
    (pos.floor().max(0.0) as u32).min(pixels - 1)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const VIEWS: [ViewSize; 2] = [ViewSize { width: 8, height: 6 }, ViewSize { width: 5, height: 4 }];

    #[test]
    fn uniform_pixels_are_in_range_and_ordered_by_view() {
        let px = sample_pixels(&VIEWS, 50, &PixelSampling::Uniform, 3).unwrap();
        assert_eq!(px.len(), 100);
        for (i, p) in px.iter().enumerate() {
            assert_eq!(p.view, i / 50);
            assert!(p.x < VIEWS[p.view].width && p.y < VIEWS[p.view].height);
        }
    }

    #[test]
    fn same_seed_same_pixels_other_seed_other_pixels() {
        let a = sample_pixels(&VIEWS, 40, &PixelSampling::Uniform, 7).unwrap();
        let b = sample_pixels(&VIEWS, 40, &PixelSampling::Uniform, 7).unwrap();
        let c = sample_pixels(&VIEWS, 40, &PixelSampling::Uniform, 8).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn weighted_sampling_follows_the_map() {
        // View 0: all weight on pixel (6, 2). View 1: zero map, falls back to uniform.
        let mut v0 = vec![0.0f32; 48];
        v0[2 * 8 + 6] = 1.0;
        let maps = [WeightMap::new(8, 6, v0).unwrap(), WeightMap::new(5, 4, vec![0.0; 20]).unwrap()];
        let sampling = PixelSampling::Weighted { maps: &maps, uniform_fraction: 0.0 };
        let px = sample_pixels(&VIEWS, 30, &sampling, 1).unwrap();
        assert!(px[..30].iter().all(|p| (p.x, p.y) == (6, 2)));
        assert!(px[30..].iter().all(|p| p.x < 5 && p.y < 4));
        let distinct: std::collections::HashSet<_> = px[30..].iter().map(|p| (p.x, p.y)).collect();
        assert!(distinct.len() > 5);
    }

    #[test]
    fn coarse_map_cells_cover_their_image_region() {
        // A 2x2 map over an 8x6 image: all weight in the bottom-right cell.
        let map = WeightMap::new(2, 2, vec![0.0, 0.0, 0.0, 1.0]).unwrap();
        let maps = [map.clone(), map];
        let sampling = PixelSampling::Weighted { maps: &maps, uniform_fraction: 0.0 };
        let views = [VIEWS[0], VIEWS[0]];
        let px = sample_pixels(&views, 200, &sampling, 5).unwrap();
        assert!(px.iter().all(|p| (4..8).contains(&p.x) && (3..6).contains(&p.y)));
        let distinct: std::collections::HashSet<_> = px.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(distinct.len(), 12);
    }

    #[test]
    fn uniform_fraction_one_ignores_the_map() {
        let mut v0 = vec![0.0f32; 48];
        v0[0] = 1.0;
        let maps = [WeightMap::new(8, 6, v0).unwrap(), WeightMap::new(5, 4, vec![1.0; 20]).unwrap()];
        let sampling = PixelSampling::Weighted { maps: &maps, uniform_fraction: 1.0 };
        let px = sample_pixels(&VIEWS, 100, &sampling, 2).unwrap();
        assert!(px[..100].iter().any(|p| (p.x, p.y) != (0, 0)));
    }

    #[test]
    fn colour_gradient_peaks_at_an_edge() {
        // A vertical step edge between columns 3 and 4 of a 8x3 image.
        let mut rgb = Vec::new();
        for _y in 0..3 {
            for x in 0..8 {
                let v = if x < 4 { 0.0 } else { 1.0 };
                rgb.extend_from_slice(&[v, v, v]);
            }
        }
        let map = WeightMap::from_colour_gradient(8, 3, &rgb).unwrap();
        let row: Vec<f32> = map.values()[8..16].to_vec();
        assert!(row[3] > 0.4 && row[4] > 0.4);
        assert_eq!(row[0], 0.0);
        assert_eq!(row[7], 0.0);
    }

    #[test]
    fn invalid_inputs_are_rejected() {
        assert!(WeightMap::new(2, 2, vec![1.0; 3]).is_err());
        assert!(WeightMap::new(2, 1, vec![1.0, -1.0]).is_err());
        assert!(WeightMap::new(2, 1, vec![1.0, f32::NAN]).is_err());
        let bad = [ViewSize { width: 0, height: 3 }];
        assert!(sample_pixels(&bad, 1, &PixelSampling::Uniform, 0).is_err());
        let maps = [WeightMap::new(2, 2, vec![1.0; 4]).unwrap()];
        let sampling = PixelSampling::Weighted { maps: &maps, uniform_fraction: 0.5 };
        assert!(sample_pixels(&VIEWS, 1, &sampling, 0).is_err());
    }
}
