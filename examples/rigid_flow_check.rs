//! How well the ground truth of the indoor RGB-D sequences agrees with their colour images,
//! and how close the built-in flow comes to the rigid flow that ground truth gives.
//!
//! For training-range targets of 7-Scenes redkitchen (5, 15, ..., 175 of 0-199) and
//! ICL-NUIM livingroom1 (5, 15, ..., 125 of 0-149), each with the pipeline's sources
//! (T = 0.12 m, one per side), the rigid flow is the target's ground-truth depth moved by
//! the recorded poses, kept where the source's own depth agrees within 5% (visible). On
//! those pixels it prints, per sequence and averaged over pairs, the photometric error
//! |I_t(p) - I_s(p + f(p))| (grey levels, bilinear) of the rigid flow and of the built-in
//! flow, on all pixels and on textured ones (central-difference gradient above 30 grey
//! levels per pixel), and the built-in flow's end-point error against the rigid flow, also
//! after a per-pair affine error field is taken out.
//!
//! Run: `cargo run --release --example rigid_flow_check [DATA_ROOT]` (default
//! `../shared/data`).
use std::path::PathBuf;

use flowdepth::bench::flow::score;
use flowdepth::camera::relative_pose;
use flowdepth::eval::datasets::{Sequence, icl_nuim, seven_scenes};
use flowdepth::flow::builtin::{BuiltinFlow, Params, Preset};
use flowdepth::flow::{FlowEstimator, PosePrior};
use flowdepth::grid::{FlowField, Grid, RgbImage};
use flowdepth::select::select_sources;
use flowdepth::synthetic::rigid_flow;
use nalgebra::{Matrix3, Point3, Vector3};

/// Grey level at (x, y), bilinear; `None` outside the image.
fn grey(image: &RgbImage, x: f64, y: f64) -> Option<f64> {
    let (w, h) = (image.width, image.height);
    let (x0, y0) = (x.floor(), y.floor());
    if !(x0 >= 0.0 && y0 >= 0.0 && x0 + 1.0 < w as f64 && y0 + 1.0 < h as f64) {
        return None;
    }
    let (ax, ay, xi, yi) = (x - x0, y - y0, x0 as usize, y0 as usize);
    let g = |xx: usize, yy: usize| image.data[yy * w + xx].iter().map(|&c| f64::from(c)).sum::<f64>() / 3.0;
    Some((1.0 - ay) * ((1.0 - ax) * g(xi, yi) + ax * g(xi + 1, yi)) + ay * ((1.0 - ax) * g(xi, yi + 1) + ax * g(xi + 1, yi + 1)))
}

/// The rigid flow target -> source of the target's depth ([`rigid_flow`]), kept where the
/// source sees the point.
fn visible_rigid_flow(seq: &Sequence, t: usize, s: usize, frames: &[flowdepth::pipeline::Frame]) -> flowdepth::Result<Grid<Option<[f32; 2]>>> {
    let (ft, fs) = (&frames[t], &frames[s]);
    let (w, h) = (ft.image.width, ft.image.height);
    let missing = || flowdepth::Error::invalid("ground truth", "frame has no depth");
    let depth_t = seq.frames[t].ground_truth(w, h)?.ok_or_else(missing)?;
    let depth_s = seq.frames[s].ground_truth(w, h)?.ok_or_else(missing)?;
    let t_ts = relative_pose(&ft.c2w, &fs.c2w);
    let flow = rigid_flow(&depth_t, &ft.intrinsics, &fs.intrinsics, &t_ts);
    let k_inv = ft.intrinsics.inverse_matrix();
    let data = flow
        .data
        .iter()
        .zip(&depth_t.data)
        .enumerate()
        .map(|(i, (&[du, dv], &z))| {
            let (c, r) = ((i % w) as f64, (i / w) as f64);
            let (u, v) = ((c + f64::from(du)).round(), (r + f64::from(dv)).round());
            if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                return None;
            }
            // The point's depth in the source camera, against the source's own depth there.
            let z_in_s = (t_ts * Point3::from(k_inv * Vector3::new(c, r, 1.0) * f64::from(z))).z;
            let z_s = f64::from(depth_s.data[v as usize * w + u as usize]);
            (z_s > 0.0 && (z_s - z_in_s).abs() <= 0.05 * z_in_s).then_some([du, dv])
        })
        .collect();
    Ok(Grid { width: w, height: h, data })
}

/// Mean end-point error of `flow` against `truth` ([`score`]), and after the least-squares
/// affine field a + b x + c y of the difference is taken out.
fn epe(flow: &FlowField, truth: &Grid<Option<[f32; 2]>>) -> flowdepth::Result<(f64, f64)> {
    let w = truth.width;
    let diffs: Vec<(Vector3<f64>, [f64; 2])> = truth
        .data
        .iter()
        .zip(&flow.data)
        .enumerate()
        .filter_map(|(i, (g, e))| g.map(|g| (Vector3::new(1.0, (i % w) as f64 / w as f64, (i / w) as f64 / w as f64), [f64::from(e[0] - g[0]), f64::from(e[1] - g[1])])))
        .collect();
    let mut ata = Matrix3::zeros();
    let (mut atu, mut atv) = (Vector3::zeros(), Vector3::zeros());
    for (x, d) in &diffs {
        ata += x * x.transpose();
        atu += x * d[0];
        atv += x * d[1];
    }
    let inv = ata.try_inverse().unwrap_or_else(Matrix3::zeros);
    let (a, b) = (inv * atu, inv * atv);
    let affine = diffs.iter().map(|(x, d)| (d[0] - a.dot(x)).hypot(d[1] - b.dot(x))).sum::<f64>() / diffs.len().max(1) as f64;
    Ok((score(flow, truth)?.epe, affine))
}

