//! Figures as PNG files: colour-mapped maps, titled panel strips (the paper's qualitative
//! figures) and loss curves.
//!
//! Everything is drawn into plain RGB buffers with `plotters` (text through `ab_glyph` with an
//! embedded DejaVu Sans, so no system font library is needed) and encoded with `image`. Files are
//! written atomically (temporary file, then rename).

use std::path::Path;
use std::sync::Once;

use image::{imageops, Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use crate::error::TrainError;
use crate::run_dir::write_atomic;
use crate::trainer::StepLog;

/// The font family every figure uses.
const FONT: &str = "sans-serif";
/// Height of the title bar above each panel, pixels.
const TITLE_BAR: u32 = 22;
/// Gap between panels, pixels.
const GAP: u32 = 6;

static FONT_INIT: Once = Once::new();

fn register_font() {
    FONT_INIT.call_once(|| {
        // DejaVu Sans is a valid TrueType font; a failure here would only lose the text.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

/// One titled panel of a figure.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title drawn above the panel.
    pub title: String,
    /// The panel's pixels.
    pub image: RgbImage,
}

impl Panel {
    /// A panel from a title and an image.
    pub fn new(title: impl Into<String>, image: RgbImage) -> Self {
        Self { title: title.into(), image }
    }
}

/// Colour-maps a row-major `[height, width]` map with viridis. `range` fixes the values mapped
/// to the ends of the colour scale (default: the map's finite minimum and maximum); non-finite
/// values are drawn black.
pub fn heatmap(
    values: &[f32],
    width: usize,
    height: usize,
    range: Option<(f32, f32)>,
) -> Result<RgbImage, TrainError> {
    if values.len() != width * height || width == 0 || height == 0 {
        return Err(TrainError::config(
            "heatmap",
            format!("{} values for a {width} x {height} map", values.len()),
        ));
    }
    let (lo, hi) = range.unwrap_or_else(|| finite_range(values));
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut img = RgbImage::new(width as u32, height as u32);
    for (i, v) in values.iter().enumerate() {
        let colour = if v.is_finite() {
            let c = ViridisRGB.get_color(((v - lo) / span).clamp(0.0, 1.0));
            Rgb([c.0, c.1, c.2])
        } else {
            Rgb([0, 0, 0])
        };
        img.put_pixel((i % width) as u32, (i / width) as u32, colour);
    }
    Ok(img)
}

/// The finite minimum and maximum of `values` (`(0, 1)` when there is none).
pub fn finite_range(values: &[f32]) -> (f32, f32) {
    let (lo, hi) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    if lo.is_finite() {
        (lo, hi)
    } else {
        (0.0, 1.0)
    }
}

/// An RGB image from row-major `[height, width, 3]` floats in `[0, 1]` (clamped).
pub fn rgb_image(values: &[f32], width: usize, height: usize) -> Result<RgbImage, TrainError> {
    if values.len() != width * height * 3 || width == 0 || height == 0 {
        return Err(TrainError::config(
            "rgb image",
            format!("{} values for a {width} x {height} x 3 image", values.len()),
        ));
    }
    let bytes = values
        .iter()
        .map(|v| if v.is_finite() { (v.clamp(0.0, 1.0) * 255.0).round() as u8 } else { 0 })
        .collect();
    RgbImage::from_raw(width as u32, height as u32, bytes)
        .ok_or_else(|| TrainError::config("rgb image", "buffer size mismatch"))
}

/// Scales `img` so that its height is `height` (nearest neighbour, so that map cells stay
/// visible as cells).
pub fn scale_to_height(img: &RgbImage, height: u32) -> RgbImage {
    if img.height() == height || img.height() == 0 {
        return img.clone();
    }
    let width = ((u64::from(img.width()) * u64::from(height)) / u64::from(img.height())).max(1) as u32;
    imageops::resize(img, width, height, imageops::FilterType::Nearest)
}

/// Lays `panels` side by side on a white background, each scaled to the height of the tallest
/// (at least `min_height`), with its title above it.
pub fn panel_strip(panels: &[Panel], min_height: u32) -> Result<RgbImage, TrainError> {
    if panels.is_empty() {
        return Err(TrainError::config("figure", "no panels to draw"));
    }
    let height = panels.iter().map(|p| p.image.height()).max().unwrap_or(1).max(min_height);
    let scaled: Vec<RgbImage> = panels.iter().map(|p| scale_to_height(&p.image, height)).collect();
    // Each panel is at least as wide as its title needs.
    let widths: Vec<u32> =
        scaled.iter().zip(panels).map(|(s, p)| s.width().max(7 * p.title.len() as u32 + 8)).collect();
    let total_w = widths.iter().sum::<u32>() + GAP * (panels.len() as u32 + 1);
    let total_h = height + TITLE_BAR + 2 * GAP;
    let mut canvas = RgbImage::from_pixel(total_w, total_h, Rgb([255, 255, 255]));
    let mut x = GAP;
    let mut title_x = Vec::with_capacity(panels.len());
    for (img, w) in scaled.iter().zip(&widths) {
        imageops::replace(&mut canvas, img, i64::from(x + (w - img.width()) / 2), i64::from(GAP + TITLE_BAR));
        title_x.push(x);
        x += w + GAP;
    }
    register_font();
    let (w, h) = canvas.dimensions();
    let mut buf = canvas.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let style = (FONT, 14).into_font().color(&BLACK);
        for (p, x) in panels.iter().zip(&title_x) {
            root.draw(&Text::new(p.title.clone(), (*x as i32 + 2, GAP as i32 + 2), style.clone()))
                .map_err(|e| TrainError::config("figure", e.to_string()))?;
        }
        root.present().map_err(|e| TrainError::config("figure", e.to_string()))?;
    }
    RgbImage::from_raw(w, h, buf).ok_or_else(|| TrainError::config("figure", "buffer size mismatch"))
}

/// Encodes `img` as PNG and writes it atomically to `path`.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<(), TrainError> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| TrainError::Figure { path: path.to_path_buf(), detail: e.to_string() })?;
    write_atomic(path, &bytes)
}

/// Draws the training loss curves of `logs` (total and every weighted term, each smoothed by an
/// exponential moving average over the steps where it ran, on a log scale) into a PNG.
pub fn loss_curve_png(logs: &[StepLog], path: &Path) -> Result<(), TrainError> {
    let fig = |detail: String| TrainError::Figure { path: path.to_path_buf(), detail };
    if logs.is_empty() {
        return Err(fig("no logged steps to plot".into()));
    }
    let mut names: Vec<String> = vec!["total".into()];
    for log in logs {
        for (n, _) in &log.terms {
            if !names.contains(n) {
                names.push(n.clone());
            }
        }
    }
    let series: Vec<(String, Vec<(f64, f64)>)> = names
        .iter()
        .map(|name| {
            let raw = logs.iter().filter_map(|l| {
                let v = if name == "total" {
                    Some(l.loss)
                } else {
                    l.terms.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
                };
                v.filter(|v| v.is_finite() && *v > 0.0).map(|v| (l.step as f64, v))
            });
            (name.clone(), ema(raw, 0.1))
        })
        .filter(|(_, pts)| !pts.is_empty())
        .collect();
    let all = series.iter().flat_map(|(_, p)| p.iter().map(|(_, v)| *v));
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return Err(fig("no positive finite loss to plot".into()));
    }
    let last = logs.iter().map(|l| l.step).max().unwrap_or(1).max(2) as f64;
    register_font();
    let (w, h) = (800u32, 480u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let mut chart = ChartBuilder::on(&root)
            .caption("training loss (EMA 0.1, log scale)", (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(1.0..last, ((lo * 0.8)..(hi * 1.25)).log_scale())
            .map_err(|e| fig(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("weighted loss")
            .label_style((FONT, 12))
            .draw()
            .map_err(|e| fig(e.to_string()))?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let width = if name == "total" { 3 } else { 2 };
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(width)))
                .map_err(|e| fig(e.to_string()))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(3)));
            // Markers too: a term logged at few steps (or once) is still visible.
            if pts.len() < 60 {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                    .map_err(|e| fig(e.to_string()))?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 12))
            .draw()
            .map_err(|e| fig(e.to_string()))?;
        root.present().map_err(|e| fig(e.to_string()))?;
    }
    let img = RgbImage::from_raw(w, h, buf).ok_or_else(|| fig("buffer size mismatch".into()))?;
    save_png(&img, path)
}

