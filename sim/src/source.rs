//! Scene sources: `dir:PATH` (the GPUDrive JSON files of a folder, or one `.json` file) and `gen:FAMILY[,FAMILY…]@A..B`
//! (generated scenes; `*` means every family), loaded lazily with a bounded cache.
//!
//! Scene ids are `file:<stem>` and `gen/<family>/<seed>`. A generated source enumerates
//! (family, seed) pairs family-fastest: index i is family `i % F` at seed `A + i / F`.

use crate::generate::{Family, GenConfig, generate};
use crate::scene::{LoadOptions, Scene, SceneError};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// A parsed source description.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceSpec {
    Dir(PathBuf),
    Gen { families: Vec<Family>, seeds: std::ops::Range<u64> },
}

/// A bad source string, or a scene that cannot be had.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(
        "scene source {0:?}: expected dir:PATH or gen:FAMILY[,FAMILY…]@A..B (families: car_following, cut_in, merge, intersection, pedestrian_crossing, or *)"
    )]
    Syntax(String),
    #[error("scene source {src:?}: unknown family {family:?}")]
    Family { src: String, family: String },
    #[error("scene source {0:?}: the seed range is empty")]
    Empty(String),
    #[error("scene source {path}: {source}")]
    Dir { path: String, source: std::io::Error },
    #[error("scene source {0}: no .json files")]
    NoFiles(String),
    #[error("scene index {idx} is out of range (the source has {len})")]
    Index { idx: usize, len: usize },
    #[error("unknown scene id {0:?}")]
    UnknownId(String),
    #[error(transparent)]
    Scene(#[from] SceneError),
}

impl std::str::FromStr for SourceSpec {
    type Err = SourceError;
    fn from_str(s: &str) -> Result<SourceSpec, SourceError> {
        if let Some(p) = s.strip_prefix("dir:") {
            if p.is_empty() {
                return Err(SourceError::Syntax(s.into()));
            }
            return Ok(SourceSpec::Dir(PathBuf::from(p)));
        }
        let rest = s.strip_prefix("gen:").ok_or_else(|| SourceError::Syntax(s.into()))?;
        let (fams, range) = rest.split_once('@').ok_or_else(|| SourceError::Syntax(s.into()))?;
        let (a, b) = range.split_once("..").ok_or_else(|| SourceError::Syntax(s.into()))?;
        let a: u64 = a.trim().parse().map_err(|_| SourceError::Syntax(s.into()))?;
        let b: u64 = b.trim().parse().map_err(|_| SourceError::Syntax(s.into()))?;
        if b <= a {
            return Err(SourceError::Empty(s.into()));
        }
        let mut families = Vec::new();
        for f in fams.split(',').map(str::trim) {
            if f == "*" {
                families.extend(Family::ALL);
            } else {
                families.push(Family::parse(f).ok_or_else(|| SourceError::Family { src: s.into(), family: f.into() })?);
            }
        }
        if families.is_empty() {
            return Err(SourceError::Syntax(s.into()));
        }
        families.dedup();
        Ok(SourceSpec::Gen { families, seeds: a..b })
    }
}

impl SourceSpec {
    /// Whether the two sources can yield a common scene: generated sources that share a family
    /// and a seed, or folders (or files) one of which lies inside the other. A folder and a
    /// generated source never overlap.
    pub fn overlaps(&self, other: &SourceSpec) -> bool {
        match (self, other) {
            (SourceSpec::Gen { families: fa, seeds: a }, SourceSpec::Gen { families: fb, seeds: b }) => {
                fa.iter().any(|f| fb.contains(f)) && a.start < b.end && b.start < a.end
            }
            (SourceSpec::Dir(a), SourceSpec::Dir(b)) => {
                let canon = |p: &PathBuf| std::fs::canonicalize(p).unwrap_or_else(|_| p.clone());
                let (a, b) = (canon(a), canon(b));
                a.starts_with(&b) || b.starts_with(&a)
            }
            _ => false,
        }
    }
}

/// A scene source with a lazy, bounded cache of compiled scenes.
#[derive(Debug)]
pub struct SceneSource {
    spec: SourceSpec,
    files: Vec<PathBuf>,
    gen_cfg: GenConfig,
    load: LoadOptions,
    cache: Mutex<HashMap<usize, Arc<Scene>>>,
    cache_capacity: usize,
}

