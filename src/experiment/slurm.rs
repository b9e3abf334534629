//! The Slurm job array of a sweep: the batch script from an editable template (`slurm_array.sbatch` by
//! default, `--slurm-template FILE` for a copy) and its submission with `sbatch`.

use std::path::{Path, PathBuf};

use super::{ExperimentError, Result};

/// The default template; `{{NAME}}` placeholders are filled by [`render`].
pub const DEFAULT_TEMPLATE: &str = include_str!("slurm_array.sbatch");

/// What a sweep asks of Slurm.
#[derive(Clone, Debug, PartialEq)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// `--time`, e.g. `4:00:00`.
    pub time: String,
    pub cpus_per_task: usize,
    /// `--gpus-per-task`, none when 0.
    pub gpus_per_task: usize,
    /// Seconds before the time limit at which Slurm sends SIGUSR1.
    pub warn_seconds: u64,
    /// Most array tasks running at once (`%N`), none when 0.
    pub max_parallel: usize,
    /// `--adapter` of each task.
    pub adapter: String,
}

/// Slurm's array spec for task ids: `0-3,7,9-10`, with `%max_parallel` when set.
pub fn array_spec(ids: &[usize], max_parallel: usize) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        parts.push(if i == j {
            ids[i].to_string()
        } else {
            format!("{}-{}", ids[i], ids[j])
        });
        i = j + 1;
    }
    let mut s = parts.join(",");
    if max_parallel > 0 {
        s.push_str(&format!("%{max_parallel}"));
    }
    s
}

/// The batch script for the array of `ids` in `sweep_dir` (absolute), run by `exe`.
pub fn render(
    template: &str,
    sweep_dir: &Path,
    exe: &Path,
    ids: &[usize],
    opts: &SlurmOptions,
) -> Result<String> {
    let mut extra = Vec::new();
    if let Some(p) = &opts.partition {
        extra.push(format!("#SBATCH --partition={p}"));
    }
    if opts.gpus_per_task > 0 {
        extra.push(format!("#SBATCH --gpus-per-task={}", opts.gpus_per_task));
    }
    let job_name = format!(
        "marie-{}",
        sweep_dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "sweep".into())
    );
    let fills = [
        ("JOB_NAME", job_name),
        ("ARRAY", array_spec(ids, opts.max_parallel)),
        ("CPUS", opts.cpus_per_task.max(1).to_string()),
        ("TIME", opts.time.clone()),
        ("WARN_SECONDS", opts.warn_seconds.to_string()),
        ("EXTRA_DIRECTIVES", extra.join("\n")),
        ("SWEEP_DIR", sweep_dir.display().to_string()),
        ("EXE", exe.display().to_string()),
        ("ADAPTER", opts.adapter.clone()),
    ];
    let mut out = template.to_string();
    for (k, v) in &fills {
        out = out.replace(&format!("{{{{{k}}}}}"), v);
    }
    if let Some(start) = out.find("{{") {
        let rest = &out[start..];
        let name = &rest[..rest.find("}}").map(|e| e + 2).unwrap_or(rest.len().min(40))];
        return Err(ExperimentError::invalid(
            "Slurm template",
            format!(
                "unknown placeholder {name}; known: {}",
                fills
                    .iter()
                    .map(|(k, _)| format!("{{{{{k}}}}}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            ),
        ));
    }
    Ok(out)
}

/// Writes the script to `sweep_dir/slurm/array.sbatch` and submits it; returns the job id.
pub fn submit(sweep_dir: &Path, script: &str) -> Result<(PathBuf, String)> {
    let slurm_dir = sweep_dir.join("slurm");
    std::fs::create_dir_all(&slurm_dir).map_err(|e| ExperimentError::io(&slurm_dir, e))?;
    let path = slurm_dir.join("array.sbatch");
    std::fs::write(&path, script).map_err(|e| ExperimentError::io(&path, e))?;
    let out = std::process::Command::new("sbatch")
        .arg("--parsable")
        .arg(&path)
        .output()
        .map_err(|e| {
            ExperimentError::invalid(
                "sbatch",
                format!("cannot run it ({e}): is Slurm installed here? --no-submit writes the script only"),
            )
        })?;
    if !out.status.success() {
        return Err(ExperimentError::invalid(
            format!("sbatch {}", path.display()),
            String::from_utf8_lossy(&out.stderr).trim().to_string(),
        ));
    }
    let id = String::from_utf8_lossy(&out.stdout)
        .trim()
        .split(';')
        .next()
        .unwrap_or_default()
        .to_string();
    Ok((path, id))
}
