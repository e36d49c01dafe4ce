//! The output folder of `flowdepth eval` (and of `eval merge`):
//!
//! ```text
//! metrics.json        config, frame counts, the 9 metrics (metric and median-scaled, plus the
//!                     KITTI-devkit variants and pixel counts), coverage, the curves, the
//!                     best/median/worst frames, timing per stage, and the run record
//! metrics.md          the same as tables
//! per_frame.csv       one row per target (see crate::eval::rows)
//! per_frame.json      the same rows, exact: what `eval merge` reads
//! depth/<id>.npy      float32 H x W predicted depth, metres (0 = none)
//! confidence/<id>.npy float32 H x W confidence in [0, 1]
//! gt/<id>.npy         float32 H x W ground truth as evaluated (registered, metres)
//! panel_{best,median,worst}.png, abs_rel_by_depth.png, error_by_confidence.png
//! report.html         all of it on one self-contained page (pictures as data: URIs)
//! ```

use std::fmt::Write as _;
use std::path::Path;

use plotters::style::RGBColor;
use serde::Serialize;

use super::metrics::{DepthMetrics, MeanMetrics};
use super::plots;
use super::rows::{Aggregate, FrameRow, NINE, Status, aggregate, metric_value, write_rows_csv, write_rows_json};
use super::run::{ConfigRecord, RunRecord};
use crate::error::{Error, Result};
use crate::grid::{Grid, RgbImage, ScalarMap};
use crate::io::image::{encode_png_rgb, read_image};
use crate::io::npy::read_npy_map;

#[derive(Serialize)]
struct MetricsFile<'a> {
    config: &'a ConfigRecord,
    #[serde(flatten)]
    aggregate: &'a Aggregate,
    run: &'a RunRecord,
}

fn write(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::file(path, e))
}

/// Base64 (standard alphabet, padded) for data: URIs.
pub fn base64(bytes: &[u8]) -> String {
    use ::base64::Engine as _;
    ::base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn fmt(v: f64) -> String {
    if v.is_finite() { format!("{v:.4}") } else { "-".into() }
}

/// A picture of the report: its file name, caption and PNG bytes.
struct Picture {
    file: String,
    caption: String,
    png: Vec<u8>,
}

fn load_map(out: &Path, rel: &Option<String>) -> Option<ScalarMap> {
    rel.as_ref().and_then(|r| read_npy_map(out.join(r)).ok())
}

/// The panel of one highlighted frame, from its written NPYs and its image.
fn frame_panel(out: &Path, row: &FrameRow, which: &str, max_depth: f64) -> Result<Option<Picture>> {
    let (Some(pred), Some(conf), Some(gt)) = (load_map(out, &row.files.depth), load_map(out, &row.files.confidence), load_map(out, &row.files.gt)) else {
        return Ok(None);
    };
    let image: RgbImage = read_image(&row.image)
        .ok()
        .filter(|i| i.same_size(&pred))
        .unwrap_or_else(|| Grid::filled(pred.width, pred.height, [200, 200, 200]));
    let m = row.metric.as_ref();
    let heading = format!(
        "{which}: {}  abs_rel {} (median-scaled {})  a1 {}  rmse {} m  coverage {:.1}%",
        row.id,
        fmt(m.map_or(f64::NAN, |m| m.abs_rel)),
        fmt(row.median_scaled.map_or(f64::NAN, |m| m.abs_rel)),
        fmt(m.map_or(f64::NAN, |m| m.a1)),
        fmt(m.map_or(f64::NAN, |m| m.rmse)),
        100.0 * row.coverage
    );
    let img = plots::panel(&heading, &image, &gt, &pred, &conf, max_depth)?;
    Ok(Some(Picture {
        file: format!("panel_{which}.png"),
        caption: format!("{which} frame by metric abs_rel: {}", row.id),
        png: encode_png_rgb(&img).map_err(Error::Internal)?,
    }))
}

/// The cells of one row of the metrics table, markdown and HTML alike: the nine metrics,
/// then the coverage.
fn metric_cells(m: &MeanMetrics, coverage: Option<f64>) -> impl Iterator<Item = String> + '_ {
    NINE.iter().map(|(key, _, _)| fmt(metric_value(&m.mean, key))).chain(std::iter::once(coverage.map_or("-".into(), |c| format!("{:.1}%", 100.0 * c))))
}

