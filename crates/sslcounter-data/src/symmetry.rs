//! The symmetries of a scene box's footprint as a training augmentation: a frame and its labels
//! mirrored through the box's vertical mid-planes, with every camera mirrored too.
//!
//! Mirroring the world through a vertical plane and each camera with it
//! ([`sslcounter_geometry::Camera::mirrored`]) flips every image left to right, so a mirrored
//! frame is a new, consistent scene: the crowd stands mirrored in the box, each view shows it
//! flipped, and the lifting (which projects voxels through the cameras) builds the mirrored
//! volume. With the plane through the box's centre the box maps onto itself, so the volume
//! and ground-plane labels are flipped along an axis, and the image density maps are rebuilt
//! from the flipped head pixels with the dataset's [`DensitySpec`] (a map's cells are centred
//! at `stride * j`, so flipping its cells would shift the mass by `(W - 1) / stride - (w - 1)`
//! cells; rebuilding is what a loader would have written for the mirrored image).
//!
//! The half-turn about the box's vertical axis is the two mirrors in turn: the images come
//! back unflipped and only the cameras and the 3D labels turn.

use sslcounter_geometry::{flip_pixel, Aabb, Mirror};

use crate::array::{InstanceMask, Map2, RgbImage, Volume3};
use crate::density::{image_density, DensitySpec};
use crate::error::DataError;
use crate::sample::{Frame, HeadObservation, Labels, View, ViewLabels};

/// One of the four symmetries of an axis-aligned box's footprint that keep z.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxSymmetry {
    /// No change.
    Identity,
    /// The mirror through the plane `x = centre.x` (images flipped).
    MirrorX,
    /// The mirror through the plane `y = centre.y` (images flipped).
    MirrorY,
    /// The half-turn about the vertical axis through the centre (both mirrors; images as they
    /// are).
    HalfTurn,
}

impl BoxSymmetry {
    /// All four, in a fixed order.
    pub const ALL: [BoxSymmetry; 4] =
        [BoxSymmetry::Identity, BoxSymmetry::MirrorX, BoxSymmetry::MirrorY, BoxSymmetry::HalfTurn];

    /// The mirrors through `scene_box`'s mid-planes that make up this symmetry, in order.
    pub fn mirrors(&self, scene_box: &Aabb) -> Vec<Mirror> {
        let c = scene_box.centre();
        let (x, y) = (Mirror::X { at: c.x }, Mirror::Y { at: c.y });
        match self {
            BoxSymmetry::Identity => vec![],
            BoxSymmetry::MirrorX => vec![x],
            BoxSymmetry::MirrorY => vec![y],
            BoxSymmetry::HalfTurn => vec![x, y],
        }
    }

    /// `frame` and, when given, its `labels` under this symmetry. Labels need the dataset's
    /// density spec (to rebuild the image density maps). The identity returns clones.
    pub fn apply(
        &self,
        frame: &Frame,
        labels: Option<&Labels>,
        spec: &DensitySpec,
    ) -> Result<(Frame, Option<Labels>), DataError> {
        let mirrors = self.mirrors(&frame.scene_box);
        let Some((first, rest)) = mirrors.split_first() else {
            return Ok((frame.clone(), labels.cloned()));
        };
        let mut labels = labels.map(|l| mirror_labels(l, frame, first, spec)).transpose()?;
        let mut frame = mirror_frame(frame, first)?;
        for mirror in rest {
            labels = labels.map(|l| mirror_labels(&l, &frame, mirror, spec)).transpose()?;
            frame = mirror_frame(&frame, mirror)?;
        }
        Ok((frame, labels))
    }
}

/// `frame` mirrored through `mirror` (a plane through its box's centre): cameras mirrored,
/// images and depth priors flipped left to right. Same id, scene and box.
pub fn mirror_frame(frame: &Frame, mirror: &Mirror) -> Result<Frame, DataError> {
    check_plane(&frame.scene_box, mirror)?;
    let views = frame
        .views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let camera = v.camera.mirrored(mirror).map_err(|e| {
                DataError::config(format!("frame {}.views[{i}].camera", frame.id), e.to_string())
            })?;
            Ok(View {
                camera_id: v.camera_id.clone(),
                camera,
                image: flip_image(&v.image),
                depth_prior: v.depth_prior.as_ref().map(flip_map_columns),
            })
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    Ok(Frame {
        id: frame.id.clone(),
        scene: frame.scene.clone(),
        time_index: frame.time_index,
        scene_box: frame.scene_box,
        views,
    })
}

