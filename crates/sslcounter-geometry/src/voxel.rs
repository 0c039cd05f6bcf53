//! Voxel grids over a scene box and the bird's-eye ground grid.
//!
//! # The normalised-coordinate convention
//! Every volume tensor in the project is `[B, C, Z, Y, X]` over an [`Aabb`]. A world point maps to
//! normalised coordinates `u = 2 (p - min) / (max - min) - 1` per axis, so the box faces are at
//! -1 and +1, and the centre of cell `i` of `N` cells along an axis sits at `u = (2 i + 1) / N - 1`
//! (PyTorch's `align_corners = false`). Trilinear lookup (`sslcounter-render`) uses exactly this
//! mapping; [`VoxelGrid::normalised_to_index`] is the continuous cell index it interpolates at.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::aabb::Aabb;
use crate::error::{positive, GeometryError};

/// A regular grid of `dims = [nx, ny, nz]` cells over a scene box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VoxelGrid {
    /// The box the grid covers.
    pub aabb: Aabb,
    /// Cell counts `[nx, ny, nz]`.
    pub dims: [usize; 3],
}

impl VoxelGrid {
    /// Builds a grid; every dimension must be at least 1.
    pub fn new(aabb: Aabb, dims: [usize; 3]) -> Result<Self, GeometryError> {
        aabb.validate()?;
        if dims.contains(&0) {
            return Err(GeometryError::Invalid {
                field: "voxel_grid.dims".into(),
                detail: format!("every dimension must be at least 1, got {dims:?}"),
            });
        }
        Ok(Self { aabb, dims })
    }

    /// A grid whose cells are about `cell_size` metres on each axis (counts rounded up).
    pub fn with_cell_size(aabb: Aabb, cell_size: [f64; 3]) -> Result<Self, GeometryError> {
        let e = aabb.extent();
        let mut dims = [0usize; 3];
        for i in 0..3 {
            let s = positive(&format!("voxel_grid.cell_size[{i}]"), cell_size[i])?;
            dims[i] = ((e[i] / s) - 1e-9).ceil().max(1.0) as usize;
        }
        Self::new(aabb, dims)
    }

    /// Number of cells, `nx * ny * nz`.
    pub fn len(&self) -> usize {
        self.dims.iter().product()
    }

    /// Always false: a grid has at least one cell.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Cell edge lengths, metres.
    pub fn voxel_size(&self) -> Vector3<f64> {
        let e = self.aabb.extent();
        Vector3::new(e.x / self.dims[0] as f64, e.y / self.dims[1] as f64, e.z / self.dims[2] as f64)
    }

    /// Volume of one cell, cubic metres.
    pub fn voxel_volume(&self) -> f64 {
        self.voxel_size().product()
    }

    /// Centre of cell `(ix, iy, iz)`, world coordinates.
    pub fn centre(&self, ix: usize, iy: usize, iz: usize) -> Point3<f64> {
        let s = self.voxel_size();
        self.aabb.min
            + Vector3::new((ix as f64 + 0.5) * s.x, (iy as f64 + 0.5) * s.y, (iz as f64 + 0.5) * s.z)
    }

    /// Flat index of cell `(ix, iy, iz)` in the `[Z, Y, X]` row-major layout of volume tensors.
    pub fn flat_index(&self, ix: usize, iy: usize, iz: usize) -> usize {
        (iz * self.dims[1] + iy) * self.dims[0] + ix
    }

    /// All cell centres in `[Z, Y, X]` row-major order (the order of a flattened volume).
    pub fn centres(&self) -> Vec<Point3<f64>> {
        let [nx, ny, nz] = self.dims;
        let mut out = Vec::with_capacity(self.len());
        for iz in 0..nz {
            for iy in 0..ny {
                for ix in 0..nx {
                    out.push(self.centre(ix, iy, iz));
                }
            }
        }
        out
    }

    /// World point to normalised coordinates in `[-1, 1]` inside the box.
    pub fn to_normalised(&self, p_world: &Point3<f64>) -> Vector3<f64> {
        let e = self.aabb.extent();
        let d = p_world - self.aabb.min;
        Vector3::new(2.0 * d.x / e.x - 1.0, 2.0 * d.y / e.y - 1.0, 2.0 * d.z / e.z - 1.0)
    }

    /// Normalised coordinates to a world point (inverse of [`VoxelGrid::to_normalised`]).
    pub fn from_normalised(&self, u: &Vector3<f64>) -> Point3<f64> {
        let e = self.aabb.extent();
        self.aabb.min
            + Vector3::new((u.x + 1.0) * 0.5 * e.x, (u.y + 1.0) * 0.5 * e.y, (u.z + 1.0) * 0.5 * e.z)
    }

    /// Normalised coordinates to continuous cell indices `(x, y, z)`: integer values are cell
    /// centres, `-0.5` and `N - 0.5` are the box faces.
    pub fn normalised_to_index(&self, u: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            ((u.x + 1.0) * self.dims[0] as f64 - 1.0) * 0.5,
            ((u.y + 1.0) * self.dims[1] as f64 - 1.0) * 0.5,
            ((u.z + 1.0) * self.dims[2] as f64 - 1.0) * 0.5,
        )
    }

    /// World point to continuous cell indices (see [`VoxelGrid::normalised_to_index`]).
    pub fn world_to_index(&self, p_world: &Point3<f64>) -> Vector3<f64> {
        self.normalised_to_index(&self.to_normalised(p_world))
    }

    /// The cell containing a world point, or `None` outside the box.
    pub fn cell_of(&self, p_world: &Point3<f64>) -> Option<[usize; 3]> {
        if !self.aabb.contains(p_world) {
            return None;
        }
        let i = self.world_to_index(p_world);
        let clamp = |v: f64, n: usize| ((v + 0.5).floor().max(0.0) as usize).min(n - 1);
        Some([clamp(i.x, self.dims[0]), clamp(i.y, self.dims[1]), clamp(i.z, self.dims[2])])
    }
}