fn metrics_table_md(m: &MeanMetrics, label: &str, coverage: Option<f64>) -> String {
    format!("| {label} | {} |", metric_cells(m, coverage).collect::<Vec<_>>().join(" | "))
}

/// The shard and merge part of a report's settings line (empty for a plain run).
fn provenance(run: &RunRecord) -> String {
    let mut s = run.shard.map_or(String::new(), |sh| format!(", shard {}/{}", sh.index, sh.count));
    if !run.merged_from.is_empty() {
        let _ = write!(s, ", merged from {} outputs", run.merged_from.len());
    }
    s
}

/// The run's settings as one sentence; `code` formats the flow and fusion names.
fn settings(record: &ConfigRecord, run: &RunRecord, code: impl Fn(&str) -> String) -> String {
    format!(
        "flow {}, fusion {}, pose refinement {}, pose noise {} deg / {} m, depth cap {} m, crop {}; {} targets{}.",
        code(&record.flow),
        code(&record.fusion),
        if record.options.refine { "on" } else { "off" },
        record.pose_noise[0],
        record.pose_noise[1],
        record.max_depth,
        record.crop,
        record.targets,
        provenance(run),
    )
}

fn markdown(record: &ConfigRecord, run: &RunRecord, agg: &Aggregate) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# flowdepth eval: {} `{}`\n", record.format.as_str(), record.root);
    let _ = writeln!(s, "{}\n", settings(record, run, |t| format!("`{t}`")));
    let f = &agg.frames;
    let _ = writeln!(
        s,
        "Frames: {} rows, {} evaluated, {} without a source, {} without ground truth, {} without prediction, {} failed.\n",
        f.rows, f.ok, f.no_source, f.no_ground_truth, f.no_prediction, f.failed
    );
    match &agg.metrics {
        Some(m) => {
            let _ = write!(s, "| scaling |");
            for (_, label, _) in NINE {
                let _ = write!(s, " {label} |");
            }
            let _ = writeln!(s, " coverage |");
            let _ = writeln!(s, "|---|{}---|", "---|".repeat(NINE.len()));
            let cov = agg.coverage.map(|c| c.mean);
            let _ = writeln!(s, "{}", metrics_table_md(&m.metric, "metric", cov));
            let _ = writeln!(s, "{}", metrics_table_md(&m.median_scaled, "median-scaled", cov));
            let _ = writeln!(
                s,
                "\nMeans over {} images of per-image metrics (pixels: {}). AbsRel, SqRel, RMSE (m), RMSE log, iRMSE (1/m), SILog (no x100), δ: fraction within 1.25^k. Coverage: predicted pixels over ground-truth pixels that count (mean over frames).\n",
                m.metric.images, m.metric.mean.n
            );
            if let Some(sc) = m.median_scaled.mean.scale {
                let _ = writeln!(s, "Mean median scale (gt / pred): {sc:.4}.\n");
            }
        }
        None => {
            let _ = writeln!(s, "No frame was evaluated.\n");
        }
    }
    if !agg.timing_ms.is_empty() {
        let _ = writeln!(s, "Timing per frame, ms:\n\n| stage | mean | median | p90 |\n|---|---|---|---|");
        for (stage, t) in &agg.timing_ms {
            let _ = writeln!(s, "| {stage} | {:.1} | {:.1} | {:.1} |", t.mean, t.median, t.p90);
        }
        let _ = writeln!(s, "\nWall clock {:.1} s, {:.2} frames/s.", run.wall_s, run.frames_per_s);
    }
    s
}