/// The folder of the real GPUDrive scenes: `$TPSP_DATA_DIR`, else
/// `../shared/data/gpudrive_examples` (relative to the working directory).
pub fn real_scene_dir() -> PathBuf {
    std::env::var_os("TPSP_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/data/gpudrive_examples"))
}

/// The committed stage-2 set of the two-stage benchmark, relative to the repository root.
pub const STAGE2_FILE: &str = "bench/two_stage/stage2.jsonl";
/// The held-out generated scenes of both benchmark stages: the 500 scenes (100 seeds × 5
/// families) that every run's end-of-run evaluation takes first from its `eval_scenes`.
pub const STAGE_SCENES: &str = "gen:*@100000..100100";

/// The `.json` scene files directly in [`real_scene_dir`], sorted; empty where it is absent.
pub fn real_scene_files() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(real_scene_dir())
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.retain(|p| p.is_file() && p.extension().is_some_and(|e| e == "json"));
    files.sort();
    files
}

impl SceneSource {
    /// Default number of compiled scenes kept in memory.
    pub const DEFAULT_CACHE: usize = 2048;

    pub fn open(spec: SourceSpec, gen_cfg: GenConfig, load: LoadOptions) -> Result<SceneSource, SourceError> {
        let files = match &spec {
            // `dir:FILE.json` is a source of that one scene.
            SourceSpec::Dir(file) if file.is_file() && file.extension().is_some_and(|e| e == "json") => {
                vec![file.clone()]
            }
            SourceSpec::Dir(dir) => {
                let rd = std::fs::read_dir(dir)
                    .map_err(|source| SourceError::Dir { path: dir.display().to_string(), source })?;
                let mut files: Vec<PathBuf> = rd
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "json"))
                    .collect();
                files.sort();
                if files.is_empty() {
                    return Err(SourceError::NoFiles(dir.display().to_string()));
                }
                files
            }
            SourceSpec::Gen { .. } => Vec::new(),
        };
        Ok(SceneSource {
            spec,
            files,
            gen_cfg,
            load,
            cache: Mutex::new(HashMap::new()),
            cache_capacity: Self::DEFAULT_CACHE,
        })
    }

    /// Parse and open a source string.
    pub fn parse(s: &str) -> Result<SceneSource, SourceError> {
        SceneSource::open(s.parse()?, GenConfig::default(), LoadOptions::default())
    }

    pub fn spec(&self) -> &SourceSpec {
        &self.spec
    }

    pub fn len(&self) -> usize {
        match &self.spec {
            SourceSpec::Dir(_) => self.files.len(),
            SourceSpec::Gen { families, seeds } => families.len() * (seeds.end - seeds.start) as usize,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn gen_of(&self, idx: usize) -> Option<(Family, u64)> {
        match &self.spec {
            SourceSpec::Gen { families, seeds } => {
                Some((families[idx % families.len()], seeds.start + (idx / families.len()) as u64))
            }
            SourceSpec::Dir(_) => None,
        }
    }

    /// The id of scene `idx`.
    pub fn id(&self, idx: usize) -> Result<String, SourceError> {
        if idx >= self.len() {
            return Err(SourceError::Index { idx, len: self.len() });
        }
        Ok(match self.gen_of(idx) {
            Some((f, seed)) => format!("gen/{}/{seed}", f.as_str()),
            None => format!(
                "file:{}",
                self.files[idx].file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
            ),
        })
    }

    /// The index of a scene id in this source.
    pub fn index_of(&self, id: &str) -> Result<usize, SourceError> {
        let unknown = || SourceError::UnknownId(id.to_string());
        match &self.spec {
            SourceSpec::Gen { families, seeds } => {
                let mut parts = id.strip_prefix("gen/").ok_or_else(unknown)?.splitn(2, '/');
                let fam = parts.next().and_then(Family::parse).ok_or_else(unknown)?;
                let seed: u64 = parts.next().and_then(|s| s.parse().ok()).ok_or_else(unknown)?;
                let fi = families.iter().position(|&f| f == fam).ok_or_else(unknown)?;
                if !seeds.contains(&seed) {
                    return Err(unknown());
                }
                Ok((seed - seeds.start) as usize * families.len() + fi)
            }
            SourceSpec::Dir(_) => {
                let stem = id.strip_prefix("file:").ok_or_else(unknown)?;
                self.files
                    .iter()
                    .position(|p| p.file_stem().is_some_and(|s| s.to_string_lossy() == stem))
                    .ok_or_else(unknown)
            }
        }
    }

    /// Scene `idx`, compiled (from the cache when it is there).
    pub fn get(&self, idx: usize) -> Result<Arc<Scene>, SourceError> {
        if idx >= self.len() {
            return Err(SourceError::Index { idx, len: self.len() });
        }
        if let Some(s) = self.cache.lock().ok().and_then(|c| c.get(&idx).cloned()) {
            return Ok(s);
        }
        let scene = match self.gen_of(idx) {
            Some((f, seed)) => {
                let file = generate(f, seed, &self.gen_cfg);
                Scene::compile(&file, format!("gen/{}/{seed}", f.as_str()), &file.name)?
            }
            None => Scene::load(&self.files[idx], self.load)?,
        };
        let scene = Arc::new(scene);
        if let Ok(mut c) = self.cache.lock() {
            if c.len() >= self.cache_capacity
                && let Some(&k) = c.keys().next()
            {
                c.remove(&k);
            }
            c.insert(idx, Arc::clone(&scene));
        }
        Ok(scene)
    }

    /// Load every scene file of a `dir:` source once, without caching: the index and the
    /// error (which names the file and, for bad JSON, where in it) of each that fails. Empty
    /// for generated sources, whose scenes are valid by construction. Files load in parallel.
    pub fn check_files(&self) -> Vec<(usize, String)> {
        use rayon::prelude::*;
        let mut bad: Vec<(usize, String)> = self
            .files
            .par_iter()
            .enumerate()
            .filter_map(|(i, f)| Scene::load(f, self.load).err().map(|e| (i, format!("{}: {e}", f.display()))))
            .collect();
        bad.sort_by_key(|(i, _)| *i);
        bad
    }

    /// Scene by id.
    pub fn get_by_id(&self, id: &str) -> Result<Arc<Scene>, SourceError> {
        self.get(self.index_of(id)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_specs() {
        assert_eq!("dir:/tmp/x".parse::<SourceSpec>().unwrap(), SourceSpec::Dir("/tmp/x".into()));
        let s: SourceSpec = "gen:cut_in,merge@5..9".parse().unwrap();
        assert_eq!(s, SourceSpec::Gen { families: vec![Family::CutIn, Family::Merge], seeds: 5..9 });
        let s: SourceSpec = "gen:*@0..10".parse().unwrap();
        assert!(matches!(s, SourceSpec::Gen { ref families, .. } if families.len() == 5));
        for bad in ["", "dir:", "gen:cut_in", "gen:cut_in@3", "gen:cut_in@9..3", "gen:flying@0..3", "http://x"] {
            assert!(bad.parse::<SourceSpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn gen_ids_round_trip_and_cache() {
        let src = SceneSource::parse("gen:car_following,intersection@10..13").unwrap();
        assert_eq!(src.len(), 6);
        for i in 0..src.len() {
            let id = src.id(i).unwrap();
            assert_eq!(src.index_of(&id).unwrap(), i);
        }
        assert_eq!(src.id(1).unwrap(), "gen/intersection/10");
        let a = src.get(3).unwrap();
        let b = src.get(3).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(a.id, "gen/intersection/11");
        assert!(src.get(6).is_err());
        assert!(src.index_of("gen/intersection/99").is_err());
    }

    #[test]
    fn overlaps_by_family_and_seed() {
        let o = |a: &str, b: &str| a.parse::<SourceSpec>().unwrap().overlaps(&b.parse().unwrap());
        assert!(o("gen:*@0..10000", "gen:merge@9999..10001"));
        // Half-open ranges: 0..100 and 100..200 share no seed.
        assert!(!o("gen:*@0..100", "gen:*@100..200"));
        assert!(!o("gen:cut_in@0..100", "gen:merge@0..100"));
        assert!(!o("gen:*@200000..200100", "gen:*@100000..100500"));
        assert!(o("dir:/a/b", "dir:/a"));
        assert!(!o("dir:/a/b", "dir:/a/c"));
        assert!(!o("dir:/a", "gen:*@0..10"));
    }
}
