//! Which weights each `model` name serves: the base checkpoint (version 0) and the adapters
//! loaded through `/v1/load_lora_adapter` (each a new version), and which of them the model
//! thread holds now. Plain logic: the server swaps the adapter in (a barrier in the model
//! thread's queue) only when a request names weights other than the active ones.

use std::path::PathBuf;

use super::request::ApiError;

/// The weights behind one served name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Weights {
    pub name: String,
    pub version: u64,
    /// `None`: the bare checkpoint.
    pub adapter: Option<PathBuf>,
}

#[derive(Debug)]
pub struct Registry {
    base: Weights,
    adapters: Vec<Weights>,
    active: String,
    next_version: u64,
}

impl Registry {
    /// `base` names the checkpoint; `adapter`, when given, is served under `adapter_name` and
    /// active from the start (`segactl serve --adapter`).
    pub fn new(base: &str, adapter: Option<(String, PathBuf)>) -> Registry {
        let mut r = Registry {
            base: Weights {
                name: base.to_string(),
                version: 0,
                adapter: None,
            },
            adapters: Vec::new(),
            active: base.to_string(),
            next_version: 1,
        };
        if let Some((name, path)) = adapter {
            let w = r.prepare(&name, path);
            r.commit(w);
        }
        r
    }

    /// The weights `model` names.
    pub fn resolve(&self, model: &str) -> Result<&Weights, ApiError> {
        std::iter::once(&self.base)
            .chain(&self.adapters)
            .find(|w| w.name == model)
            .ok_or_else(|| ApiError::UnknownModel(model.to_string()))
    }

    /// Whether serving `w` needs a swap on the model thread first.
    pub fn needs_swap(&self, w: &Weights) -> bool {
        self.active != w.name
    }

    pub fn set_active(&mut self, name: &str) {
        self.active = name.to_string();
    }

    /// The weights a load of `path` as `name` would register (a new version), not yet served.
    pub fn prepare(&self, name: &str, path: PathBuf) -> Weights {
        Weights {
            name: name.to_string(),
            version: self.next_version,
            adapter: Some(path),
        }
    }

    /// Registers a loaded adapter (replacing one of the same name) and marks it active.
    pub fn commit(&mut self, w: Weights) {
        self.next_version = self.next_version.max(w.version + 1);
        self.active = w.name.clone();
        self.adapters.retain(|a| a.name != w.name);
        self.adapters.push(w);
    }

    pub fn base(&self) -> &Weights {
        &self.base
    }

    pub fn adapters(&self) -> &[Weights] {
        &self.adapters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loads_get_new_versions_and_swaps_happen_only_on_a_change() {
        let mut r = Registry::new("sega", None);
        let base = r.resolve("sega").unwrap().clone();
        assert_eq!(base.version, 0);
        assert!(!r.needs_swap(&base));
        assert_eq!(r.resolve("nope").unwrap_err().status(), 404);
        let a = r.prepare("a", "/x".into());
        assert_eq!(a.version, 1);
        // Not committed (the load failed): nothing changes.
        assert!(r.resolve("a").is_err());
        r.commit(a.clone());
        assert!(r.needs_swap(&base) && !r.needs_swap(&a));
        let a2 = r.prepare("a", "/y".into());
        r.commit(a2);
        assert_eq!(r.adapters().len(), 1, "a reload replaces the name");
        assert_eq!(r.resolve("a").unwrap().version, 2);
        r.set_active("sega");
        assert!(r.needs_swap(r.resolve("a").unwrap()));
    }
}
