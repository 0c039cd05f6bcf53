//! Trilinear lookup of a feature volume at arbitrary points.
//!
//! Conventions (shared with the geometry crate):
//! - the volume is `V [B, C, Z, Y, X]` over an axis-aligned box;
//! - points are normalised, `(x, y, z)` in their last dimension, the box faces at `-1` and `+1`;
//! - `align_corners = false`: along an axis with `N` cells, voxel centre `i` sits at
//!   `u = (2 i + 1) / N - 1`, i.e. the continuous voxel index is `((u + 1) N - 1) / 2`;
//! - out of the box the lookup clamps to the border: the continuous index is clamped to
//!   `[0, N - 1]`, so a point outside returns the value of the nearest border position (as
//!   PyTorch's `grid_sample(padding_mode = "border")`). Points between the outermost voxel
//!   centres and the box faces get the outermost centre's value along that axis.
//!
//! Both implementations are differentiable in the volume and in the points (through the
//! interpolation fractions; the gradient in a point is zero along an axis where it is clamped).

use burn::tensor::{
    backend::Backend,
    ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode},
    Int, Tensor,
};
use serde::{Deserialize, Serialize};
use sslcounter_geometry::Aabb;

use crate::error::{check_shape, RenderError, Result};
use crate::ops::RenderOps;

/// Which implementation [`trilinear`] uses. All three compute the same lookup (to rounding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum TrilinearMethod {
    /// The backend's [`RenderOps::trilinear_lookup`] (the default): the fused CPU kernel on
    /// burn-ndarray (f32) and burn-flex, the GPU kernels on burn-wgpu, one autodiff node with a
    /// hand-written backward under `Autodiff`, and [`trilinear_gather`] on the other backends.
    #[default]
    Fused,
    /// [`trilinear_gather`]: row selects of the 8 corners (4 on a one-cell-high volume) from the
    /// flattened volume (it reads `8 C` values per point where the slice method reads `4 C Z`,
    /// and at the benchmark shape its forward plus backward is over 20 times faster on ndarray;
    /// see the decoder harness of `sslcounter-bench`).
    Gather,
    /// [`trilinear_slices`]: burn's `grid_sample_2d` over all height slices, then linear
    /// interpolation along height.
    GridSampleSlices,
}

/// Trilinear lookup with the chosen method.
///
/// - `volume`: `[B, C, Z, Y, X]`.
/// - `points`: `[B, N, 3]`, normalised `(x, y, z)`.
/// - returns `[B, N, C]`.
pub fn trilinear<B: RenderOps>(
    volume: Tensor<B, 5>,
    points: Tensor<B, 3>,
    method: TrilinearMethod,
) -> Result<Tensor<B, 3>> {
    match method {
        TrilinearMethod::Fused => B::trilinear_lookup(volume, points),
        TrilinearMethod::Gather => trilinear_gather(volume, points),
        TrilinearMethod::GridSampleSlices => trilinear_slices(volume, points),
    }
}

/// Maps world points to normalised box coordinates: `u = 2 (p - min) / (max - min) - 1` per
/// axis. `points` is `[..., 3]` with `(x, y, z)` last; the result has the same shape.
pub fn normalise_points<B: Backend, const D: usize>(
    points: Tensor<B, D>,
    min: [f64; 3],
    max: [f64; 3],
) -> Result<Tensor<B, D>> {
    let dims = points.dims();
    if D == 0 || dims[D - 1] != 3 {
        return Err(RenderError::Shape {
            what: "points",
            expected: "[..., 3]".to_string(),
            got: dims.to_vec(),
        });
    }
    let mut scale = [0.0f32; 3];
    let mut offset = [0.0f32; 3];
    for a in 0..3 {
        let extent = max[a] - min[a];
        if !(extent.is_finite() && extent > 0.0 && min[a].is_finite()) {
            return Err(RenderError::Invalid {
                name: "box",
                detail: format!("axis {a}: [{}, {}] is not a finite non-empty span", min[a], max[a]),
            });
        }
        scale[a] = (2.0 / extent) as f32;
        offset[a] = (-2.0 * min[a] / extent - 1.0) as f32;
    }
    let device = points.device();
    let mut shape = [1usize; D];
    shape[D - 1] = 3;
    let scale = Tensor::<B, 1>::from_floats(scale, &device).reshape(shape);
    let offset = Tensor::<B, 1>::from_floats(offset, &device).reshape(shape);
    Ok(points * scale + offset)
}

