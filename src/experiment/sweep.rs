//! Sweep grids and their manifest, `sweep.json`.
//!
//! A grid is configs x algorithms x seeds x the values of each `--set key=v1,v2` (cartesian over keys). Every
//! point is one run in `DIR/runs/<config>[-<map>]-<algo>-s<seed>-<hash>` ([`super::record::run_dir_name`]: the hash is
//! of the resolved config, so points never share a directory). The manifest keeps the grid and each run's last
//! known status; statuses are refreshed from the runs' own `run.json`, which is what a run writes itself
//! (locally or as a Slurm array task), so the manifest never has to be written by two processes at once.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::record::{run_dir_name, run_status, RunStatus};
use super::{ExperimentError, Result};
use crate::train::TrainConfig;

pub const MANIFEST_NAME: &str = "sweep.json";

/// What a sweep varies.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grid {
    pub configs: Vec<String>,
    pub algos: Vec<String>,
    pub seeds: Vec<u64>,
    /// Overrides with alternatives: `key=v1,v2` (commas inside brackets or quotes belong to the value).
    pub sets: Vec<String>,
}

/// One point of the grid.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SweepRun {
    /// Index in the grid (the Slurm array task id).
    pub id: usize,
    pub config: String,
    pub algo: String,
    pub seed: u64,
    /// `key=value` overrides of this point.
    pub sets: Vec<String>,
    /// Run directory, relative to the sweep directory.
    pub dir: PathBuf,
    pub status: RunStatus,
}

impl SweepRun {
    /// `train` arguments that resume or start this run (after the global `--adapter`/`--threads`).
    pub fn train_args(&self, sweep_dir: &Path) -> Vec<String> {
        let mut a = vec![
            "train".to_string(),
            "--resume-or-start".into(),
            sweep_dir.join(&self.dir).display().to_string(),
            "--config".into(),
            self.config.clone(),
            "--algo".into(),
            self.algo.clone(),
            "--seed".into(),
            self.seed.to_string(),
        ];
        for s in &self.sets {
            a.push("--set".into());
            a.push(s.clone());
        }
        a
    }
}

/// The contents of `sweep.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub version: String,
    pub grid: Grid,
    pub runs: Vec<SweepRun>,
    /// Slurm job ids this sweep was submitted as, oldest first.
    #[serde(default)]
    pub slurm_jobs: Vec<String>,
}

/// `0-4`, `0,2,7`, `3`, or a mix (`0-2,9`).
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let bad =
        |reason: &str| ExperimentError::invalid(format!("--seeds {text}"), reason.to_string());
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let num = |s: &str| {
            s.trim()
                .parse::<u64>()
                .map_err(|_| bad("write seeds as 0-4, 0,2,7 or a mix such as 0-2,9"))
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    return Err(bad("a range must go up (0-4, not 4-0)"));
                }
                out.extend(a..=b);
            }
            None => out.push(num(part)?),
        }
    }
    if out.is_empty() {
        return Err(bad("no seeds"));
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(d) = out.iter().find(|s| !seen.insert(**s)) {
        return Err(bad(&format!("seed {d} is listed twice")));
    }
    Ok(out)
}

/// Splits on commas outside brackets, braces and quotes (`a=[1,2],3` is two values, `[1,2]` and `3`).
pub fn split_alternatives(values: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth, mut quote) = (Vec::new(), String::new(), 0i32, None::<char>);
    for c in values.chars() {
        match (c, quote) {
            (q, Some(open)) if q == open => quote = None,
            (_, Some(_)) => {}
            ('"' | '\'', None) => quote = Some(c),
            ('[' | '{', None) => depth += 1,
            (']' | '}', None) => depth -= 1,
            (',', None) if depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur);
    out.into_iter().map(|s| s.trim().to_string()).collect()
}

