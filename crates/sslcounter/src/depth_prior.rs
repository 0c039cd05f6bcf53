//! `sslcounter depth-prior`: writes a prior set for a dataset directory, from a monocular depth
//! network in an ONNX file (run on the CPU) or from the calibration alone (`--geometric`), and
//! makes it the dataset's active prior set.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use sslcounter_data::{DepthPriorKind, PriorEncoding, PriorResolution, PriorSetManifest};
use sslcounter_prior::{
    count_views, write_geometric_priors, write_network_priors, DepthNet, DepthNetConfig, PriorSetSpec,
    DEPTH_ANYTHING_MULTIPLE, IMAGENET_MEAN, IMAGENET_STD,
};

/// What a network's output means (Depth Anything: relative disparity).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum KindArg {
    /// Inverse depth up to scale and shift (Depth Anything V1/V2).
    RelativeDisparity,
    /// Depth up to scale and shift.
    RelativeDepth,
    /// Metric depth along the ray, metres.
    MetricDepth,
}

impl From<KindArg> for DepthPriorKind {
    fn from(k: KindArg) -> Self {
        match k {
            KindArg::RelativeDisparity => DepthPriorKind::RelativeDisparity,
            KindArg::RelativeDepth => DepthPriorKind::RelativeDepth,
            KindArg::MetricDepth => DepthPriorKind::MetricDepth,
        }
    }
}

/// How the prior files store values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EncodingArg {
    /// `.npy` float32.
    Npy,
    /// 16-bit greyscale PNG with the scale of `--png-scale`.
    Png16,
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("provider").required(true).args(["model", "geometric"])))]
pub struct DepthPriorArgs {
    /// The dataset directory (in the on-disk format). The priors go to DIR/priors/NAME/.
    #[arg(long)]
    data: PathBuf,
    /// A monocular depth network in ONNX: input [1, 3, H, W] float32 (normalised RGB), output
    /// [1, H, W] or [1, 1, H, W] (e.g. a Depth Anything V2 export).
    #[arg(long, value_name = "FILE.onnx")]
    model: Option<PathBuf>,
    /// Write the geometric prior instead: the metric depth at which each pixel's ray meets the
    /// ground plane z = 0, capped at the scene box (needs only the calibration).
    #[arg(long)]
    geometric: bool,
    /// Network input size: the shorter image side is resized to it (rounded to multiples of
    /// --multiple-of) [default: 518, or the model's fixed size].
    #[arg(long)]
    input_size: Option<u32>,
    /// Free input sizes are rounded to multiples of this (Depth Anything's patch size).
    #[arg(long, default_value_t = DEPTH_ANYTHING_MULTIPLE)]
    multiple_of: u32,
    /// Per-channel mean of the [0, 1] RGB image (ImageNet's by default).
    #[arg(long, value_name = "R,G,B", value_delimiter = ',', default_values_t = IMAGENET_MEAN)]
    mean: Vec<f32>,
    /// Per-channel standard deviation (ImageNet's by default).
    #[arg(long, value_name = "R,G,B", value_delimiter = ',', default_values_t = IMAGENET_STD)]
    std: Vec<f32>,
    /// What the network's output means.
    #[arg(long, value_enum, default_value = "relative-disparity")]
    kind: KindArg,
    /// Name of the prior set [default: the model file's stem, or "geometric"].
    #[arg(long)]
    name: Option<String>,
    /// File encoding.
    #[arg(long, value_enum, default_value = "npy")]
    encoding: EncodingArg,
    /// Value per PNG unit for metric priors with --encoding png16 (metres; relative priors are
    /// normalised to the PNG's range instead).
    #[arg(long, default_value_t = 0.001)]
    png_scale: f64,
    /// Write the files but do not make them the dataset's active prior set.
    #[arg(long)]
    no_activate: bool,
}

/// Runs the subcommand.
pub fn run(a: DepthPriorArgs) -> Result<()> {
    let three = |v: &[f32], name: &str| -> Result<[f32; 3]> {
        match v {
            [r, g, b] => Ok([*r, *g, *b]),
            _ => bail!("--{name} needs three values (R,G,B), got {}", v.len()),
        }
    };
    let (kind, default_name) = match (&a.model, a.geometric) {
        (Some(m), false) => (
            DepthPriorKind::from(a.kind),
            m.file_stem().map_or("network".into(), |s| s.to_string_lossy().into_owned()),
        ),
        (None, true) => (DepthPriorKind::MetricDepth, "geometric".to_string()),
        _ => bail!("give exactly one of --model FILE.onnx and --geometric"),
    };
    let name: String = a.name.clone().unwrap_or_else(|| {
        default_name
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_') { c } else { '_' })
            .collect()
    });
    let (encoding, scale) = match a.encoding {
        EncodingArg::Npy => (PriorEncoding::Npy, 1.0),
        EncodingArg::Png16 if kind.is_metric() => (PriorEncoding::Png16, a.png_scale),
        EncodingArg::Png16 => (PriorEncoding::Png16, 1.0 / 65535.0),
    };
    let source = match &a.model {
        Some(m) => format!("sslcounter depth-prior --model {}", m.display()),
        None => "sslcounter depth-prior --geometric".to_string(),
    };
    let spec = PriorSetSpec {
        name,
        manifest: PriorSetManifest {
            encoding,
            scale,
            resolution: PriorResolution::Image,
            ..PriorSetManifest::npy(kind, source)
        },
        activate: !a.no_activate,
    };
    let views = count_views(&a.data).with_context(|| format!("reading dataset {}", a.data.display()))?;
    // The training progress bar, counting views.
    let bar =
        crate::train::progress_bar(views, if a.geometric { "geometric prior" } else { "depth network" });
    let set = match &a.model {
        Some(model) => {
            let config = DepthNetConfig {
                input_size: a.input_size,
                multiple_of: a.multiple_of,
                mean: three(&a.mean, "mean")?,
                std: three(&a.std, "std")?,
            };
            let mut net = DepthNet::load(model, config)?;
            write_network_priors(&a.data, &mut net, &spec, &mut || bar.inc(1))?
        }
        None => write_geometric_priors(&a.data, &spec, &mut || bar.inc(1))?,
    };
    bar.finish();
    println!(
        "wrote {views} {kind} priors to {}{}",
        set.dir().display(),
        if spec.activate { " (now the dataset's active prior set)" } else { "" }
    );
    Ok(())
}