fn html(record: &ConfigRecord, run: &RunRecord, agg: &Aggregate, rows: &[FrameRow], pictures: &[Picture]) -> String {
    let mut s = String::new();
    let title = format!("flowdepth eval: {} {}", record.format.as_str(), record.root);
    let _ = write!(
        s,
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{}</title>
<style>
body {{ font-family: sans-serif; margin: 24px; color: #222; background: #fafafa; }}
table {{ border-collapse: collapse; margin: 8px 0 20px; }}
th, td {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; font-size: 14px; }}
th {{ background: #eee; }} td.l, th.l {{ text-align: left; }}
figure {{ margin: 12px 0 28px; }} figure img {{ max-width: 100%; border: 1px solid #ccc; background: #fff; }}
figcaption {{ font-size: 14px; color: #555; }}
.plots {{ display: flex; flex-wrap: wrap; gap: 16px; }}
tr.failed td {{ background: #fdd; }} tr.skipped td {{ color: #888; }}
</style></head><body>
<h1>{}</h1>
"#,
        html_escape(&title),
        html_escape(&title)
    );
    let _ = writeln!(s, "<p>{}</p>", settings(record, run, |t| format!("<code>{}</code>", html_escape(t))));
    let f = &agg.frames;
    let _ = writeln!(
        s,
        "<p>Frames: {} rows, {} evaluated, {} without a source, {} without ground truth, {} without prediction, {} failed.</p>",
        f.rows, f.ok, f.no_source, f.no_ground_truth, f.no_prediction, f.failed
    );
    if let Some(m) = &agg.metrics {
        s.push_str("<h2>Metrics</h2>\n<table><tr><th class=\"l\">scaling</th>");
        for (_, label, _) in NINE {
            let _ = write!(s, "<th>{label}</th>");
        }
        s.push_str("<th>coverage</th><th>images</th></tr>\n");
        for (label, mm) in [("metric", &m.metric), ("median-scaled", &m.median_scaled)] {
            let _ = write!(s, "<tr><td class=\"l\">{label}</td>");
            for cell in metric_cells(mm, agg.coverage.map(|c| c.mean)) {
                let _ = write!(s, "<td>{cell}</td>");
            }
            let _ = writeln!(s, "<td>{}</td></tr>", mm.images);
        }
        s.push_str("</table>\n<p>Means over images of per-image metrics; metric = the prediction as it is, median-scaled = multiplied by median(gt)/median(pred) per image (the paper's protocol).</p>\n");
    }
    if !pictures.is_empty() {
        s.push_str("<h2>Frames and curves</h2>\n");
    }
    let (panels, curves): (Vec<&Picture>, Vec<&Picture>) = pictures.iter().partition(|p| p.file.starts_with("panel_"));
    let figure = |s: &mut String, p: &Picture| {
        let _ = writeln!(
            s,
            "<figure><img src=\"data:image/png;base64,{}\" alt=\"{}\"><figcaption>{}</figcaption></figure>",
            base64(&p.png),
            html_escape(&p.file),
            html_escape(&p.caption)
        );
    };
    s.push_str("<div class=\"plots\">\n");
    for p in curves {
        figure(&mut s, p);
    }
    s.push_str("</div>\n");
    for p in panels {
        figure(&mut s, p);
    }
    if !agg.timing_ms.is_empty() {
        s.push_str("<h2>Timing per frame (ms)</h2>\n<table><tr><th class=\"l\">stage</th><th>mean</th><th>median</th><th>p90</th><th>total</th></tr>\n");
        for (stage, t) in &agg.timing_ms {
            let _ = writeln!(s, "<tr><td class=\"l\">{stage}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.0}</td></tr>", t.mean, t.median, t.p90, t.total);
        }
        let _ = write!(s, "</table>\n<p>Wall clock {:.1} s, {:.2} frames/s.</p>\n", run.wall_s, run.frames_per_s);
    }
    s.push_str("<h2>Per frame</h2>\n<table><tr><th class=\"l\">frame</th><th class=\"l\">status</th><th class=\"l\">sources</th><th>abs_rel</th><th>abs_rel (median-scaled)</th><th>rmse</th><th>a1</th><th>coverage</th><th>total ms</th></tr>\n");
    for r in rows {
        let class = match r.status {
            Status::Ok => "",
            Status::Failed => " class=\"failed\"",
            _ => " class=\"skipped\"",
        };
        let m = |f: fn(&DepthMetrics) -> f64, v: &Option<DepthMetrics>| v.as_ref().map_or("-".into(), |m| fmt(f(m)));
        let _ = writeln!(
            s,
            "<tr{class}><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.1}%</td><td>{:.0}</td></tr>",
            html_escape(&r.id),
            html_escape(&match &r.message {
                Some(msg) if r.status != Status::Ok => format!("{}: {msg}", r.status.as_str()),
                _ => r.status.as_str().into(),
            }),
            html_escape(&r.sources.join(", ")),
            m(|m| m.abs_rel, &r.metric),
            m(|m| m.abs_rel, &r.median_scaled),
            m(|m| m.rmse, &r.metric),
            m(|m| m.a1, &r.metric),
            100.0 * r.coverage,
            r.timing_ms.total
        );
    }
    s.push_str("</table>\n");
    // Marks each picture with where it was laid out and whether it decoded (used by the
    // page's screenshot test; changes nothing on screen).
    s.push_str(
        "<script>window.addEventListener('load', function () { for (const img of document.images) { const r = img.getBoundingClientRect(); img.dataset.rect = [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height].map(Math.round).join(','); img.dataset.decoded = (img.complete && img.naturalWidth > 0) ? 'yes' : 'no'; } document.body.dataset.ready = 'yes'; });</script>\n</body></html>\n",
    );
    s
}

/// Writes every output of an evaluation of `rows` (sorted by `order`) into `out`; the rows'
/// files are relative to `out`. Returns the path of `metrics.json`.
pub fn write_outputs(out: &Path, record: &ConfigRecord, run: &RunRecord, rows: &[FrameRow]) -> Result<std::path::PathBuf> {
    std::fs::create_dir_all(out).map_err(|e| Error::file(out, e))?;
    let agg = aggregate(rows, record.max_depth);
    write(&out.join("per_frame.json"), write_rows_json(rows)?)?;
    write(&out.join("per_frame.csv"), write_rows_csv(rows))?;
    let mut pictures = Vec::new();
    for h in &agg.highlights {
        if let Some(row) = rows.iter().find(|r| r.order == h.order) && let Some(p) = frame_panel(out, row, h.which, record.max_depth)? {
            pictures.push(p);
        }
    }
    if !agg.abs_rel_by_depth.x.is_empty() {
        let pts: Vec<(f64, f64)> = agg.abs_rel_by_depth.x.iter().copied().zip(agg.abs_rel_by_depth.abs_rel.iter().copied()).collect();
        let img = plots::line_plot("abs_rel by ground-truth depth (metric)", "ground-truth depth (m)", "mean abs_rel", &[("abs_rel", RGBColor(31, 119, 180), pts)])?;
        pictures.push(Picture { file: "abs_rel_by_depth.png".into(), caption: "Mean abs_rel of the pixels in each ground-truth depth bin.".into(), png: encode_png_rgb(&img).map_err(Error::Internal)? });
    }
    let conf = &agg.abs_rel_by_confidence;
    if let Some(&total) = conf.pixels.first() {
        let pts: Vec<(f64, f64)> = conf.pixels.iter().zip(&conf.abs_rel).map(|(&n, &e)| (n as f64 / total as f64, e)).collect();
        let img = plots::line_plot(
            "error by confidence (sparsification)",
            "fraction of pixels kept, most confident first",
            "mean abs_rel of kept pixels",
            &[("abs_rel", RGBColor(214, 39, 40), pts)],
        )?;
        let top = conf.pixels.last().map_or(0.0, |&n| n as f64 / total as f64);
        let saturated = if top > 0.5 { format!(" {:.0}% of the pixels are in the top confidence bin: the curve is flat there.", 100.0 * top) } else { String::new() };
        pictures.push(Picture {
            file: "error_by_confidence.png".into(),
            caption: format!("Keeping only the pixels whose fused confidence is at least a threshold: their mean abs_rel against the fraction kept (a useful confidence falls to the left).{saturated}"),
            png: encode_png_rgb(&img).map_err(Error::Internal)?,
        });
    }
    for p in &pictures {
        write(&out.join(&p.file), &p.png)?;
    }
    write(&out.join("metrics.md"), markdown(record, run, &agg))?;
    write(&out.join("report.html"), html(record, run, &agg, rows, &pictures))?;
    let path = out.join("metrics.json");
    let json = serde_json::to_vec_pretty(&MetricsFile { config: record, aggregate: &agg, run }).map_err(|e| Error::Internal(e.to_string()))?;
    write(&path, json)?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_the_rfc_vectors() {
        for (input, want) in [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("fooba", "Zm9vYmE="), ("foobar", "Zm9vYmFy")] {
            assert_eq!(base64(input.as_bytes()), want);
        }
    }
}
