//! Progress of a long evaluation: an indicatif bar (frames/s, ETA) when stderr is a
//! terminal, plain lines (at most one every 10 s, and the last) when it is a log.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::rows::{FrameRow, Status};

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressMode {
    /// A bar on a terminal, else plain lines.
    #[default]
    Auto,
    Bar,
    Plain,
    None,
}

impl ProgressMode {
    pub fn parse(s: &str) -> Result<Self, String> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| format!("unknown progress mode {s:?}: expected auto, bar, plain or none"))
    }
}

pub struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    total: u64,
    done: u64,
    started: Instant,
    last_line: Instant,
}

const PLAIN_EVERY: Duration = Duration::from_secs(10);

impl Progress {
    pub fn new(total: u64, mode: ProgressMode) -> Self {
        let mode = match mode {
            ProgressMode::Auto if std::io::stderr().is_terminal() => ProgressMode::Bar,
            ProgressMode::Auto => ProgressMode::Plain,
            m => m,
        };
        let bar = (mode == ProgressMode::Bar).then(|| {
            let bar = ProgressBar::new(total);
            // `{fps}`: indicatif's own `{per_sec}` prints four decimals (and `{per_sec:.1}`
            // would be read as a colour).
            let style = ProgressStyle::with_template("eval {bar:30} {pos}/{len} frames  {fps} frames/s  ETA {eta}  {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .with_key("fps", |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.1}", state.per_sec());
                });
            bar.set_style(style);
            bar
        });
        let now = Instant::now();
        if mode == ProgressMode::Plain {
            eprintln!("eval: {total} frames");
        }
        Progress { bar, plain: mode == ProgressMode::Plain, total, done: 0, started: now, last_line: now }
    }

    pub fn frame_done(&mut self, row: &FrameRow) {
        self.done += 1;
        let what = match (&row.status, &row.metric) {
            (Status::Ok, Some(m)) => format!("{} abs_rel {:.3}", row.id, m.abs_rel),
            (status, _) => format!("{} {}", row.id, status.as_str()),
        };
        if let Some(bar) = &self.bar {
            bar.set_message(what);
            bar.inc(1);
        } else if self.plain && (self.last_line.elapsed() >= PLAIN_EVERY || self.done == self.total) {
            self.last_line = Instant::now();
            let elapsed = self.started.elapsed().as_secs_f64();
            let rate = self.done as f64 / elapsed.max(1e-9);
            let eta = (self.total - self.done) as f64 / rate.max(1e-9);
            eprintln!(
                "eval: {}/{} frames ({:.0}%), {rate:.2} frames/s, elapsed {elapsed:.0} s, ETA {eta:.0} s; last {what}",
                self.done,
                self.total,
                100.0 * self.done as f64 / self.total.max(1) as f64
            );
        }
    }

    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
    }
}