/// The bird's-eye ground-plane grid: square cells of `cell_size` metres over the box's x-y
/// extent, stored row-major `[ny, nx]` with row `iy` along world y.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundGrid {
    /// The scene box whose footprint the grid covers.
    pub aabb: Aabb,
    /// Cell edge length, metres.
    pub cell_size: f64,
    nx: usize,
    ny: usize,
}

impl GroundGrid {
    /// Builds a ground grid with cells of `cell_size` metres (counts rounded up, so the grid may
    /// extend slightly past the box's max corner).
    pub fn new(aabb: Aabb, cell_size: f64) -> Result<Self, GeometryError> {
        aabb.validate()?;
        let cell_size = positive("ground_grid.cell_size", cell_size)?;
        let e = aabb.extent();
        let nx = ((e.x / cell_size) - 1e-9).ceil().max(1.0) as usize;
        let ny = ((e.y / cell_size) - 1e-9).ceil().max(1.0) as usize;
        Ok(Self { aabb, cell_size, nx, ny })
    }

    /// Cells along world x.
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Cells along world y.
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// The cell `(ix, iy)` containing ground position `(x, y)`, or `None` outside the grid.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let fx = (x - self.aabb.min.x) / self.cell_size;
        let fy = (y - self.aabb.min.y) / self.cell_size;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        (ix < self.nx && iy < self.ny).then_some((ix, iy))
    }

    /// Centre of cell `(ix, iy)` on the ground (`z = aabb.min.z`).
    pub fn cell_centre(&self, ix: usize, iy: usize) -> Point3<f64> {
        Point3::new(
            self.aabb.min.x + (ix as f64 + 0.5) * self.cell_size,
            self.aabb.min.y + (iy as f64 + 0.5) * self.cell_size,
            self.aabb.min.z,
        )
    }

    /// Continuous cell coordinates `(x, y)` of a ground position; integer values are cell
    /// centres (for splatting Gaussian kernels).
    pub fn to_cell_coords(&self, x: f64, y: f64) -> (f64, f64) {
        ((x - self.aabb.min.x) / self.cell_size - 0.5, (y - self.aabb.min.y) / self.cell_size - 0.5)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn grid() -> VoxelGrid {
        let aabb = Aabb::new(Point3::new(-4.0, -2.0, 0.0), Point3::new(4.0, 6.0, 2.0)).unwrap();
        VoxelGrid::new(aabb, [8, 4, 2]).unwrap()
    }

    #[test]
    fn centres_sit_at_the_stated_normalised_coordinates() {
        let g = grid();
        let u = g.to_normalised(&g.centre(0, 3, 1));
        assert!((u - Vector3::new(1.0 / 8.0 - 1.0, 7.0 / 4.0 - 1.0, 3.0 / 2.0 - 1.0)).norm() < 1e-12);
        let i = g.normalised_to_index(&u);
        assert!((i - Vector3::new(0.0, 3.0, 1.0)).norm() < 1e-12);
        // Box faces are at -1 and +1, index -0.5 and N - 0.5.
        assert!((g.to_normalised(&g.aabb.max) - Vector3::repeat(1.0)).norm() < 1e-12);
        assert!((g.world_to_index(&g.aabb.min) - Vector3::repeat(-0.5)).norm() < 1e-12);
    }

    #[test]
    fn flat_order_matches_centres() {
        let g = grid();
        let centres = g.centres();
        assert_eq!(centres.len(), 64);
        assert_eq!(centres[g.flat_index(5, 2, 1)], g.centre(5, 2, 1));
        assert_eq!(g.cell_of(&g.centre(5, 2, 1)), Some([5, 2, 1]));
        assert_eq!(g.cell_of(&Point3::new(0.0, 0.0, -0.1)), None);
    }

    #[test]
    fn ground_grid_cells() {
        let g = GroundGrid::new(grid().aabb, 0.5).unwrap();
        assert_eq!((g.nx(), g.ny()), (16, 16));
        assert_eq!(g.cell_of(-3.9, -1.9), Some((0, 0)));
        assert_eq!(g.cell_of(4.1, 0.0), None);
        let c = g.cell_centre(3, 5);
        assert_eq!(g.cell_of(c.x, c.y), Some((3, 5)));
        assert_eq!(g.to_cell_coords(c.x, c.y), (3.0, 5.0));
        assert!(GroundGrid::new(grid().aabb, 0.0).is_err());
    }

    proptest! {
        #[test]
        fn normalised_round_trip(x in -4.0f64..4.0, y in -2.0f64..6.0, z in 0.0f64..2.0) {
            let g = grid();
            let p = Point3::new(x, y, z);
            prop_assert!((g.from_normalised(&g.to_normalised(&p)) - p).norm() < 1e-12);
        }
    }
}
