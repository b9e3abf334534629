//! Run logs: `metrics.csv` (long format), TensorBoard event files, and a marl-eval JSON of evaluations; plus
//! the progress line.
//!
//! Scalar names follow cleanrl (see [`names`]). A run directory holds:
//! - `metrics.csv`: header `step,name,value,wall_time`, one row per scalar;
//! - `events.out.tfevents.*`: the same scalars for TensorBoard;
//! - `marl_eval.json`: every evaluation in InstaDeep marl-eval's raw format,
//!   `{env_name: {task_name: {algo_name: {run_seed: {"step_<k>": {"step_count": int, "return": [per episode],
//!   "win_rate": [one value]}, ..., "absolute_metrics": {"return": [...], "win_rate": [one value]}}}}}}`
//!   where `env_name` = `env.family`, `task_name` = `env.map`, `algo_name` = `algo`, `run_seed` = the seed as a
//!   string, `k` counts evaluations from 0, and `absolute_metrics` (written by [`Logger::absolute_metrics`])
//!   holds the final policy's evaluation over (typically 10x) more episodes.
//!
//! [`Logger::resume`] reopens a run at a step: CSV rows, TensorBoard events and evaluations after that step are
//! dropped (they will be produced again), so logs never hold a step twice.

use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{json, Map, Value};

use crate::train::tensorboard::EventWriter;

/// cleanrl-style scalar names used by the trainer.
pub mod names {
    pub const WIN_RATE: &str = "charts/win_rate";
    pub const EPISODIC_RETURN: &str = "charts/episodic_return";
    pub const EPISODIC_LENGTH: &str = "charts/episodic_length";
    pub const EVAL_RETURN: &str = "charts/eval_return";
    pub const TRAIN_WIN_RATE: &str = "charts/train_win_rate";
    pub const SPS: &str = "charts/SPS";
    pub const TOKENIZER_RECON: &str = "losses/tokenizer_recon";
    pub const TOKENIZER_COMMIT: &str = "losses/tokenizer_commitment";
    pub const CODEBOOK_PERPLEXITY: &str = "charts/codebook_perplexity";
    pub const WM_OBS: &str = "losses/world_model_obs";
    pub const WM_REWARD: &str = "losses/world_model_reward";
    pub const WM_DISCOUNT: &str = "losses/world_model_discount";
    pub const WM_AVAIL: &str = "losses/world_model_avail";
    pub const WM_TOTAL: &str = "losses/world_model_total";
    pub const POLICY_LOSS: &str = "losses/policy_loss";
    pub const VALUE_LOSS: &str = "losses/value_loss";
    pub const ENTROPY: &str = "losses/entropy";
    pub const APPROX_KL: &str = "losses/approx_kl";
    pub const CLIPFRAC: &str = "losses/clipfrac";
    pub const IMAGINED_RETURN: &str = "charts/imagined_return";
}

/// Identity of a run, for marl-eval's nesting.
#[derive(Clone, Debug, PartialEq)]
pub struct RunInfo {
    /// marl-eval `env_name` (benchmark family: `smac`, `mamujoco`, ...).
    pub env_name: String,
    /// marl-eval `task_name` (map).
    pub task_name: String,
    /// marl-eval `algo_name`.
    pub algo_name: String,
    pub seed: u64,
}

impl RunInfo {
    pub fn from_config(cfg: &crate::train::TrainConfig) -> RunInfo {
        RunInfo {
            env_name: cfg.env.family.clone(),
            task_name: cfg.env.map.clone(),
            algo_name: cfg.algo.clone(),
            seed: cfg.env.seed,
        }
    }
}

/// One evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRecord {
    pub step: u64,
    /// Per-episode returns.
    pub returns: Vec<f64>,
    /// Per-episode wins.
    pub wins: Vec<bool>,
}

impl EvalRecord {
    pub fn win_rate(&self) -> f64 {
        if self.wins.is_empty() {
            0.0
        } else {
            self.wins.iter().filter(|w| **w).count() as f64 / self.wins.len() as f64
        }
    }
    pub fn mean_return(&self) -> f64 {
        if self.returns.is_empty() {
            0.0
        } else {
            self.returns.iter().sum::<f64>() / self.returns.len() as f64
        }
    }
}