/// `labels` of `frame` mirrored through `mirror` (a plane through the box's centre): 3D heads
/// reflected, head pixels flipped, image density maps rebuilt from the flipped in-image heads
/// with `spec`, true depth and instance masks flipped, the ground map and the volume flipped
/// along the mirror's axis. Counts are unchanged. The volume's voxels span the box exactly, so
/// its flip is exact; the ground grid's cells start at the box's minimum and may overhang its
/// maximum, so its flip is exact only when the box's extent is a multiple of `ground_cell_m`
/// (otherwise mass moves by the overhang, under a cell; training and evaluation read the volume,
/// not the ground map).
pub fn mirror_labels(
    labels: &Labels,
    frame: &Frame,
    mirror: &Mirror,
    spec: &DensitySpec,
) -> Result<Labels, DataError> {
    check_plane(&frame.scene_box, mirror)?;
    if frame.views.len() != labels.views.len() {
        return Err(DataError::config(
            format!("frame {}", frame.id),
            format!("{} views but {} view labels", frame.views.len(), labels.views.len()),
        ));
    }
    let views = frame
        .views
        .iter()
        .zip(&labels.views)
        .map(|(view, vl)| {
            let (w, h) = view.camera.size();
            let heads: Vec<HeadObservation> =
                vl.heads.iter().map(|o| HeadObservation { pixel: flip_pixel(&o.pixel, w), ..*o }).collect();
            let inside: Vec<_> = heads.iter().filter(|o| o.in_image).map(|o| o.pixel).collect();
            ViewLabels {
                count: vl.count,
                density: image_density(&inside, w, h, spec),
                heads,
                depth: vl.depth.as_ref().map(flip_map_columns),
                instance_mask: vl.instance_mask.as_ref().map(flip_mask),
            }
        })
        .collect();
    let (ground_density, volume_density) = match mirror {
        Mirror::X { .. } => {
            (flip_map_columns(&labels.ground_density), flip_volume(&labels.volume_density, Axis::X))
        }
        Mirror::Y { .. } => {
            (flip_map_rows(&labels.ground_density), flip_volume(&labels.volume_density, Axis::Y))
        }
    };
    Ok(Labels {
        heads_world: labels.heads_world.iter().map(|p| mirror.point(p)).collect(),
        scene_count: labels.scene_count,
        views,
        ground_density,
        volume_density,
    })
}

/// Only mirrors through the box's centre map the box (and its label grids) onto themselves.
fn check_plane(scene_box: &Aabb, mirror: &Mirror) -> Result<(), DataError> {
    let c = scene_box.centre();
    let (at, mid, name) = match *mirror {
        Mirror::X { at } => (at, c.x, "x"),
        Mirror::Y { at } => (at, c.y, "y"),
    };
    let tolerance = 1e-9 * (1.0 + mid.abs());
    if (at - mid).abs() > tolerance {
        return Err(DataError::config(
            format!("mirror.{name}"),
            format!("the plane {name} = {at} is not the scene box's mid-plane {name} = {mid}"),
        ));
    }
    Ok(())
}

/// A volume axis.
#[derive(Debug, Clone, Copy)]
enum Axis {
    X,
    Y,
}

/// A row-major array of rows `width` pixels of `channels` values each, every row reversed
/// pixel by pixel.
fn flip_columns<T: Copy>(data: &[T], width: usize, channels: usize) -> Vec<T> {
    let row = (width * channels).max(1);
    data.chunks(row).flat_map(|r| r.chunks(channels.max(1)).rev().flatten().copied()).collect()
}

fn flip_image(image: &RgbImage) -> RgbImage {
    RgbImage { data: flip_columns(&image.data, image.width as usize, 3), ..*image }
}

fn flip_mask(mask: &InstanceMask) -> InstanceMask {
    InstanceMask { data: flip_columns(&mask.data, mask.width as usize, 1), ..*mask }
}

fn flip_map_columns(map: &Map2) -> Map2 {
    Map2 { data: flip_columns(&map.data, map.width, 1), ..*map }
}

