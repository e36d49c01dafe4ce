//! The report's pictures, drawn into RGB buffers with `plotters` (text in DejaVu Sans from
//! the `dejavu` crate through plotters' `ab_glyph` backend: no system fonts are needed):
//! the per-frame panel (target, ground truth, prediction, confidence, error map, each with
//! its colour bar) and the line plots.

use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::error::{Error, Result};
use crate::grid::{Grid, RgbImage, ScalarMap};
use crate::io::viz::depth_to_rgb;

/// Relative error shown at the top of the error map's colour scale.
pub const ERROR_SCALE_MAX: f64 = 0.5;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // DejaVu Sans parses: a failure here would be a broken dependency.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

fn internal(e: impl std::fmt::Display) -> Error {
    Error::Internal(format!("drawing the report: {e}"))
}

/// Draws into a white `width` x `height` RGB buffer with `f`.
fn draw(width: usize, height: usize, base: Option<Vec<u8>>, f: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<()>) -> Result<RgbImage> {
    register_font();
    let mut buf = base.unwrap_or_else(|| vec![255u8; width * height * 3]);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width as u32, height as u32)).into_drawing_area();
        f(&root)?;
        root.present().map_err(internal)?;
    }
    Ok(Grid { width, height, data: buf.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect() })
}

/// Nearest-neighbour resize (for maps, where blending would invent depths).
fn resize_nearest<T: Copy>(map: &Grid<T>, width: usize, height: usize) -> Grid<T> {
    let data = (0..width * height)
        .map(|i| {
            let (r, c) = (i / width, i % width);
            let (sr, sc) = ((r * map.height / height).min(map.height - 1), (c * map.width / width).min(map.width - 1));
            *map.get(sr, sc)
        })
        .collect();
    Grid { width, height, data }
}

/// The `(near, far)` depth range of the colour scale: 2nd and 98th percentiles of the
/// ground truth (else the prediction).
pub fn depth_range(gt: &ScalarMap, pred: &ScalarMap) -> (f32, f32) {
    let valid = |m: &ScalarMap| -> Vec<f32> {
        let mut v: Vec<f32> = m.data.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
        v.sort_by(f32::total_cmp);
        v
    };
    let v = Some(valid(gt)).filter(|v| !v.is_empty()).unwrap_or_else(|| valid(pred));
    if v.is_empty() {
        return (0.5, 10.0);
    }
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    let (near, far) = (at(0.02), at(0.98));
    if far > near * 1.01 { (near, far) } else { (near * 0.9, near * 1.1 + 0.1) }
}

fn colour_of(c: colorous::Color) -> [u8; 3] {
    c.into_array()
}

/// Confidence in [0, 1], viridis.
pub fn confidence_to_rgb(conf: &ScalarMap) -> RgbImage {
    Grid { width: conf.width, height: conf.height, data: conf.data.iter().map(|&c| colour_of(colorous::VIRIDIS.eval_continuous(f64::from(c).clamp(0.0, 1.0)))).collect() }
}

/// |pred - gt| / gt on [0, ERROR_SCALE_MAX] (yellow -> red); black without ground truth,
/// grey where the ground truth has no prediction.
pub fn error_to_rgb(pred: &ScalarMap, gt: &ScalarMap, max_depth: f64) -> RgbImage {
    let data = pred
        .data
        .iter()
        .zip(&gt.data)
        .map(|(&p, &g)| {
            let g = f64::from(g);
            if !(g > 0.0 && g < max_depth) {
                [0, 0, 0]
            } else if !(p > 0.0) {
                [128, 128, 128]
            } else {
                let e = (f64::from(p) - g).abs() / g;
                colour_of(colorous::YELLOW_ORANGE_RED.eval_continuous((e / ERROR_SCALE_MAX).clamp(0.0, 1.0)))
            }
        })
        .collect();
    Grid { width: pred.width, height: pred.height, data }
}