/// [`normalise_points`] over a scene box.
pub fn normalise_points_in_box<B: Backend, const D: usize>(
    points: Tensor<B, D>,
    aabb: &Aabb,
) -> Result<Tensor<B, D>> {
    normalise_points(points, [aabb.min.x, aabb.min.y, aabb.min.z], [aabb.max.x, aabb.max.y, aabb.max.z])
}

/// Continuous voxel index along one axis of `n` cells from normalised coordinates `u` `[B, N]`,
/// clamped to the border `[0, n - 1]`; returns the lower corner index, the upper corner index
/// (`min(lower + 1, n - 1)`) and the fraction towards the upper corner.
fn axis_corners<B: Backend>(
    u: Tensor<B, 2>,
    n: usize,
) -> (Tensor<B, 2, Int>, Tensor<B, 2, Int>, Tensor<B, 2>) {
    let last = (n - 1) as f64;
    let pos = (u + 1.0) * (n as f64 * 0.5) - 0.5;
    // NaN survives `clamp` and cannot be cast to an index; it reads the border cell instead.
    let pos = pos.clone().mask_fill(pos.is_nan(), 0.0).clamp(0.0, last); // [B, N]
    let lo = pos.clone().floor().int().clamp(0, (n - 1) as i64); // [B, N]
    let hi = (lo.clone() + 1).clamp_max((n - 1) as i64); // [B, N]
    let frac = pos - lo.clone().float(); // [B, N], in [0, 1)
    (lo, hi, frac)
}

pub(crate) fn check_lookup_shapes<B: Backend>(volume: &Tensor<B, 5>, points: &Tensor<B, 3>) -> Result<()> {
    let [b, _c, z, y, x] = volume.dims();
    if z == 0 || y == 0 || x == 0 {
        return Err(RenderError::Shape {
            what: "volume",
            expected: "[B, C, Z >= 1, Y >= 1, X >= 1]".to_string(),
            got: volume.dims().to_vec(),
        });
    }
    check_shape("points", &points.dims(), &[Some(b), None, Some(3)])
}

fn split_axes<B: Backend>(points: Tensor<B, 3>) -> [Tensor<B, 2>; 3] {
    let [b, n, _] = points.dims();
    let axis = |a: usize| points.clone().slice([0..b, 0..n, a..a + 1]).reshape([b, n]);
    [axis(0), axis(1), axis(2)]
}

/// One corner of an axis: the flat-index offset `[B, N]` and its weight `[B, N]` (`None` is 1).
type AxisTerm<B> = (Tensor<B, 2, Int>, Option<Tensor<B, 2>>);

/// The corner terms of one axis of `n` cells whose flat index advances by `stride` per cell:
/// `(offset [B, N], weight [B, N])` for the lower and the upper corner, or one term of weight 1
/// (`None`) when the axis has a single cell, where both corners are the same cell and the upper
/// one's weight is 0 (a feature map viewed as a one-cell-high volume needs 4 corners, not 8).
fn axis_terms<B: Backend>(u: Tensor<B, 2>, n: usize, stride: usize) -> Vec<AxisTerm<B>> {
    if n == 1 {
        return vec![(u.zeros_like().int(), None)];
    }
    let (lo, hi, frac) = axis_corners(u, n);
    vec![(lo * stride as i64, Some(frac.clone().neg() + 1.0)), (hi * stride as i64, Some(frac))]
}

/// The product of two optional weights (`None` is 1).
fn weight_product<B: Backend>(a: &Option<Tensor<B, 2>>, b: &Option<Tensor<B, 2>>) -> Option<Tensor<B, 2>> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.clone() * b.clone()),
        (Some(w), None) | (None, Some(w)) => Some(w.clone()),
        (None, None) => None,
    }
}