pub const CSV_NAME: &str = "metrics.csv";
pub const CSV_HEADER: &str = "step,name,value,wall_time";
pub const MARL_EVAL_NAME: &str = "marl_eval.json";

/// CSV + TensorBoard + marl-eval writer for one run directory.
pub struct Logger {
    dir: PathBuf,
    run: RunInfo,
    csv: BufWriter<File>,
    tb: Option<EventWriter>,
    evals: Vec<EvalRecord>,
    absolute: Option<EvalRecord>,
    start: Instant,
}

impl Logger {
    /// Starts fresh logs in `dir` (created if needed; existing logs there are replaced).
    /// `tensorboard: false` skips the event file.
    pub fn create(dir: &Path, run: RunInfo, tensorboard: bool) -> io::Result<Logger> {
        std::fs::create_dir_all(dir)?;
        let mut csv = BufWriter::new(File::create(dir.join(CSV_NAME))?);
        writeln!(csv, "{CSV_HEADER}")?;
        csv.flush()?;
        if tensorboard {
            for f in crate::train::tensorboard::event_files(dir)? {
                std::fs::remove_file(f)?;
            }
        }
        let tb = if tensorboard {
            Some(EventWriter::create(dir)?)
        } else {
            None
        };
        let _ = std::fs::remove_file(dir.join(MARL_EVAL_NAME));
        Ok(Logger {
            dir: dir.to_path_buf(),
            run,
            csv,
            tb,
            evals: Vec::new(),
            absolute: None,
            start: Instant::now(),
        })
    }

    /// Writes the run's configuration into the TensorBoard file: the TOML as text, every key as an hparam.
    pub fn config(&mut self, cfg: &crate::train::TrainConfig) -> io::Result<()> {
        if let Some(tb) = self.tb.as_mut() {
            let json = serde_json::to_value(cfg).map_err(io::Error::other)?;
            let hparams = crate::train::tensorboard::hparams_from_json(&json);
            tb.config(&cfg.to_toml(), &hparams)?;
        }
        Ok(())
    }

    /// Reopens the logs of `dir` to continue after `step`: drops everything logged at steps `> step`.
    pub fn resume(dir: &Path, run: RunInfo, step: u64, tensorboard: bool) -> io::Result<Logger> {
        let csv_path = dir.join(CSV_NAME);
        truncate_csv(&csv_path, step)?;
        let csv = BufWriter::new(OpenOptions::new().append(true).open(&csv_path)?);
        let tb = if tensorboard {
            Some(EventWriter::resume(dir, step)?)
        } else {
            None
        };
        let mut evals = read_marl_eval(&dir.join(MARL_EVAL_NAME), &run)?;
        evals.retain(|e| e.step <= step);
        let logger = Logger {
            dir: dir.to_path_buf(),
            run,
            csv,
            tb,
            evals,
            absolute: None,
            start: Instant::now(),
        };
        logger.write_marl_eval()?;
        Ok(logger)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Logs one scalar.
    pub fn scalar(&mut self, step: u64, name: &str, value: f64) -> io::Result<()> {
        self.scalars(step, &[(name, value)])
    }

    /// Logs several scalars at one step (one TensorBoard event).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> io::Result<()> {
        let wall = self.start.elapsed().as_secs_f64();
        for (name, v) in values {
            writeln!(self.csv, "{step},{name},{v},{wall:.3}")?;
        }
        if let Some(tb) = &mut self.tb {
            tb.scalars(step, values)?;
        }
        Ok(())
    }

    /// Records an evaluation: logs `charts/win_rate` and `charts/eval_return`, appends it to `marl_eval.json`
    /// (rewritten atomically) and flushes everything.
    pub fn eval(&mut self, record: EvalRecord) -> io::Result<()> {
        self.scalars(
            record.step,
            &[
                (names::WIN_RATE, record.win_rate()),
                (names::EVAL_RETURN, record.mean_return()),
            ],
        )?;
        self.evals.retain(|e| e.step != record.step);
        self.evals.push(record);
        self.write_marl_eval()?;
        self.flush()
    }

