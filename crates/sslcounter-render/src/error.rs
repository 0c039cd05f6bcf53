//! Errors of the rendering crate.

use thiserror::Error;

/// Everything that can go wrong while building ray batches, samples or composited outputs.
#[derive(Debug, Error)]
pub enum RenderError {
    /// A tensor or host buffer does not have the shape an operation needs.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// The expected shape, in words (for example `[K, 3]`).
        expected: String,
        /// The shape that was given.
        got: Vec<usize>,
    },
    /// An argument is outside its valid range (zero samples, a negative weight, ...).
    #[error("invalid {name}: {detail}")]
    Invalid {
        /// Which argument.
        name: &'static str,
        /// What is wrong with it.
        detail: String,
    },
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, RenderError>;

/// Checks that `got` equals `expected` dimension by dimension (`None` matches any size).
pub(crate) fn check_shape(what: &'static str, got: &[usize], expected: &[Option<usize>]) -> Result<()> {
    let ok = got.len() == expected.len() && got.iter().zip(expected).all(|(g, e)| e.is_none_or(|e| e == *g));
    if ok {
        Ok(())
    } else {
        let words: Vec<String> =
            expected.iter().map(|e| e.map_or_else(|| "_".to_string(), |e| e.to_string())).collect();
        Err(RenderError::Shape { what, expected: format!("[{}]", words.join(", ")), got: got.to_vec() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_shape_accepts_wildcards_and_rejects_mismatch() {
        assert!(check_shape("x", &[4, 3], &[None, Some(3)]).is_ok());
        let err = check_shape("x", &[4, 2], &[None, Some(3)]);
        assert!(matches!(err, Err(RenderError::Shape { .. })));
        assert!(check_shape("x", &[4], &[None, Some(3)]).is_err());
    }
}
