//! Image and map files: PNG writing, decoding with errors that name the file and field, and
//! depth priors as `.npy` or 16-bit PNG.

use std::path::Path;

use crate::array::{InstanceMask, Map2, RgbImage};
use crate::error::DataError;
use crate::npy;

pub(super) fn write_png_rgb(path: &Path, img: &RgbImage) -> Result<(), DataError> {
    let buf = image::RgbImage::from_raw(img.width, img.height, img.data.clone())
        .ok_or_else(|| DataError::invalid(path, "image", "buffer size does not match width x height"))?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, "image", format!("cannot write PNG: {e}")))
}

pub(super) fn write_png_u16(path: &Path, mask: &InstanceMask) -> Result<(), DataError> {
    let buf: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(mask.width, mask.height, mask.data.clone()).ok_or_else(|| {
            DataError::invalid(path, "instance_mask", "buffer size does not match width x height")
        })?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, "instance_mask", format!("cannot write PNG: {e}")))
}

/// Decodes an image file (format guessed from its content), mapping decoder failures (corrupt
/// or truncated data) to [`DataError::ImageDecode`].
pub(crate) fn decode_image(path: &Path, field: &str) -> Result<image::DynamicImage, DataError> {
    if !path.exists() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), field: field.to_string() });
    }
    let decode_err = |detail: String| DataError::ImageDecode {
        path: path.to_path_buf(),
        field: field.to_string(),
        detail,
    };
    image::ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .decode()
        .map_err(|e| decode_err(e.to_string()))
}

/// Reads an RGB image, checking its size against `expected` `(width, height)` when given.
pub fn read_rgb(path: &Path, field: &str, expected: Option<(u32, u32)>) -> Result<RgbImage, DataError> {
    let img = decode_image(path, field)?.to_rgb8();
    if let Some((ew, eh)) = expected {
        if img.dimensions() != (ew, eh) {
            return Err(DataError::WrongImageSize {
                path: path.to_path_buf(),
                field: field.to_string(),
                expected_width: ew,
                expected_height: eh,
                found_width: img.width(),
                found_height: img.height(),
            });
        }
    }
    Ok(RgbImage { width: img.width(), height: img.height(), data: img.into_raw() })
}

pub(super) fn read_mask(path: &Path, field: &str, (w, h): (u32, u32)) -> Result<InstanceMask, DataError> {
    let img = decode_image(path, field)?;
    let data: Vec<u16> = match &img {
        image::DynamicImage::ImageLuma16(b) => b.as_raw().clone(),
        image::DynamicImage::ImageLuma8(b) => b.as_raw().iter().map(|&v| v as u16).collect(),
        other => {
            return Err(DataError::ImageDecode {
                path: path.to_path_buf(),
                field: field.to_string(),
                detail: format!("instance masks must be 8- or 16-bit greyscale, found {:?}", other.color()),
            })
        }
    };
    if (img.width(), img.height()) != (w, h) {
        return Err(DataError::WrongImageSize {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected_width: w,
            expected_height: h,
            found_width: img.width(),
            found_height: img.height(),
        });
    }
    Ok(InstanceMask { width: w, height: h, data })
}

/// Reads a depth prior `[H, W]`: a float `.npy`, or a 16-bit greyscale PNG scaled to `[0, 1]`
/// (`value / 65535`) as Depth Anything exports are commonly saved.
pub fn read_prior(path: &Path, field: &str, hw: [usize; 2]) -> Result<Map2, DataError> {
    let is_png = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        return npy::read_map2(path, field, Some(hw));
    }
    let mut map = crate::prior::read_grey16(path, field, hw, false)?;
    map.data.iter_mut().for_each(|v| *v /= 65535.0);
    Ok(map)
}
