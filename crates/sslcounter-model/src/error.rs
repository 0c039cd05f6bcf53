//! Errors of the model crate.

use sslcounter_geometry::GeometryError;
use sslcounter_render::RenderError;
use thiserror::Error;

/// Everything that can go wrong while configuring the network or running it on a frame.
#[derive(Debug, Error)]
pub enum ModelError {
    /// A tensor does not have the shape an operation needs.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// The expected shape, in words (for example `[V, 3, H, W]`).
        expected: String,
        /// The shape that was given.
        got: Vec<usize>,
    },
    /// A configuration value or an argument is outside its valid range.
    #[error("invalid {name}: {detail}")]
    Invalid {
        /// Which value.
        name: &'static str,
        /// What is wrong with it.
        detail: String,
    },
    /// A camera could not be resized to a feature map or packed as tensors.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// The trilinear lookup rejected its arguments.
    #[error(transparent)]
    Render(#[from] RenderError),
}

/// Shorthand for results of this crate.
pub type ModelResult<T> = std::result::Result<T, ModelError>;

/// Builds a [`ModelError::Invalid`].
pub(crate) fn invalid(name: &'static str, detail: impl Into<String>) -> ModelError {
    ModelError::Invalid { name, detail: detail.into() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_argument() {
        let e = ModelError::Shape { what: "images", expected: "[V, 3, H, W]".into(), got: vec![3, 4] };
        assert_eq!(e.to_string(), "images: expected shape [V, 3, H, W], got [3, 4]");
        assert!(invalid("views", "none").to_string().contains("invalid views: none"));
    }
}
