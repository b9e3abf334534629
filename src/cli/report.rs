//! `marie-gpu report` and `marie-gpu export-marl-eval`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use marie::experiment::sweep::Manifest;
use marie::report::stats::Bootstrap;
use marie::train::logger::{add_marl_eval_run, read_marl_eval_runs, OrderedObject, MARL_EVAL_NAME};

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// Run directories and/or sweep directories.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Directory for report.{md,csv,json,tex} and the figures (curves, profiles as SVG and PNG).
    #[arg(long)]
    pub out: PathBuf,
    /// Win rate for the "first step reaching it" column.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f64,
    /// Bootstrap resamples for every confidence interval.
    #[arg(long, default_value_t = 2000)]
    pub resamples: usize,
    /// Seed of the bootstrap's generator.
    #[arg(long, default_value_t = 0)]
    pub bootstrap_seed: u64,
}

pub fn run(args: &ReportArgs) -> Result<()> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.threshold),
        "--threshold is a win rate: give a value in [0, 1], not {}",
        args.threshold
    );
    anyhow::ensure!(
        args.resamples >= 100,
        "--resamples must be at least 100 for a 95% interval"
    );
    let (runs, unfinished) = marie::report::load_inputs(&args.inputs)?;
    for u in &unfinished {
        eprintln!("note: {u} is not finished; left out");
    }
    let report = marie::report::build(
        runs,
        unfinished,
        args.threshold,
        Bootstrap {
            resamples: args.resamples,
            seed: args.bootstrap_seed,
        },
    );
    let written = marie::report::render::write_all(&report, &args.out)?;
    print!("{}", marie::report::render::markdown(&report));
    eprintln!(
        "wrote {}",
        written
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// Run directories and/or sweep directories.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// The merged marl-eval JSON.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_export(args: &ExportArgs) -> Result<()> {
    let mut dirs = Vec::new();
    for p in &args.runs {
        match Manifest::read(p)? {
            Some(m) => dirs.extend(m.runs.iter().map(|r| p.join(&r.dir))),
            None => dirs.push(p.clone()),
        }
    }
    let mut doc = OrderedObject::default();
    let mut seen = std::collections::BTreeMap::new();
    for dir in &dirs {
        let path = dir.join(MARL_EVAL_NAME);
        if !path.exists() {
            eprintln!(
                "note: {} has no {MARL_EVAL_NAME} yet; left out",
                dir.display()
            );
            continue;
        }
        for r in
            read_marl_eval_runs(&path).with_context(|| format!("reading {}", path.display()))?
        {
            let key = (
                r.run.env_name.clone(),
                r.run.task_name.clone(),
                r.run.algo_name.clone(),
                r.run.seed,
            );
            if let Some(prev) = seen.insert(key, dir.clone()) {
                anyhow::bail!(
                    "{} and {} are both {}/{}/{} seed {}: marl-eval keys runs by seed, so export runs that \
                     differ in other settings to separate files",
                    prev.display(),
                    dir.display(),
                    r.run.env_name,
                    r.run.task_name,
                    r.run.algo_name,
                    r.run.seed
                );
            }
            add_marl_eval_run(&mut doc, &r.run, &r.evals, r.absolute.as_ref());
        }
    }
    anyhow::ensure!(!seen.is_empty(), "no marl_eval.json in {:?}", args.runs);
    if let Some(d) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(&args.out, doc.to_json_pretty())
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} ({} runs)", args.out.display(), seen.len());
    Ok(())
}