/// A colour bar: `colour(t)` for t in [0, 1] left to right, with tick labels.
struct Bar {
    colour: Box<dyn Fn(f64) -> [u8; 3]>,
    ticks: Vec<(f64, String)>,
}

fn depth_bar(near: f32, far: f32) -> Bar {
    let (lo, hi) = (1.0 / f64::from(far), 1.0 / f64::from(near));
    let depth_at = move |t: f64| 1.0 / (lo + t * (hi - lo));
    // Far (left) to near (right), linear in inverse depth; colours exactly as depth_to_rgb
    // gives them for the same range.
    let colour = move |t: f64| {
        let d = Grid { width: 1, height: 1, data: vec![depth_at(t) as f32] };
        depth_to_rgb(&d, Some((near, far))).data[0]
    };
    let ticks = (0..5).map(|k| k as f64 / 4.0).map(|t| (t, format!("{:.2} m", depth_at(t)))).collect();
    Bar { colour: Box::new(colour), ticks }
}

/// One picture of the panel with its title and bar.
struct Tile {
    title: String,
    image: RgbImage,
    bar: Option<Bar>,
}

const TITLE_H: usize = 30;
const BAR_H: usize = 16;
const BAR_LABELS_H: usize = 26;
const PAD: usize = 16;
const HEADER_H: usize = 40;

/// The panel of one frame: target image, ground truth and prediction (one depth scale),
/// confidence and relative error, each with a colour bar; `heading` above.
pub fn panel(heading: &str, image: &RgbImage, gt: &ScalarMap, pred: &ScalarMap, conf: &ScalarMap, max_depth: f64) -> Result<RgbImage> {
    let tile_w = 560usize.min(image.width.max(1));
    let tile_h = (image.height * tile_w / image.width.max(1)).max(1);
    let (near, far) = depth_range(gt, pred);
    let shrink_rgb =
        |img: &RgbImage| if (img.width, img.height) == (tile_w, tile_h) { img.clone() } else { super::datasets::resize_rgb(img, tile_w, tile_h) };
    let small = |m: &ScalarMap| resize_nearest(m, tile_w, tile_h);
    let tiles = [
        Tile { title: "target image".into(), image: shrink_rgb(image), bar: None },
        Tile { title: "ground truth depth".into(), image: depth_to_rgb(&small(gt), Some((near, far))), bar: Some(depth_bar(near, far)) },
        Tile { title: "predicted depth".into(), image: depth_to_rgb(&small(pred), Some((near, far))), bar: Some(depth_bar(near, far)) },
        Tile {
            title: "confidence".into(),
            image: confidence_to_rgb(&small(conf)),
            bar: Some(Bar {
                colour: Box::new(|t| colour_of(colorous::VIRIDIS.eval_continuous(t))),
                ticks: (0..5).map(|k| (k as f64 / 4.0, format!("{:.2}", k as f64 / 4.0))).collect(),
            }),
        },
        Tile {
            title: "abs. relative error (black: no ground truth, grey: no prediction)".into(),
            image: error_to_rgb(&small(pred), &small(gt), max_depth),
            bar: Some(Bar {
                colour: Box::new(|t| colour_of(colorous::YELLOW_ORANGE_RED.eval_continuous(t))),
                ticks: (0..5).map(|k| (k as f64 / 4.0, format!("{}{:.3}", if k == 4 { ">=" } else { "" }, ERROR_SCALE_MAX * k as f64 / 4.0))).collect(),
            }),
        },
    ];
    let cols = 3;
    let cell_w = tile_w + PAD;
    let cell_h = TITLE_H + tile_h + BAR_H + BAR_LABELS_H + PAD;
    let width = PAD + cols * cell_w;
    let height = HEADER_H + 2 * cell_h;
    let mut buf = vec![255u8; width * height * 3];
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        let i = (y * width + x) * 3;
        buf[i..i + 3].copy_from_slice(&c);
    };
    let origin = |k: usize| (PAD + (k % cols) * cell_w, HEADER_H + (k / cols) * cell_h);
    for (k, tile) in tiles.iter().enumerate() {
        let (x0, y0) = origin(k);
        for (i, &c) in tile.image.data.iter().enumerate() {
            put(x0 + i % tile_w, y0 + TITLE_H + i / tile_w, c);
        }
        if let Some(bar) = &tile.bar {
            let by = y0 + TITLE_H + tile_h + 4;
            for x in 0..tile_w {
                let c = (bar.colour)(x as f64 / (tile_w - 1).max(1) as f64);
                for y in 0..BAR_H - 4 {
                    put(x0 + x, by + y, c);
                }
            }
        }
    }
    draw(width, height, Some(buf), |root| {
        let text = |s: &str, x: usize, y: usize, size: u32| {
            root.draw(&Text::new(s.to_owned(), (x as i32, y as i32), ("sans-serif", size).into_font().color(&BLACK))).map_err(internal)
        };
        text(heading, PAD, 10, 22)?;
        for (k, tile) in tiles.iter().enumerate() {
            let (x0, y0) = origin(k);
            text(&tile.title, x0, y0 + 6, 17)?;
            if let Some(bar) = &tile.bar {
                let by = y0 + TITLE_H + tile_h + BAR_H + 2;
                for (t, label) in &bar.ticks {
                    let x = x0 + (t * (tile_w - 1) as f64) as usize;
                    root.draw(&PathElement::new(vec![(x as i32, (by - 4) as i32), (x as i32, by as i32)], BLACK)).map_err(internal)?;
                    let shift = (label.len() * 7 / 2).min(x - x0);
                    let x = (x - shift).min(x0 + tile_w - label.len() * 8);
                    text(label, x, by + 2, 14)?;
                }
            }
        }
        Ok(())
    })
}

