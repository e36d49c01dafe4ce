//! `flowdepth eval merge DIR... --out DIR`: one report from shard outputs. The metrics are
//! recomputed from the shards' per-frame rows (`per_frame.json`, exact), in the order of
//! the whole selection, so the merged `metrics.json` equals that of one run over all
//! targets (except the `run` record and the timings, which are measurements). The shards
//! must come from the same configuration and, when they are shards, be all of them.

use std::collections::BTreeSet;
use std::path::{Component, Path, PathBuf};

use super::report::write_outputs;
use super::rows::{FrameRow, read_rows_json};
use super::run::{ConfigRecord, RunRecord};
use crate::error::{Error, Result};

/// The output folders named: a folder with a `metrics.json` is one; a folder without one
/// stands for its sub-folders that have one (e.g. the PVC folder the shards wrote into).
pub fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut dirs = Vec::new();
    for dir in inputs {
        if dir.join("metrics.json").is_file() {
            dirs.push(dir.clone());
            continue;
        }
        let mut subs: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| Error::file(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("metrics.json").is_file())
            .collect();
        if subs.is_empty() {
            return Err(Error::file(dir, "no metrics.json here or in its sub-folders: not an eval output"));
        }
        subs.sort();
        dirs.extend(subs);
    }
    Ok(dirs)
}

/// `target` relative to the folder `base` (both made absolute; `..` where needed).
pub fn relative_to(base: &Path, target: &Path) -> PathBuf {
    let abs = |p: &Path| p.canonicalize().or_else(|_| std::path::absolute(p)).unwrap_or_else(|_| p.to_path_buf());
    let (base, target) = (abs(base), abs(target));
    let (b, t): (Vec<Component>, Vec<Component>) = (base.components().collect(), target.components().collect());
    let common = b.iter().zip(&t).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return target;
    }
    let mut rel = PathBuf::new();
    for _ in common..b.len() {
        rel.push("..");
    }
    for c in &t[common..] {
        rel.push(c.as_os_str());
    }
    rel
}

fn read_part(dir: &Path) -> Result<(ConfigRecord, RunRecord, Vec<FrameRow>)> {
    let path = dir.join("metrics.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::file(&path, e))?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| Error::file(&path, format!("not JSON: {e}")))?;
    let config: ConfigRecord = serde_json::from_value(v["config"].clone()).map_err(|e| Error::file(&path, format!("config: {e}")))?;
    let run: RunRecord = serde_json::from_value(v["run"].clone()).map_err(|e| Error::file(&path, format!("run: {e}")))?;
    let rows = read_rows_json(&dir.join("per_frame.json"))?;
    Ok((config, run, rows))
}

/// Merges the outputs in `inputs` (see [`expand_inputs`]) into `out`; returns the merged
/// `metrics.json`'s path.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<PathBuf> {
    let dirs = expand_inputs(inputs)?;
    std::fs::create_dir_all(out).map_err(|e| Error::file(out, e))?;
    let mut config: Option<ConfigRecord> = None;
    let mut shards = BTreeSet::new();
    let mut shard_count = None;
    let mut rows: Vec<FrameRow> = Vec::new();
    let mut wall_s = 0.0;
    for dir in &dirs {
        let (c, run, part) = read_part(dir)?;
        match &config {
            None => config = Some(c),
            Some(first) if *first != c => {
                return Err(Error::file(dir.join("metrics.json"), format!("its configuration differs from that of {}: they are not shards of one evaluation", dirs[0].display())));
            }
            Some(_) => {}
        }
        match (run.shard, shard_count) {
            (Some(s), None) if shards.is_empty() => shard_count = Some(s.count),
            (Some(s), Some(n)) if s.count == n => {}
            (None, None) if shards.is_empty() => {}
            _ => return Err(Error::file(dir.join("metrics.json"), "mixes shards of different counts, or shards with unsharded outputs")),
        }
        if let Some(s) = run.shard && !shards.insert(s.index) {
            return Err(Error::file(dir.join("metrics.json"), format!("shard {}/{} is given twice", s.index, s.count)));
        }
        wall_s += run.wall_s;
        for mut row in part {
            for f in [&mut row.files.depth, &mut row.files.confidence, &mut row.files.gt].into_iter().flatten() {
                *f = relative_to(out, &dir.join(&*f)).to_string_lossy().into_owned();
            }
            rows.push(row);
        }
    }
    let config = config.ok_or_else(|| Error::invalid("DIR", "nothing to merge"))?;
    if let Some(n) = shard_count {
        let missing: Vec<String> = (0..n).filter(|i| !shards.contains(i)).map(|i| format!("{i}/{n}")).collect();
        if !missing.is_empty() {
            return Err(Error::invalid("DIR", format!("shards {} are missing", missing.join(", "))));
        }
    }
    rows.sort_by_key(|r| r.order);
    if let Some(w) = rows.windows(2).find(|w| w[0].order == w[1].order) {
        return Err(Error::invalid("DIR", format!("frame {} is in more than one output", w[0].id)));
    }
    let run = RunRecord {
        version: env!("CARGO_PKG_VERSION").into(),
        shard: None,
        merged_from: dirs.iter().map(|d| std::path::absolute(d).unwrap_or_else(|_| d.clone()).to_string_lossy().into_owned()).collect(),
        wall_s,
        frames_per_s: rows.len() as f64 / wall_s.max(1e-9),
    };
    write_outputs(out, &config, &run, &rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_climb_out_of_the_base() {
        assert_eq!(relative_to(Path::new("/a/b/merged"), Path::new("/a/b/shards/s0/depth/x.npy")), PathBuf::from("../shards/s0/depth/x.npy"));
        assert_eq!(relative_to(Path::new("/a"), Path::new("/a/x")), PathBuf::from("x"));
    }
}
