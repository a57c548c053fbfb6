//! One vector per experiential entry so that a single index answers the hybrid score.

use super::{dot, normalized, IndexError};

/// One vector per entry for hybrid text+image retrieval (the paper's `S^exp`).
///
/// An entry with text vector `t` and image vector `v` is stored as
/// `e = [√λ₀·t̂ ; √(1−λ₀)·v̂]`, a unit vector (so the index's normalisation leaves it as is).
/// For a query `(q_t, q_v)` at the layout's own `λ₀`, the query vector built the same way
/// gives `q·e = λ₀·(q̂_t·t̂) + (1−λ₀)·(q̂_v·v̂)`: the hybrid score, exactly, from one index.
/// For another `λ`, [`HybridLayout::query`] scales the halves by `λ/√λ₀` and
/// `(1−λ)/√(1−λ₀)`, so `q·e = λ·(q̂_t·t̂) + (1−λ)·(q̂_v·v̂)` still holds exactly; the graphs
/// are searched in that direction and [`TieredIndex::search_hybrid`] re-ranks the candidates
/// with the exact score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HybridLayout {
    pub text_dim: usize,
    pub image_dim: usize,
    /// `λ₀`, in (0, 1): the weight entries are stored with.
    pub lambda: f32,
}

impl HybridLayout {
    pub fn new(text_dim: usize, image_dim: usize, lambda: f32) -> Result<Self, IndexError> {
        if !(lambda > 0.0 && lambda < 1.0) || text_dim == 0 || image_dim == 0 {
            return Err(IndexError::Config(format!(
                "a hybrid layout needs positive dims and λ in (0, 1), got {text_dim}+{image_dim}, λ {lambda}"
            )));
        }
        Ok(HybridLayout {
            text_dim,
            image_dim,
            lambda,
        })
    }

    /// The index dimension: `text_dim + image_dim`.
    pub fn dim(&self) -> usize {
        self.text_dim + self.image_dim
    }

    fn check(&self, op: &'static str, text: &[f32], image: &[f32]) -> Result<(), IndexError> {
        for (v, expected) in [(text, self.text_dim), (image, self.image_dim)] {
            if v.len() != expected {
                return Err(IndexError::Dimension {
                    op,
                    expected,
                    got: v.len(),
                });
            }
        }
        Ok(())
    }

    /// The stored vector of an entry; both halves must be non-zero.
    pub fn entry(&self, text: &[f32], image: &[f32]) -> Result<Vec<f32>, IndexError> {
        const OP: &str = "building a hybrid entry";
        self.check(OP, text, image)?;
        let t = normalized(text).ok_or(IndexError::Degenerate { op: OP })?;
        let v = normalized(image).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.weighted(&t, &v, self.lambda.sqrt(), (1.0 - self.lambda).sqrt()))
    }

    /// The query vector whose dot product with an entry is the hybrid score at `lambda`. A
    /// zero half is allowed (its term is then zero).
    pub fn query(&self, text: &[f32], image: &[f32], lambda: f32) -> Result<Vec<f32>, IndexError> {
        const OP: &str = "building a hybrid query";
        self.check(OP, text, image)?;
        if !(0.0..=1.0).contains(&lambda) {
            return Err(IndexError::Config(format!(
                "{OP}: λ must be in [0, 1], got {lambda}"
            )));
        }
        let unit = |v: &[f32]| normalized(v).unwrap_or_else(|| vec![0.0; v.len()]);
        let a = lambda / self.lambda.sqrt();
        let b = (1.0 - lambda) / (1.0 - self.lambda).sqrt();
        let q = self.weighted(&unit(text), &unit(image), a, b);
        if dot(&q, &q) == 0.0 {
            return Err(IndexError::Degenerate { op: OP });
        }
        Ok(q)
    }

    /// The hybrid score `λ·(q̂_t·t̂) + (1−λ)·(q̂_v·v̂)` computed from a stored entry's halves.
    pub fn score(&self, entry: &[f32], text: &[f32], image: &[f32], lambda: f32) -> f32 {
        let (et, ev) = entry.split_at(self.text_dim);
        let unit = |v: &[f32]| normalized(v).unwrap_or_else(|| vec![0.0; v.len()]);
        lambda * dot(&unit(text), et) / self.lambda.sqrt()
            + (1.0 - lambda) * dot(&unit(image), ev) / (1.0 - self.lambda).sqrt()
    }

    fn weighted(&self, t: &[f32], v: &[f32], a: f32, b: f32) -> Vec<f32> {
        t.iter()
            .map(|x| a * x)
            .chain(v.iter().map(|x| b * x))
            .collect()
    }
}