/// One series of a [`line_plot`]: name, colour and points.
pub type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

/// A line plot with points: `series` of (name, colour, points).
pub fn line_plot(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<RgbImage> {
    let (width, height) = (820usize, 480usize);
    let all: Vec<(f64, f64)> = series.iter().flat_map(|s| s.2.iter().copied()).filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    let (x0, x1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let y1 = all.iter().fold(0.0f64, |a, p| a.max(p.1));
    let (x0, x1) = if all.is_empty() { (0.0, 1.0) } else if x1 > x0 { (x0.min(0.0), x1 * 1.02) } else { (x0 - 0.5, x0 + 0.5) };
    let y1 = if y1 > 0.0 { y1 * 1.1 } else { 1.0 };
    draw(width, height, None, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, 0.0..y1)
            .map_err(internal)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .light_line_style(RGBColor(238, 238, 238))
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .draw()
            .map_err(internal)?;
        for (name, colour, points) in series {
            let colour = *colour;
            chart
                .draw_series(LineSeries::new(points.iter().copied(), colour.stroke_width(2)))
                .map_err(internal)?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(internal)?;
        }
        if series.len() > 1 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(internal)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_draw_text_without_system_fonts() {
        let img = line_plot("title", "x", "y", &[("a", BLUE, vec![(0.0, 1.0), (1.0, 2.0)])]).unwrap();
        assert_eq!((img.width, img.height), (820, 480));
        // Some pixels are dark (axes, text) and most are white.
        let dark = img.data.iter().filter(|p| p.iter().all(|&v| v < 80)).count();
        assert!(dark > 500, "{dark}");
    }

    #[test]
    fn the_depth_bar_uses_the_colours_of_the_maps() {
        let bar = depth_bar(1.0, 4.0);
        let near = depth_to_rgb(&Grid { width: 1, height: 1, data: vec![1.0] }, Some((1.0, 4.0))).data[0];
        let far = depth_to_rgb(&Grid { width: 1, height: 1, data: vec![4.0] }, Some((1.0, 4.0))).data[0];
        assert_eq!((bar.colour)(1.0), near);
        assert_eq!((bar.colour)(0.0), far);
        assert_eq!(bar.ticks[0].1, "4.00 m");
    }
}
