//! A monocular depth network loaded from an ONNX file and run on the CPU with tract.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sslcounter_data::{Map2, RgbImage};
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::GenericFactoid;

use crate::error::PriorError;

/// Depth Anything V2's input size: the shorter image side is resized to it (a multiple of 14).
pub const DEPTH_ANYTHING_INPUT_SIZE: u32 = 518;
/// Depth Anything V2's patch size: free input sizes are rounded to multiples of it.
pub const DEPTH_ANYTHING_MULTIPLE: u32 = 14;
/// ImageNet channel means (RGB, images scaled to `[0, 1]`), Depth Anything's normalisation.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB), Depth Anything's normalisation.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How images are prepared for the network. The default is Depth Anything V2's.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthNetConfig {
    /// For a model with a free input size: both sides become at least this, keeping the aspect
    /// ratio, rounded to multiples of [`DepthNetConfig::multiple_of`] (Depth Anything's
    /// `lower_bound` resize). `None` means [`DEPTH_ANYTHING_INPUT_SIZE`]. A model with a fixed
    /// input size is fed exactly that size (the image is stretched); asking for another size
    /// is then an error that names both.
    pub input_size: Option<u32>,
    /// Free input sizes are rounded to multiples of this (14 for Depth Anything's ViT patches;
    /// 1 for no rounding).
    pub multiple_of: u32,
    /// Per-channel mean subtracted from the image scaled to `[0, 1]` (RGB).
    pub mean: [f32; 3],
    /// Per-channel standard deviation the image is divided by after the mean (RGB).
    pub std: [f32; 3],
}

impl Default for DepthNetConfig {
    fn default() -> Self {
        Self {
            input_size: None,
            multiple_of: DEPTH_ANYTHING_MULTIPLE,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }
}

impl DepthNetConfig {
    /// Checks every value; names the setting on error.
    pub fn validate(&self) -> Result<(), PriorError> {
        if self.input_size == Some(0) {
            return Err(PriorError::config("input_size", "must be at least 1"));
        }
        if self.multiple_of == 0 {
            return Err(PriorError::config("multiple_of", "must be at least 1"));
        }
        if !self.mean.iter().all(|m| m.is_finite()) {
            return Err(PriorError::config("mean", format!("must be finite, got {:?}", self.mean)));
        }
        if !self.std.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(PriorError::config("std", format!("must be finite and > 0, got {:?}", self.std)));
        }
        Ok(())
    }
}

type Plan = Arc<TypedRunnableModel>;

/// A monocular depth network: input a normalised RGB image `[1, 3, H, W]` float32, output one
/// map `[1, h, w]`, `[1, 1, h, w]` or `[h, w]` (relative disparity for Depth Anything), which
/// [`DepthNet::predict`] resamples to the image's resolution.
///
/// The model is optimised once per input size (all frames of a camera share one).
pub struct DepthNet {
    path: PathBuf,
    model: InferenceModel,
    /// `[H, W]` when the model's input size is fixed.
    fixed: Option<[usize; 2]>,
    config: DepthNetConfig,
    plans: HashMap<[usize; 2], Plan>,
}

impl std::fmt::Debug for DepthNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthNet")
            .field("path", &self.path)
            .field("fixed_input", &self.fixed)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// A dimension for messages: its value, or `?` when free.
fn dim_text(d: &GenericFactoid<TDim>) -> String {
    match d {
        GenericFactoid::Only(v) => v.to_string(),
        GenericFactoid::Any => "?".into(),
    }
}

/// A concrete dimension, if the model fixes it.
fn dim_value(d: &GenericFactoid<TDim>) -> Option<usize> {
    match d {
        GenericFactoid::Only(v) => v.to_i64().ok().and_then(|v| usize::try_from(v).ok()),
        GenericFactoid::Any => None,
    }
}

