//! Integer arguments from Python, checked in one place (`int_arg` and its kin).

use pyo3::prelude::*;
use pyo3::types::PyBool;

use crate::errors::field_error;

/// The integer types an argument is converted to, with their range.
pub(crate) trait IntType: TryFrom<i128> {
    const MIN: i128;
    const MAX: i128;
    const BITS: u32;
}

macro_rules! int_types {
    ($($t:ty),*) => {$(
        impl IntType for $t {
            const MIN: i128 = <$t>::MIN as i128;
            const MAX: i128 = <$t>::MAX as i128;
            const BITS: u32 = <$t>::BITS;
        }
    )*};
}
int_types!(u8, u16, u32, u64, usize, i32, i64);

/// `obj` as a `T`, anywhere in `T`'s range: "[0, 2^64)" for a u64, "[-2^63, 2^63)" for an i64.
///
/// pyo3's own extraction into `u64`, `u16`, `usize`... raises `OverflowError` or `TypeError` for
/// -1, 2**64, 1.5 or "3"; every integer a user passes (SimPlant's seed, the serial and emulator
/// options, the loop's real-time options) goes through here instead, so each bad value is a
/// `ConfigError` naming the argument, with one rule: an `int` (or an object with `__index__`,
/// such as a numpy integer) within the range, and not a `bool` (`seed=True` is a slip, not 1).
pub(crate) fn int_arg<T: IntType>(obj: &Bound<'_, PyAny>, field: &str) -> PyResult<T> {
    let range = if T::MIN == 0 {
        format!("[0, 2^{})", T::BITS)
    } else {
        format!("[-2^{}, 2^{})", T::BITS - 1, T::BITS - 1)
    };
    checked(obj, field, T::MIN, T::MAX, &range)
}

/// `int_arg`, or `default` where Python passed None.
pub(crate) fn int_arg_or<T: IntType>(
    obj: Option<&Bound<'_, PyAny>>,
    field: &str,
    default: T,
) -> PyResult<T> {
    obj.map_or(Ok(default), |obj| int_arg(obj, field))
}

/// `obj` as a `T` within [lo, hi] (a subrange of `T`'s).
pub(crate) fn int_arg_in<T: IntType>(
    obj: &Bound<'_, PyAny>,
    field: &str,
    lo: T,
    hi: T,
) -> PyResult<T>
where
    i128: From<T>,
{
    let (lo, hi) = (i128::from(lo), i128::from(hi));
    checked(obj, field, lo, hi, &format!("[{lo}, {hi}]"))
}

fn checked<T: IntType>(
    obj: &Bound<'_, PyAny>,
    field: &str,
    lo: i128,
    hi: i128,
    range: &str,
) -> PyResult<T> {
    let value = if obj.is_instance_of::<PyBool>() {
        None
    } else {
        // ints and __index__ objects; a float, a str or an int past i128 fails
        obj.extract::<i128>().ok()
    };
    value
        .filter(|v| (lo..=hi).contains(v))
        .and_then(|v| T::try_from(v).ok())
        .ok_or_else(|| {
            field_error(
                obj.py(),
                field,
                format!("must be an integer in {range}; got {}", shown(obj)),
            )
        })
}

/// A short repr of what was passed (an enormous int or string is cut).
fn shown(obj: &Bound<'_, PyAny>) -> String {
    let text = obj
        .repr()
        .map(|r| r.to_string())
        .unwrap_or_else(|_| "?".to_string());
    match text.char_indices().nth(40) {
        Some((cut, _)) => format!("{}...", &text[..cut]),
        None => text,
    }
}