    /// The final policy's evaluation (marl-eval's `absolute_metrics`).
    pub fn absolute_metrics(&mut self, record: EvalRecord) -> io::Result<()> {
        self.absolute = Some(record);
        self.write_marl_eval()?;
        self.flush()
    }

    pub fn evals(&self) -> &[EvalRecord] {
        &self.evals
    }

    /// Flushes the CSV and the event file (call before a checkpoint).
    pub fn flush(&mut self) -> io::Result<()> {
        self.csv.flush()?;
        if let Some(tb) = &mut self.tb {
            tb.flush()?;
        }
        Ok(())
    }

    fn write_marl_eval(&self) -> io::Result<()> {
        let v = marl_eval_json(&self.run, &self.evals, self.absolute.as_ref());
        let text = serde_json::to_string_pretty(&v).map_err(io::Error::other)?;
        crate::graph::checkpoint::write_atomic(&self.dir.join(MARL_EVAL_NAME), text.as_bytes())
            .map_err(|e| io::Error::other(e.to_string()))
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        let _ = self.flush();
    }
}

/// The marl-eval document for one run (see the module docs for the shape).
pub fn marl_eval_json(run: &RunInfo, evals: &[EvalRecord], absolute: Option<&EvalRecord>) -> Value {
    let mut steps = Map::new();
    let mut sorted: Vec<&EvalRecord> = evals.iter().collect();
    sorted.sort_by_key(|e| e.step);
    for (k, e) in sorted.iter().enumerate() {
        steps.insert(
            format!("step_{k}"),
            json!({"step_count": e.step, "return": e.returns, "win_rate": [e.win_rate()]}),
        );
    }
    if let Some(a) = absolute {
        steps.insert(
            "absolute_metrics".into(),
            json!({"return": a.returns, "win_rate": [a.win_rate()]}),
        );
    }
    json!({ &run.env_name: { &run.task_name: { &run.algo_name: { run.seed.to_string(): steps } } } })
}

/// Reads the evaluations of `run` back from a marl-eval file (none if the file is missing).
pub fn read_marl_eval(path: &Path, run: &RunInfo) -> io::Result<Vec<EvalRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let v: Value =
        serde_json::from_str(&text).map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e))?;
    let Some(steps) = v
        .get(&run.env_name)
        .and_then(|x| x.get(&run.task_name))
        .and_then(|x| x.get(&run.algo_name))
        .and_then(|x| x.get(run.seed.to_string()))
        .and_then(|x| x.as_object())
    else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for (k, s) in steps {
        if !k.starts_with("step_") {
            continue;
        }
        let step = s.get("step_count").and_then(|x| x.as_u64()).unwrap_or(0);
        let returns: Vec<f64> = s
            .get("return")
            .and_then(|x| x.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        // Only the rate is stored; rebuild per-episode wins with the same rate over the returns' count.
        let rate = s
            .get("win_rate")
            .and_then(|x| x.as_array())
            .and_then(|a| a.first())
            .and_then(|x| x.as_f64())
            .unwrap_or(0.0);
        let n = returns.len().max(1);
        let won = (rate * n as f64).round() as usize;
        out.push(EvalRecord {
            step,
            returns,
            wins: (0..n).map(|i| i < won).collect(),
        });
    }
    out.sort_by_key(|e| e.step);
    Ok(out)
}

/// Keeps the header and the rows with `step <= step` of a metrics CSV (and drops a line cut short by a crash);
/// rewrites the file atomically. A missing file is created with just the header.
pub fn truncate_csv(path: &Path, step: u64) -> io::Result<()> {
    let mut out = String::from(CSV_HEADER);
    out.push('\n');
    if let Ok(f) = File::open(path) {
        let text_ends_newline = std::fs::read(path)?.last() == Some(&b'\n');
        let lines: Vec<String> = BufReader::new(f).lines().collect::<Result<_, _>>()?;
        let n = lines.len();
        for (i, line) in lines.into_iter().enumerate() {
            if i == 0 && line.starts_with("step,") {
                continue;
            }
            if i + 1 == n && !text_ends_newline {
                continue; // partial last line
            }
            match parse_csv_row(&line) {
                Some(row) if row.step <= step => {
                    out.push_str(&line);
                    out.push('\n');
                }
                _ => {}
            }
        }
    }
    crate::graph::checkpoint::write_atomic(path, out.as_bytes())
        .map_err(|e| io::Error::other(e.to_string()))
}

