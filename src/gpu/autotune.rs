//! Per-adapter cache of kernel-variant choices made by timing candidates (the autotuner).
//!
//! The cache is one JSON file: `{ "<adapter name> | <driver>": { "<op key>": "<variant>" } }`, at
//! `$MARIE_AUTOTUNE_CACHE`, else `$XDG_CACHE_HOME/marie-gpu/autotune.json`, else
//! `~/.cache/marie-gpu/autotune.json`. `MARIE_AUTOTUNE=off` ignores it (static heuristics only).
//!
//! Determinism: the timing that fills an entry is noisy, so two machines (or two cold runs) may pick
//! different variants, and variants differ in summation order (results agree to fp32 rounding, not
//! bitwise). Once an entry exists it is never re-timed, so the same adapter with the same cache file makes
//! the same choice every run. Ops that are planned before an entry exists use the heuristic; tuning only
//! affects graphs compiled afterwards.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

use super::AdapterProfile;

/// True unless `MARIE_AUTOTUNE` is `off`, `0` or `false`.
pub fn enabled() -> bool {
    !matches!(
        std::env::var("MARIE_AUTOTUNE")
            .as_deref()
            .map(str::to_ascii_lowercase)
            .as_deref(),
        Ok("off" | "0" | "false")
    )
}

/// Where the cache lives (None when no home or cache directory is known).
pub fn cache_path() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("MARIE_AUTOTUNE_CACHE") {
        if !p.is_empty() {
            return Some(PathBuf::from(p));
        }
    }
    let base = match std::env::var("XDG_CACHE_HOME") {
        Ok(x) if !x.is_empty() => PathBuf::from(x),
        _ => PathBuf::from(std::env::var("HOME").ok()?).join(".cache"),
    };
    Some(base.join("marie-gpu").join("autotune.json"))
}

/// The cache key of an adapter: name and driver (a driver update re-tunes).
pub fn adapter_key(p: &AdapterProfile) -> String {
    format!("{} | {}", p.name, p.driver.trim())
}

type Table = BTreeMap<String, BTreeMap<String, String>>;

struct Cache {
    path: Option<PathBuf>,
    table: Table,
}

fn cache() -> &'static Mutex<Cache> {
    static C: OnceLock<Mutex<Cache>> = OnceLock::new();
    C.get_or_init(|| {
        let path = cache_path();
        let table = path
            .as_ref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .and_then(|s| serde_json::from_str::<Table>(&s).ok())
            .unwrap_or_default();
        Mutex::new(Cache { path, table })
    })
}

/// The cached choice for `key` on this adapter, if tuning is enabled and one was recorded.
pub fn lookup(p: &AdapterProfile, key: &str) -> Option<String> {
    if !enabled() {
        return None;
    }
    cache()
        .lock()
        .unwrap()
        .table
        .get(&adapter_key(p))
        .and_then(|t| t.get(key))
        .cloned()
}

/// Records a choice and rewrites the cache file (temp file + rename). A write failure only loses
/// persistence; the in-memory entry stays.
pub fn record(p: &AdapterProfile, key: &str, variant: &str) -> std::io::Result<()> {
    let mut c = cache().lock().unwrap();
    c.table
        .entry(adapter_key(p))
        .or_default()
        .insert(key.to_string(), variant.to_string());
    let Some(path) = c.path.clone() else {
        return Ok(());
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    // Merge with what another process may have written since we loaded.
    let mut on_disk: Table = std::fs::read_to_string(&path)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();
    for (a, t) in &c.table {
        let e = on_disk.entry(a.clone()).or_default();
        for (k, v) in t {
            e.entry(k.clone()).or_insert_with(|| v.clone());
        }
    }
    let tmp = path.with_extension(format!("json.tmp{}", std::process::id()));
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&on_disk).expect("string map serialises"),
    )?;
    std::fs::rename(&tmp, &path)
}

/// Every cached entry of this adapter (for `bench` reports).
pub fn entries(p: &AdapterProfile) -> BTreeMap<String, String> {
    cache()
        .lock()
        .unwrap()
        .table
        .get(&adapter_key(p))
        .cloned()
        .unwrap_or_default()
}