impl Grid {
    /// Every point, validated: each resolves to a config, and no two share a run directory.
    pub fn expand(&self) -> Result<Vec<SweepRun>> {
        if self.configs.is_empty() || self.algos.is_empty() || self.seeds.is_empty() {
            return Err(ExperimentError::invalid(
                "sweep grid",
                "needs at least one --config, one --algo and one seed",
            ));
        }
        // Cartesian product of the override alternatives, first key slowest.
        let mut combos: Vec<Vec<String>> = vec![vec![]];
        for set in &self.sets {
            let (key, values) = set.split_once('=').ok_or_else(|| {
                ExperimentError::invalid(
                    format!("--set {set}"),
                    "write key=value or key=v1,v2 (e.g. ppo.lr=3e-4,1e-4)",
                )
            })?;
            let values = split_alternatives(values);
            if values.iter().any(|v| v.is_empty()) {
                return Err(ExperimentError::invalid(
                    format!("--set {set}"),
                    "an alternative is empty",
                ));
            }
            combos = combos
                .into_iter()
                .flat_map(|c| {
                    values.iter().map(move |v| {
                        let mut c = c.clone();
                        c.push(format!("{}={v}", key.trim()));
                        c
                    })
                })
                .collect();
        }
        let mut runs = Vec::new();
        for config in &self.configs {
            for algo in &self.algos {
                for sets in &combos {
                    for &seed in &self.seeds {
                        let mut all = sets.clone();
                        all.push(format!("algo=\"{algo}\""));
                        all.push(format!("env.seed={seed}"));
                        let cfg = TrainConfig::load(config, &all)?;
                        runs.push(SweepRun {
                            id: runs.len(),
                            config: config.clone(),
                            algo: algo.clone(),
                            seed,
                            sets: sets.clone(),
                            dir: PathBuf::from("runs").join(run_dir_name(&cfg)),
                            status: RunStatus::Pending,
                        });
                    }
                }
            }
        }
        let mut dirs = std::collections::BTreeMap::new();
        for r in &runs {
            if let Some(prev) = dirs.insert(r.dir.clone(), r.id) {
                return Err(ExperimentError::invalid(
                    "sweep grid",
                    format!(
                        "points {prev} and {} resolve to the same config ({}); drop the duplicate value",
                        r.id,
                        r.dir.display()
                    ),
                ));
            }
        }
        Ok(runs)
    }
}

impl Manifest {
    /// A new manifest for `grid`, or the one in `dir` when it holds the same grid (a rerun). A different
    /// grid there is an error: its runs would mix with this one's in the reports.
    pub fn open_or_create(dir: &Path, grid: Option<&Grid>) -> Result<Manifest> {
        let existing = Manifest::read(dir)?;
        match (existing, grid) {
            (Some(m), None) => Ok(m),
            (Some(m), Some(g)) if &m.grid == g => Ok(m),
            (Some(m), Some(g)) => Err(ExperimentError::invalid(
                dir.join(MANIFEST_NAME).display().to_string(),
                format!(
                    "holds another sweep (configs {:?}, algos {:?}, seeds {:?}, sets {:?}); this one asks for \
                     configs {:?}, algos {:?}, seeds {:?}, sets {:?}: choose another --out, or rerun with the \
                     same grid (or none) to continue it",
                    m.grid.configs, m.grid.algos, m.grid.seeds, m.grid.sets, g.configs, g.algos, g.seeds, g.sets
                ),
            )),
            (None, Some(g)) => Ok(Manifest {
                version: env!("CARGO_PKG_VERSION").to_string(),
                grid: g.clone(),
                runs: g.expand()?,
                slurm_jobs: Vec::new(),
            }),
            (None, None) => Err(ExperimentError::invalid(
                dir.display().to_string(),
                format!("has no {MANIFEST_NAME}: give the grid (--config, --algos, --seeds)"),
            )),
        }
    }

    pub fn read(dir: &Path) -> Result<Option<Manifest>> {
        let path = dir.join(MANIFEST_NAME);
        match std::fs::read_to_string(&path) {
            Ok(t) => serde_json::from_str(&t).map(Some).map_err(|e| {
                ExperimentError::invalid(
                    path.display().to_string(),
                    format!("not a sweep manifest: {e}"),
                )
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(ExperimentError::io(&path, e)),
        }
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| ExperimentError::io(dir, e))?;
        let path = dir.join(MANIFEST_NAME);
        let text = serde_json::to_string_pretty(self).expect("manifests serialize");
        crate::graph::checkpoint::write_atomic(&path, text.as_bytes())
            .map_err(|e| ExperimentError::io(&path, std::io::Error::other(e.to_string())))
    }

    /// Re-reads every run's status from its directory.
    pub fn refresh(&mut self, dir: &Path) -> Result<()> {
        for r in &mut self.runs {
            r.status = run_status(&dir.join(&r.dir))?;
        }
        Ok(())
    }

    /// Runs still to do (not finished), in grid order.
    pub fn unfinished(&self) -> Vec<&SweepRun> {
        self.runs
            .iter()
            .filter(|r| r.status != RunStatus::Finished)
            .collect()
    }

    /// `finished 3, running 1, pending 2`.
    pub fn summary(&self) -> String {
        let mut counts = std::collections::BTreeMap::new();
        for r in &self.runs {
            *counts.entry(r.status.as_str()).or_insert(0usize) += 1;
        }
        counts
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}