/// One parsed row of `metrics.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct CsvRow {
    pub step: u64,
    pub name: String,
    pub value: f64,
}

/// Parses `step,name,value[,wall_time]`.
pub fn parse_csv_row(line: &str) -> Option<CsvRow> {
    let mut it = line.split(',');
    let step = it.next()?.trim().parse().ok()?;
    let name = it.next()?.trim().to_string();
    let value = it.next()?.trim().parse().ok()?;
    Some(CsvRow { step, name, value })
}

/// Reads every row of a metrics CSV (malformed lines are skipped).
pub fn read_csv(path: &Path) -> io::Result<Vec<CsvRow>> {
    let text = std::fs::read_to_string(path)?;
    Ok(text.lines().filter_map(parse_csv_row).collect())
}

/// A rate-limited progress line on stderr:
/// `[  12.3%] steps 12300/100000 | SPS 41.0 | win 0.30 | tok 0.0123 | wm 1.234 | eta 0:35:12`.
pub struct Progress {
    every: f64,
    total_steps: u64,
    start: Instant,
    last_print: Option<Instant>,
    last_steps: u64,
    sps: f64,
}

impl Progress {
    /// Prints at most every `every_secs` seconds, toward a budget of `total_steps`.
    pub fn new(every_secs: f64, total_steps: u64) -> Progress {
        Progress {
            every: every_secs,
            total_steps,
            start: Instant::now(),
            last_print: None,
            last_steps: 0,
            sps: 0.0,
        }
    }

    /// Steps per second over the last printed interval (0 before the first).
    pub fn sps(&self) -> f64 {
        self.sps
    }

    /// Prints (and returns) the line if `every_secs` passed since the last print; the first call prints.
    /// `fields` are short `(label, value)` pairs, e.g. `("win", 0.3)`, `("wm", 1.23)`.
    pub fn tick(&mut self, env_steps: u64, fields: &[(&str, f64)]) -> Option<String> {
        let now = Instant::now();
        if let Some(last) = self.last_print {
            let dt = now.duration_since(last).as_secs_f64();
            if dt < self.every {
                return None;
            }
            self.sps = env_steps.saturating_sub(self.last_steps) as f64 / dt.max(1e-9);
        } else {
            let dt = now.duration_since(self.start).as_secs_f64();
            if dt > 0.0 {
                self.sps = env_steps as f64 / dt;
            }
        }
        self.last_print = Some(now);
        self.last_steps = env_steps;
        let line = format_progress(env_steps, self.total_steps, self.sps, fields);
        eprintln!("{line}");
        Some(line)
    }
}

/// The progress line's text (pure, for tests).
pub fn format_progress(env_steps: u64, total: u64, sps: f64, fields: &[(&str, f64)]) -> String {
    let pct = if total > 0 {
        100.0 * env_steps as f64 / total as f64
    } else {
        0.0
    };
    let mut s = format!("[{pct:6.1}%] steps {env_steps}/{total} | SPS {sps:.1}");
    for (k, v) in fields {
        if v.fract() == 0.0 && v.abs() < 1e15 {
            // Counters (iterations, episodes) read as integers.
            s.push_str(&format!(" | {k} {v:.0}"));
        } else if v.abs() >= 1e4 || v.abs() < 1e-3 {
            s.push_str(&format!(" | {k} {v:.3e}"));
        } else {
            s.push_str(&format!(" | {k} {v:.4}"));
        }
    }
    if sps > 0.0 && total > env_steps {
        let eta = ((total - env_steps) as f64 / sps) as u64;
        s.push_str(&format!(
            " | eta {}:{:02}:{:02}",
            eta / 3600,
            eta / 60 % 60,
            eta % 60
        ));
    }
    s
}