fn main() -> flowdepth::Result<()> {
    let root = std::env::args().nth(1).map(PathBuf::from).unwrap_or_else(|| PathBuf::from("../shared/data"));
    let kitchen = root.join("seven_scenes/redkitchen");
    let icl = root.join("icl_nuim_augmented/livingroom1_clean_micro");
    if !kitchen.is_dir() || !icl.is_dir() {
        println!("7-Scenes / ICL-NUIM not found under {}: skipped", root.display());
        return Ok(());
    }
    let sets = [
        ("7-Scenes redkitchen, targets 5-175 of 0-199", seven_scenes::load(&kitchen, 0..200)?, 5..180),
        ("ICL-NUIM livingroom1, targets 5-125 of 0-149", icl_nuim::load(&icl, &icl.join("trajectory_open3d_estimated.log"), 0..150)?, 5..130),
    ];
    let fill = Params { occlusion_fill: true, ..Preset::Medium.params() };
    let flows = [("medium", BuiltinFlow::new(Preset::Medium)), ("medium + occlusion fill", BuiltinFlow::with_params(fill)?), ("accurate", BuiltinFlow::new(Preset::Accurate))];
    for (name, seq, targets) in &sets {
        let frames = seq.frames.iter().map(|f| f.load()).collect::<flowdepth::Result<Vec<_>>>()?;
        let centres: Vec<Vector3<f64>> = frames.iter().map(|f| f.c2w.translation.vector).collect();
        // Per pair: photometric error (rigid all, built-in all, rigid textured, built-in
        // textured), and per flow (EPE, EPE after the affine field).
        let mut photometric = Vec::new();
        let mut errors = vec![Vec::new(); flows.len()];
        for t in targets.clone().step_by(10) {
            for s in select_sources(&centres, t, 0.12, 1).frames() {
                let (ft, fs) = (&frames[t], &frames[s]);
                let truth = visible_rigid_flow(seq, t, s, &frames)?;
                let prior = PosePrior { k_target: ft.intrinsics, k_source: fs.intrinsics, t_ts: relative_pose(&ft.c2w, &fs.c2w) };
                for (k, (_, estimator)) in flows.iter().enumerate() {
                    let flow = estimator.estimate(&ft.image, &fs.image, Some(&prior))?;
                    errors[k].push(epe(&flow, &truth)?);
                    if k > 0 {
                        continue;
                    }
                    let w = ft.image.width;
                    let mut sums = [(0.0, 0usize); 4];
                    for (i, (g, e)) in truth.data.iter().zip(&flow.data).enumerate() {
                        let Some(g) = g else { continue };
                        let (x, y) = ((i % w) as f64, (i / w) as f64);
                        let (Some(it), Some(gx0), Some(gx1), Some(gy0), Some(gy1)) = (grey(&ft.image, x, y), grey(&ft.image, x - 1.0, y), grey(&ft.image, x + 1.0, y), grey(&ft.image, x, y - 1.0), grey(&ft.image, x, y + 1.0)) else { continue };
                        let (Some(rigid), Some(built_in)) = (grey(&fs.image, x + f64::from(g[0]), y + f64::from(g[1])), grey(&fs.image, x + f64::from(e[0]), y + f64::from(e[1]))) else { continue };
                        let textured = (0.5 * (gx1 - gx0)).hypot(0.5 * (gy1 - gy0)) > 30.0;
                        for (j, err) in [(0, rigid), (1, built_in)] {
                            for slot in [j, j + 2].into_iter().filter(|&slot| slot < 2 || textured) {
                                sums[slot].0 += (err - it).abs();
                                sums[slot].1 += 1;
                            }
                        }
                    }
                    photometric.push(sums.map(|(s, n)| s / n.max(1) as f64));
                }
            }
        }
        let mean = |v: &mut dyn Iterator<Item = f64>, n: usize| v.sum::<f64>() / n.max(1) as f64;
        let n = photometric.len();
        println!("## {name}: {n} pairs\n");
        println!("| photometric error, grey levels | all pixels | textured pixels |\n|---|---|---|");
        for (label, j) in [("rigid flow of the ground truth", 0), ("built-in flow (medium)", 1)] {
            println!("| {label} | {:.2} | {:.2} |", mean(&mut photometric.iter().map(|p| p[j]), n), mean(&mut photometric.iter().map(|p| p[j + 2]), n));
        }
        println!("\n| built-in flow | EPE against the rigid flow, px | after a per-pair affine field |\n|---|---|---|");
        for ((label, _), e) in flows.iter().zip(&errors) {
            println!("| {label} | {:.3} | {:.3} |", mean(&mut e.iter().map(|x| x.0), n), mean(&mut e.iter().map(|x| x.1), n));
        }
        println!();
    }
    Ok(())
}