/// Trilinear lookup by row selects of the corners.
///
/// The volume is flattened to `[B Z Y X, C]` (channels last, so a corner is one contiguous
/// row); for each corner, the corner rows of all points are selected (`select` on dimension 0)
/// with computed flat indices, scaled by the product of the per-axis fractions and summed. Axes
/// of a single cell contribute one corner instead of two (a feature map viewed as a
/// one-cell-high volume needs 4 selects, not 8). The backward of a row select is a row add
/// (`select_assign`) into the volume gradient. Accumulating corner by corner keeps the
/// intermediates at `[B N, C]` instead of `[B, N, 8, C]` (about twice as fast on ndarray at the
/// benchmark shape).
///
/// Why `select` and not `gather_nd`: many points share a corner, so the backward adds many
/// rows into the same volume row. burn 0.21's GPU kernel for `scatter_nd` (the backward of
/// `gather_nd`) runs one thread per added element with a plain read-modify-write, so on wgpu
/// concurrent additions to one row are lost (the backend parity suite measured a volume
/// gradient 58 % off); its `select_assign` kernel gives each thread one channel and loops over
/// the rows, which is race-free on every backend. (`gather` along the flat voxel axis, whose
/// backward `scatter` is race-free too, was tried: on burn-ndarray it indexes element by element
/// through dynamically shaped arrays and was no faster at the lifting benchmark's shape.)
///
/// - `volume`: `[B, C, Z, Y, X]`.
/// - `points`: `[B, N, 3]`, normalised `(x, y, z)`, border-clamped outside `[-1, 1]`.
/// - returns `[B, N, C]`.
pub fn trilinear_gather<B: Backend>(volume: Tensor<B, 5>, points: Tensor<B, 3>) -> Result<Tensor<B, 3>> {
    check_lookup_shapes(&volume, &points)?;
    let [b, c, z, y, x] = volume.dims();
    let n = points.dims()[1];
    let device = points.device();
    let rows = volume.permute([0, 2, 3, 4, 1]).reshape([b * z * y * x, c]); // [B Z Y X, C]

    let [ux, uy, uz] = split_axes(points);
    let base =
        Tensor::<B, 1, Int>::arange(0..b as i64, &device).mul_scalar((z * y * x) as i64).reshape([b, 1]); // [B, 1]
    let zs = axis_terms(uz, z, y * x);
    let ys = axis_terms(uy, y, x);
    let xs = axis_terms(ux, x, 1);

    let mut acc: Option<Tensor<B, 2>> = None;
    for (zi, wz) in &zs {
        for (yi, wy) in &ys {
            let zy = base.clone() + zi.clone() + yi.clone(); // [B, N]
            let wzy = weight_product(wz, wy);
            for (xi, wx) in &xs {
                // A row select (backward: a row add into the volume gradient).
                let index = (zy.clone() + xi.clone()).reshape([b * n]); // [B N]
                let corner = rows.clone().select(0, index); // [B N, C]
                let term = match weight_product(&wzy, wx) {
                    Some(w) => corner * w.reshape([b * n, 1]),
                    None => corner,
                };
                acc = Some(match acc {
                    Some(sum) => sum + term,
                    None => term,
                });
            }
        }
    }
    let sum = acc.unwrap_or_else(|| Tensor::zeros([b * n, c], &device));
    Ok(sum.reshape([b, n, c]))
}

