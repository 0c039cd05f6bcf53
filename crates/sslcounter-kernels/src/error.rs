//! Errors of the kernels: every kernel validates its slice lengths and shape arguments before
//! it touches any data, and names the offending argument.

use thiserror::Error;

/// What can go wrong when calling a kernel.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KernelError {
    /// A slice does not have the length its shape needs.
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        /// Which argument.
        what: &'static str,
        /// The expected length, with the shape it comes from (for example `"24 = [K=2, M=4, 3]"`).
        expected: String,
        /// The length that was given.
        got: usize,
    },
    /// A shape argument is out of range (an empty volume axis, sizes whose product overflows,
    /// more points than the kernel can index).
    #[error("invalid {what}: {detail}")]
    Invalid {
        /// Which argument.
        what: &'static str,
        /// What is wrong with it.
        detail: String,
    },
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, KernelError>;

/// Checks that `what` has `expected` values; `shape` describes the shape in words for the error.
pub(crate) fn check_len(
    what: &'static str,
    got: usize,
    expected: usize,
    shape: impl FnOnce() -> String,
) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(KernelError::Length { what, expected: format!("{expected} = {}", shape()), got })
    }
}

/// The product of `dims`, or an [`KernelError::Invalid`] error naming `what` if it overflows.
pub(crate) fn checked_product(what: &'static str, dims: &[usize]) -> Result<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(|| KernelError::Invalid {
        what,
        detail: format!("the product of {dims:?} overflows usize"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn length_errors_name_the_argument_and_shape() {
        assert!(check_len("sdf", 6, 6, || "[2, 3]".into()).is_ok());
        let err = check_len("sdf", 5, 6, || "[K=2, M=3]".into()).unwrap_err();
        assert_eq!(err.to_string(), "sdf: expected 6 = [K=2, M=3] values, got 5");
        assert!(matches!(
            checked_product("volume", &[usize::MAX, 2]),
            Err(KernelError::Invalid { what: "volume", .. })
        ));
        assert_eq!(checked_product("volume", &[2, 3, 4]), Ok(24));
    }
}
