//! The built-in model and rig, so the demo and a bare `expressd serve` work with no files: the
//! synthetic performer's corpus, analysed once and cached.

use crate::error::{Error, Result};
use crate::model::Model;
use crate::rig::Rig;
use std::path::PathBuf;

/// Utterances and seed of the built-in corpus (about two minutes per emotion).
const UTTERANCES: usize = 40;
const SEED: u64 = 1;

/// Where the built-in assets are kept: `$EXPRESSD_CACHE`, else `$XDG_CACHE_HOME/expressd`,
/// else `~/.cache/expressd`, else the temporary directory.
pub fn cache_dir() -> PathBuf {
    let base = std::env::var_os("EXPRESSD_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|p| PathBuf::from(p).join("expressd")))
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/expressd")))
        .unwrap_or_else(|| std::env::temp_dir().join("expressd"));
    base.join(format!("builtin-v2-{UTTERANCES}-{SEED}"))
}

/// The built-in weight-space model (SPEC section 11: the same corpus, solved with its rig), for
/// rigs that lack the marker-space model's markers.
pub fn weights_model(progress: bool) -> Result<Model> {
    let path = cache_dir().join("model.weights.json");
    if let Ok(m) = Model::load(&path) {
        return Ok(m);
    }
    assets(progress)?;
    Model::load(&path)
}

/// The built-in model and rig, built (a few seconds) on first use (with the weight-space
/// model beside them).
pub fn assets(progress: bool) -> Result<(Model, Rig)> {
    let dir = cache_dir();
    let model_path = dir.join("model.json");
    let rig_path = dir.join("corpus/rig.json");
    if let (Ok(m), Ok(r), true) = (
        Model::load(&model_path),
        Rig::load(&rig_path),
        dir.join("model.weights.json").is_file(),
    ) {
        return Ok((m, r));
    }
    // One build per process at a time (threads of one process would share its folder name);
    // the next caller finds the cache.
    static BUILDING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
    if let (Ok(m), Ok(r), true) = (
        Model::load(&model_path),
        Rig::load(&rig_path),
        dir.join("model.weights.json").is_file(),
    ) {
        return Ok((m, r));
    }
    if progress {
        tracing::info!(
            "building the built-in model from the synthetic performer in {} (once)",
            dir.display()
        );
    }
    // Built in a folder of this process's own and renamed into place when complete, so two
    // daemons starting at once never read a half-written cache: the second rename finds the
    // first one's cache there and keeps it.
    let name = dir
        .file_name()
        .map_or_else(Default::default, |n| n.to_string_lossy().to_string());
    let tmp = dir.with_file_name(format!("{name}.{}.building", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let corpus = tmp.join("corpus");
    std::fs::create_dir_all(&corpus).map_err(|e| Error::write(&corpus, e))?;
    crate::performer::write_corpus_with(&corpus, UTTERANCES, SEED, progress, false)?;
    let a = crate::analysis::analyze(
        &corpus,
        &crate::analysis::Options {
            progress,
            ..Default::default()
        },
    )?;
    a.model.save(&tmp.join("model.json"))?;
    let w = crate::analysis::analyze(
        &corpus,
        &crate::analysis::Options {
            progress,
            weights: Some(None),
            ..Default::default()
        },
    )?;
    w.model.save(&tmp.join("model.weights.json"))?;
    if std::fs::rename(&tmp, &dir).is_err() {
        match (Model::load(&model_path), Rig::load(&rig_path)) {
            // Another process finished first: its cache is the same.
            (Ok(m), Ok(r)) => {
                let _ = std::fs::remove_dir_all(&tmp);
                return Ok((m, r));
            }
            // A damaged cache from before: replaced.
            _ => {
                let _ = std::fs::remove_dir_all(&dir);
                std::fs::rename(&tmp, &dir).map_err(|e| Error::write(&dir, e))?;
            }
        }
    }
    Ok((a.model, Rig::load(&rig_path)?))
}

/// The built-in neutral speech: the performer's neutral takes, one after another.
pub fn neutral_take() -> Result<crate::formats::Take> {
    let dir = cache_dir().join("corpus/neutral");
    if !dir.is_dir() {
        assets(true)?;
    }
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| Error::read(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "c3d"))
        .collect();
    paths.sort();
    let mut take: Option<crate::formats::Take> = None;
    for p in paths {
        let t = crate::formats::read_c3d_file(&p)?.take;
        match &mut take {
            None => take = Some(t),
            Some(all) => all.data.extend_from_slice(&t.data),
        }
    }
    take.ok_or_else(|| Error::Other(format!("no neutral takes in {}", dir.display())))
}