fn flip_map_rows(map: &Map2) -> Map2 {
    let data = map.data.chunks(map.width.max(1)).rev().flatten().copied().collect();
    Map2 { height: map.height, width: map.width, data }
}

fn flip_volume(volume: &Volume3, axis: Axis) -> Volume3 {
    let [nz, ny, nx] = volume.shape();
    let mut data = Vec::with_capacity(volume.data.len());
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let (sy, sx) = match axis {
                    Axis::X => (y, nx - 1 - x),
                    Axis::Y => (ny - 1 - y, x),
                };
                data.push(volume.data[(z * ny + sy) * nx + sx]);
            }
        }
    }
    Volume3 { nz, ny, nx, data }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::density::volume_density;
    use crate::synth::{Generator, Preset, Size, SynthConfig};

    fn frame_of_the_tiny_twin() -> (crate::LabeledFrame, DensitySpec) {
        let config = SynthConfig::preset(Preset::Pets, Size::Tiny, 3);
        (Generator::new(&config).unwrap().frame(0).unwrap(), config.density)
    }

    #[test]
    fn a_mirrored_frame_is_the_scene_the_mirrored_cameras_see() {
        let (sample, spec) = frame_of_the_tiny_twin();
        let (frame, labels) = (sample.frame(), sample.labels());
        for symmetry in BoxSymmetry::ALL {
            let (f, l) = symmetry.apply(frame, Some(labels), &spec).unwrap();
            let l = l.unwrap();
            assert_eq!(l.scene_count, labels.scene_count);
            assert!((l.volume_density.sum() - labels.volume_density.sum()).abs() < 1e-3);
            let flipped = matches!(symmetry, BoxSymmetry::MirrorX | BoxSymmetry::MirrorY);
            for (v, (view, vl)) in f.views.iter().zip(&l.views).enumerate() {
                let orig = &frame.views[v];
                let (w, h) = orig.camera.size();
                // Each world head projects, through the new camera, to its recorded pixel.
                for o in vl.heads.iter().filter(|o| o.in_image) {
                    let head = l.heads_world[o.world_index.unwrap()];
                    let px = view.camera.project_unbounded(&head).unwrap();
                    assert!((px - o.pixel).norm() < 1e-6, "{symmetry:?} view {v}");
                }
                // The image is flipped (or not) pixel for pixel.
                for (x, y) in [(0, 0), (3, h - 1), (w - 1, h / 2)] {
                    let src = if flipped { w - 1 - x } else { x };
                    assert_eq!(view.image.pixel(x, y), orig.image.pixel(src, y));
                }
                assert_eq!(vl.count, labels.views[v].count);
                assert!((vl.density.sum() - labels.views[v].density.sum()).abs() < 1e-3);
                if !flipped {
                    let d = vl.density.data.iter().zip(&labels.views[v].density.data);
                    assert!(d.map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) < 1e-5, "{symmetry:?}");
                }
            }
        }
    }

    #[test]
    fn the_flipped_volume_is_the_volume_of_the_mirrored_heads() {
        let (sample, spec) = frame_of_the_tiny_twin();
        let (frame, labels) = (sample.frame(), sample.labels());
        for symmetry in [BoxSymmetry::MirrorX, BoxSymmetry::MirrorY] {
            let (f, l) = symmetry.apply(frame, Some(labels), &spec).unwrap();
            let l = l.unwrap();
            let counted: Vec<_> = l.heads_world.iter().filter(|p| f.scene_box.contains(p)).copied().collect();
            let rebuilt = volume_density(&counted, &f.scene_box, &spec);
            let diff = rebuilt.data.iter().zip(&l.volume_density.data).map(|(a, b)| (a - b).abs());
            assert!(diff.fold(0.0, f32::max) < 1e-5, "{symmetry:?}");
        }
    }

    #[test]
    fn a_plane_off_the_box_centre_is_refused() {
        let (sample, _) = frame_of_the_tiny_twin();
        let frame = sample.frame();
        let off = Mirror::X { at: frame.scene_box.centre().x + 0.5 };
        let err = mirror_frame(frame, &off).unwrap_err().to_string();
        assert!(err.contains("mirror.x") && err.contains("mid-plane"), "{err}");
    }
}