/// Trilinear lookup with burn's `grid_sample_2d` over height slices.
///
/// The volume is viewed as a 2D image with `C Z` channels (`[B, C Z, Y, X]`, no copy), sampled
/// bilinearly at every point's `(x, y)` with border padding and `align_corners = false`, which
/// gives the point's value on every height slice; the `Z` slice values are then combined with
/// linear "hat" weights `max(0, 1 - |k - z|)` of the clamped continuous height index `z`. Same
/// result as [`trilinear_gather`] (to rounding) but it reads every slice, and under autodiff
/// burn decomposes `grid_sample_2d` into several gathers.
///
/// - `volume`: `[B, C, Z, Y, X]`.
/// - `points`: `[B, N, 3]`, normalised `(x, y, z)`.
/// - returns `[B, N, C]`.
pub fn trilinear_slices<B: Backend>(volume: Tensor<B, 5>, points: Tensor<B, 3>) -> Result<Tensor<B, 3>> {
    check_lookup_shapes(&volume, &points)?;
    let [b, c, z, y, x] = volume.dims();
    let n = points.dims()[1];
    let device = points.device();
    let image = volume.reshape([b, c * z, y, x]); // [B, C Z, Y, X]
    let grid = points.clone().slice([0..b, 0..n, 0..2]).reshape([b, 1, n, 2]); // [B, 1, N, 2]
    let options = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Border)
        .with_align_corners(false);
    let planes = image
        .grid_sample_2d(grid, options) // [B, C Z, 1, N]
        .reshape([b, c, z, n])
        .permute([0, 3, 1, 2]); // [B, N, C, Z]

    let uz = points.slice([0..b, 0..n, 2..3]).reshape([b, n, 1]); // [B, N, 1]
    let pos = ((uz + 1.0) * (z as f64 * 0.5) - 0.5).clamp(0.0, (z - 1) as f64); // [B, N, 1]
    let k = Tensor::<B, 1, Int>::arange(0..z as i64, &device).float().reshape([1, 1, z]); // [1, 1, Z]
    let hat = ((pos - k).abs().neg() + 1.0).clamp_min(0.0); // [B, N, Z]
    Ok((planes * hat.unsqueeze_dim::<4>(2)).sum_dim(3).reshape([b, n, c]))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    type TestBackend = burn::backend::NdArray;

    const METHODS: [TrilinearMethod; 3] =
        [TrilinearMethod::Fused, TrilinearMethod::Gather, TrilinearMethod::GridSampleSlices];

    /// Voxel-centre coordinate of index `i` on an axis of `n` cells.
    fn centre(i: usize, n: usize) -> f32 {
        (2 * i + 1) as f32 / n as f32 - 1.0
    }

    /// A volume whose channel values are affine in the continuous voxel indices:
    /// channel 0 = 1 + 2 x + 3 y + 4 z, channel 1 = x - y.
    fn linear_volume(z: usize, y: usize, x: usize) -> Tensor<TestBackend, 5> {
        let mut v = vec![0.0f32; 2 * z * y * x];
        for k in 0..z {
            for j in 0..y {
                for i in 0..x {
                    let at = (k * y + j) * x + i;
                    v[at] = 1.0 + 2.0 * i as f32 + 3.0 * j as f32 + 4.0 * k as f32;
                    v[z * y * x + at] = i as f32 - j as f32;
                }
            }
        }
        Tensor::from_data(TensorData::new(v, [1, 2, z, y, x]), &Default::default())
    }

    fn to_vec<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().to_vec().unwrap()
    }

    fn points(p: &[[f32; 3]]) -> Tensor<TestBackend, 3> {
        let flat: Vec<f32> = p.iter().flatten().copied().collect();
        Tensor::from_data(TensorData::new(flat, [1, p.len(), 3]), &Default::default())
    }

    #[test]
    fn exact_on_a_linear_function_inside_the_centre_hull() {
        let (z, y, x) = (3, 4, 5);
        let vol = linear_volume(z, y, x);
        // Points strictly inside the hull of voxel centres, as continuous indices.
        let idx = [[0.3f32, 0.0, 0.0], [3.7, 2.2, 1.5], [1.0, 1.0, 1.0], [4.0, 3.0, 2.0], [2.5, 0.25, 0.9]];
        let norm: Vec<[f32; 3]> = idx
            .iter()
            .map(|[i, j, k]| {
                [
                    (2.0 * i + 1.0) / x as f32 - 1.0,
                    (2.0 * j + 1.0) / y as f32 - 1.0,
                    (2.0 * k + 1.0) / z as f32 - 1.0,
                ]
            })
            .collect();
        for method in METHODS {
            let out = to_vec(trilinear(vol.clone(), points(&norm), method).unwrap());
            for (p, [i, j, k]) in idx.iter().enumerate() {
                let want0 = 1.0 + 2.0 * i + 3.0 * j + 4.0 * k;
                let want1 = i - j;
                assert!((out[2 * p] - want0).abs() < 1e-4, "{method:?} {p}: {} vs {want0}", out[2 * p]);
                assert!((out[2 * p + 1] - want1).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn voxel_centres_return_voxel_values() {
        let device = Default::default();
        let (z, y, x) = (2, 3, 4);
        let vol = Tensor::<TestBackend, 5>::random([2, 3, z, y, x], Distribution::Default, &device);
        let values = to_vec(vol.clone());
        let mut pts = Vec::new();
        let mut want = Vec::new();
        for bi in 0..2 {
            for (k, j, i) in [(0, 0, 0), (1, 2, 3), (0, 1, 2), (1, 0, 3)] {
                pts.extend([centre(i, x), centre(j, y), centre(k, z)]);
                for ch in 0..3 {
                    want.push(values[(((bi * 3 + ch) * z + k) * y + j) * x + i]);
                }
            }
        }
        let pts = Tensor::<TestBackend, 3>::from_data(TensorData::new(pts, [2, 4, 3]), &device);
        for method in METHODS {
            let out = to_vec(trilinear(vol.clone(), pts.clone(), method).unwrap());
            for (o, w) in out.iter().zip(&want) {
                assert!((o - w).abs() < 1e-5, "{method:?}: {o} vs {w}");
            }
        }
    }

    #[test]
    fn points_outside_clamp_to_the_border() {
        let (z, y, x) = (2, 3, 4);
        let vol = linear_volume(z, y, x);
        // Far outside along every axis, and between the last centre and the box face.
        let p = points(&[
            [-5.0, -5.0, -5.0],
            [3.0, 9.0, 2.0],
            [0.99, centre(1, y), centre(0, z)],
            [centre(2, x), -1.0, 1.0],
        ]);
        let want = [
            1.0,                               // index (0, 0, 0)
            1.0 + 2.0 * 3.0 + 3.0 * 2.0 + 4.0, // index (3, 2, 1)
            1.0 + 2.0 * 3.0 + 3.0 * 1.0,       // x clamped to 3
            1.0 + 2.0 * 2.0 + 4.0,             // y clamped to 0, z clamped to 1
        ];
        for method in METHODS {
            let out = to_vec(trilinear(vol.clone(), p.clone(), method).unwrap());
            for (i, w) in want.iter().enumerate() {
                assert!((out[2 * i] - w).abs() < 1e-4, "{method:?} {i}: {} vs {w}", out[2 * i]);
            }
        }
    }

    #[test]
    fn nan_and_infinite_points_read_border_cells_instead_of_panicking() {
        let vol = linear_volume(2, 3, 4);
        let p = points(&[[f32::NAN, 0.0, 0.0], [f32::INFINITY, f32::NEG_INFINITY, f32::NAN]]);
        let out = to_vec(trilinear(vol, p, TrilinearMethod::Gather).unwrap());
        assert!(out.iter().all(|v| v.is_finite()), "{out:?}");
    }

    #[test]
    fn single_cell_axes_are_constant() {
        let vol = linear_volume(1, 1, 3);
        let p = points(&[[centre(1, 3), 0.7, -0.4], [centre(2, 3), -3.0, 3.0]]);
        for method in METHODS {
            let out = to_vec(trilinear(vol.clone(), p.clone(), method).unwrap());
            assert!((out[0] - 3.0).abs() < 1e-5 && (out[2] - 5.0).abs() < 1e-5, "{method:?} {out:?}");
        }
    }

    /// The gather lookup's volume gradient (a row add) against the slice method's, on a
    /// general volume and on a one-cell-high one (the feature maps of the lifting, 4 corners).
    #[test]
    fn gather_and_slices_agree_on_volume_gradients() {
        type Ad = burn::backend::Autodiff<TestBackend>;
        let device = Default::default();
        for dims in [[2, 5, 3, 6, 7], [3, 4, 1, 5, 6]] {
            let vol = Tensor::<Ad, 5>::random(dims, Distribution::Default, &device);
            let pts = Tensor::<Ad, 3>::random([dims[0], 60, 3], Distribution::Uniform(-1.3, 1.3), &device);
            let weights = Tensor::<Ad, 3>::random([dims[0], 60, dims[1]], Distribution::Default, &device);
            let grad = |method: TrilinearMethod| {
                let v = vol.clone().require_grad();
                let out = trilinear(v.clone(), pts.clone(), method).unwrap();
                let grads = (out * weights.clone()).sum().backward();
                v.grad(&grads).unwrap().into_data().to_vec::<f32>().unwrap()
            };
            let (a, b) = (grad(TrilinearMethod::Gather), grad(TrilinearMethod::GridSampleSlices));
            assert!(a.iter().any(|g| g.abs() > 1e-3), "the gradient is not all zero");
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-4, "{dims:?}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn gather_and_slices_agree_on_random_points() {
        let device = Default::default();
        let vol = Tensor::<TestBackend, 5>::random([2, 5, 3, 6, 7], Distribution::Default, &device);
        let pts = Tensor::<TestBackend, 3>::random([2, 50, 3], Distribution::Uniform(-1.3, 1.3), &device);
        let a = to_vec(trilinear_gather(vol.clone(), pts.clone()).unwrap());
        let b = to_vec(trilinear_slices(vol, pts).unwrap());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
    }

    #[test]
    fn normalise_points_maps_box_faces_to_unit_cube() {
        let p = points(&[[-2.0, 0.0, 0.0], [2.0, 10.0, 3.0], [0.0, 5.0, 1.5]]);
        let u = to_vec(normalise_points(p, [-2.0, 0.0, 0.0], [2.0, 10.0, 3.0]).unwrap());
        let want = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0];
        for (a, b) in u.iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(normalise_points(points(&[[0.0; 3]]), [0.0; 3], [1.0, 0.0, 1.0]).is_err());
    }

    #[test]
    fn world_voxel_centres_of_the_geometry_grid_return_their_values() {
        use nalgebra::Point3;
        use sslcounter_geometry::VoxelGrid;
        let device = Default::default();
        let aabb = Aabb::new(Point3::new(-3.0, 1.0, 0.0), Point3::new(5.0, 4.0, 2.0)).unwrap();
        let grid = VoxelGrid::new(aabb, [4, 3, 2]).unwrap();
        let vol = Tensor::<TestBackend, 5>::random([1, 2, 2, 3, 4], Distribution::Default, &device);
        let values = to_vec(vol.clone());
        let centres: Vec<f32> =
            grid.centres().iter().flat_map(|p| [p.x as f32, p.y as f32, p.z as f32]).collect();
        let pts = Tensor::<TestBackend, 3>::from_data(TensorData::new(centres, [1, grid.len(), 3]), &device);
        let u = normalise_points_in_box(pts, &aabb).unwrap();
        let out = to_vec(trilinear(vol, u, TrilinearMethod::default()).unwrap());
        for cell in 0..grid.len() {
            for ch in 0..2 {
                assert!((out[2 * cell + ch] - values[ch * grid.len() + cell]).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn shape_errors_are_reported() {
        let device = Default::default();
        let vol = Tensor::<TestBackend, 5>::zeros([2, 1, 2, 2, 2], &device);
        let pts = Tensor::<TestBackend, 3>::zeros([1, 4, 3], &device);
        assert!(trilinear_gather(vol.clone(), pts).is_err());
        let pts = Tensor::<TestBackend, 3>::zeros([2, 4, 2], &device);
        assert!(trilinear_slices(vol, pts).is_err());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]

        /// The lookup is a convex combination of voxel values, inside or outside the box.
        #[test]
        fn lookup_stays_within_the_volume_range(
            values in proptest::collection::vec(-3.0f32..3.0, 2 * 3 * 4),
            p in proptest::collection::vec(-2.0f32..2.0, 3 * 5),
        ) {
            let device = Default::default();
            let (lo, hi) = values.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
            let vol = Tensor::<TestBackend, 5>::from_data(TensorData::new(values, [1, 1, 2, 3, 4]), &device);
            let pts = Tensor::<TestBackend, 3>::from_data(TensorData::new(p, [1, 5, 3]), &device);
            for method in METHODS {
                let out = to_vec(trilinear(vol.clone(), pts.clone(), method).unwrap());
                proptest::prop_assert!(out.iter().all(|v| *v >= lo - 1e-5 && *v <= hi + 1e-5));
            }
        }
    }
}