/// Exponential moving average of `(x, y)` points with weight `alpha` on the newest.
fn ema(points: impl Iterator<Item = (f64, f64)>, alpha: f64) -> Vec<(f64, f64)> {
    let mut state: Option<f64> = None;
    points
        .map(|(x, y)| {
            let s = state.map_or(y, |s| (1.0 - alpha) * s + alpha * y);
            state = Some(s);
            (x, s)
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::trainer::PoolKind;

    #[test]
    fn heatmap_spans_the_colour_scale() {
        let img = heatmap(&[0.0, 1.0, 2.0, f32::NAN], 2, 2, None).unwrap();
        let lowest = ViridisRGB.get_color(0.0f32);
        let highest = ViridisRGB.get_color(1.0f32);
        assert_eq!(img.get_pixel(0, 0).0, [lowest.0, lowest.1, lowest.2]);
        assert_eq!(img.get_pixel(0, 1).0, [highest.0, highest.1, highest.2]);
        assert_eq!(img.get_pixel(1, 1).0, [0, 0, 0]);
        assert!(heatmap(&[0.0; 3], 2, 2, None).is_err());
    }

    #[test]
    fn panel_strip_draws_titles_and_keeps_panels() {
        let red = RgbImage::from_pixel(10, 5, Rgb([255, 0, 0]));
        let blue = RgbImage::from_pixel(4, 10, Rgb([0, 0, 255]));
        let strip = panel_strip(&[Panel::new("reference", red), Panel::new("depth", blue)], 40).unwrap();
        assert_eq!(strip.height(), 40 + TITLE_BAR + 2 * GAP);
        // Both panels appear, scaled to the common height.
        let reds = strip.pixels().filter(|p| p.0 == [255, 0, 0]).count();
        let blues = strip.pixels().filter(|p| p.0 == [0, 0, 255]).count();
        assert_eq!(reds, 80 * 40);
        assert_eq!(blues, 16 * 40);
        // The title bar holds dark text pixels.
        let dark_in_title = (0..strip.width())
            .flat_map(|x| (0..TITLE_BAR + GAP).map(move |y| (x, y)))
            .filter(|&(x, y)| strip.get_pixel(x, y).0.iter().all(|c| *c < 100))
            .count();
        assert!(dark_in_title > 20, "titles drew {dark_in_title} dark pixels");
    }

    #[test]
    fn loss_curve_writes_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let logs: Vec<StepLog> = (1..=20)
            .map(|s| StepLog {
                step: s,
                lr: 1e-3,
                loss: 1.0 / s as f64,
                terms: vec![("image_density".into(), 0.6 / s as f64), ("ssl_depth".into(), 0.4 / s as f64)],
                kind: PoolKind::Labeled,
                density_scales: Vec::new(),
            })
            .collect();
        let path = dir.path().join("loss.png");
        loss_curve_png(&logs, &path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (800, 480));
        let coloured = img.pixels().filter(|p| p.0[0] != p.0[1] || p.0[1] != p.0[2]).count();
        assert!(coloured > 500, "only {coloured} coloured pixels");
        assert!(loss_curve_png(&[], &path).is_err());
    }
}