impl DepthNet {
    /// Loads an ONNX file and checks that its single input is `[1, 3, H, W]` float32 (H and W
    /// fixed or free; a free batch dimension is taken as 1).
    pub fn load(path: &Path, config: DepthNetConfig) -> Result<Self, PriorError> {
        config.validate()?;
        let model_err =
            |e: TractError| PriorError::Model { path: path.to_path_buf(), detail: format!("{e:#}") };
        if !path.is_file() {
            return Err(PriorError::Model { path: path.to_path_buf(), detail: "no such file".into() });
        }
        let model = tract_onnx::onnx().model_for_path(path).map_err(model_err)?;
        let expected = "one input [1, 3, H, W] float32 (a normalised RGB image)".to_string();
        if model.inputs.len() != 1 {
            return Err(PriorError::InputShape {
                path: path.to_path_buf(),
                found: format!("{} inputs", model.inputs.len()),
                expected,
            });
        }
        if model.outputs.is_empty() {
            return Err(PriorError::Model {
                path: path.to_path_buf(),
                detail: "the model has no output".into(),
            });
        }
        let fact = model.input_fact(0).map_err(model_err)?;
        let dims: Vec<&GenericFactoid<TDim>> = fact.shape.dims().collect();
        let found = format!(
            "[{}]{}",
            dims.iter().map(|d| dim_text(d)).collect::<Vec<_>>().join(", "),
            match &fact.datum_type {
                GenericFactoid::Only(dt) => format!(" {dt:?}"),
                GenericFactoid::Any => String::new(),
            }
        );
        let shape_err = || PriorError::InputShape {
            path: path.to_path_buf(),
            found: found.clone(),
            expected: expected.clone(),
        };
        let datum_ok = match &fact.datum_type {
            GenericFactoid::Only(dt) => *dt == f32::datum_type(),
            GenericFactoid::Any => true,
        };
        // An input without any shape information is accepted; tract checks it when typed.
        let fixed = if dims.is_empty() && fact.shape.is_open() {
            None
        } else {
            if dims.len() != 4 || !datum_ok {
                return Err(shape_err());
            }
            if dim_value(dims[0]).is_some_and(|b| b != 1) || dim_value(dims[1]).is_some_and(|c| c != 3) {
                return Err(shape_err());
            }
            match (dim_value(dims[2]), dim_value(dims[3])) {
                (Some(h), Some(w)) if h > 0 && w > 0 => Some([h, w]),
                (None, None) => None,
                _ => return Err(shape_err()),
            }
        };
        if let (Some([h, w]), Some(asked)) = (fixed, config.input_size) {
            if h.min(w) != asked as usize {
                return Err(PriorError::InputShape {
                    path: path.to_path_buf(),
                    found: format!("[1, 3, {h}, {w}] (fixed)"),
                    expected: format!(
                        "an input size of {asked} as asked; leave the input size out for this model"
                    ),
                });
            }
        }
        Ok(Self { path: path.to_path_buf(), model, fixed, config, plans: HashMap::new() })
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The model's fixed input size `[H, W]`, or `None` when it is free.
    pub fn fixed_input(&self) -> Option<[usize; 2]> {
        self.fixed
    }

    /// The network input size `[H, W]` used for an image of `width x height`.
    pub fn input_hw(&self, width: u32, height: u32) -> [usize; 2] {
        if let Some(hw) = self.fixed {
            return hw;
        }
        let size = f64::from(self.config.input_size.unwrap_or(DEPTH_ANYTHING_INPUT_SIZE));
        let m = f64::from(self.config.multiple_of);
        let scale = (size / f64::from(height.max(1))).max(size / f64::from(width.max(1)));
        // Depth Anything's `constrain_to_multiple_of` with a lower bound of `size`.
        let side = |x: f64| {
            let mut y = (x / m).round() * m;
            if y < size {
                y = (x / m).ceil() * m;
            }
            y.max(m) as usize
        };
        [side(f64::from(height) * scale), side(f64::from(width) * scale)]
    }

    fn plan(&mut self, hw: [usize; 2]) -> Result<Plan, PriorError> {
        if let Some(p) = self.plans.get(&hw) {
            return Ok(Arc::clone(p));
        }
        let path = self.path.clone();
        let model_err = |e: TractError| PriorError::Model { path: path.clone(), detail: format!("{e:#}") };
        let plan = self
            .model
            .clone()
            .with_input_fact(0, f32::fact([1, 3, hw[0], hw[1]]).into())
            .map_err(model_err)?
            .into_optimized()
            .map_err(model_err)?
            .into_runnable()
            .map_err(model_err)?;
        self.plans.insert(hw, Arc::clone(&plan));
        Ok(plan)
    }

    /// Runs the network on one image and returns its output resampled (bilinearly) to the
    /// image's `[H, W]`. `what` names the image in errors (e.g. `frame f0 view 1`).
    pub fn predict(&mut self, image: &RgbImage, what: &str) -> Result<Map2, PriorError> {
        let (w, h) = (image.width as usize, image.height as usize);
        if w == 0 || h == 0 || image.data.len() != w * h * 3 {
            return Err(PriorError::config("image", format!("{what}: empty or inconsistent image")));
        }
        let [ih, iw] = self.input_hw(image.width, image.height);
        let input = self.normalised_input(image, [ih, iw]);
        let plan = self.plan([ih, iw])?;
        let shape = vec![1, 3, ih, iw];
        let infer_err =
            |detail: String| PriorError::Inference { path: self.path.clone(), input: shape.clone(), detail };
        let tensor = Tensor::from_shape(&shape, &input).map_err(|e| infer_err(format!("{e:#}")))?;
        let outputs = plan.run(tvec!(tensor.into())).map_err(|e| infer_err(format!("{e:#}")))?;
        let out = outputs.first().ok_or_else(|| infer_err("the model returned no output".into()))?;
        let view = out.to_plain_array_view::<f32>().map_err(|e| infer_err(format!("{e:#}")))?;
        let found = view.shape().to_vec();
        let (oh, ow) = match found.as_slice() {
            [oh, ow] | [1, oh, ow] | [1, 1, oh, ow] if *oh > 0 && *ow > 0 => (*oh, *ow),
            _ => return Err(PriorError::OutputShape { path: self.path.clone(), input: shape, found }),
        };
        let data: Vec<f32> = view.iter().copied().collect();
        if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(PriorError::NonFinite {
                path: self.path.clone(),
                index,
                value,
                what: what.to_string(),
            });
        }
        let map = Map2 { height: oh, width: ow, data };
        Ok(map.resampled(h, w))
    }

    /// The image resampled to `[ih, iw]`, scaled to `[0, 1]` and normalised, as `[3, ih, iw]`
    /// (channel-major) values.
    fn normalised_input(&self, image: &RgbImage, [ih, iw]: [usize; 2]) -> Vec<f32> {
        let (w, h) = (image.width as usize, image.height as usize);
        let mut out = Vec::with_capacity(3 * ih * iw);
        for c in 0..3 {
            let channel = Map2 {
                height: h,
                width: w,
                data: image.data.iter().skip(c).step_by(3).map(|&v| f32::from(v) / 255.0).collect(),
            };
            let (mean, std) = (self.config.mean[c], self.config.std[c]);
            out.extend(channel.resampled(ih, iw).data.into_iter().map(|v| (v - mean) / std));
        }
        out
    }
}
