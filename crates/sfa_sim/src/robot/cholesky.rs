//! The one linear solve the simulator needs, below the model and its parameters that both use it.

use super::{Arr, Mat};

/// Solve `m x = b` for symmetric positive definite `m` (its leading n x n block), in place: the
/// lower triangle of `m` becomes its Cholesky factor, `b` the solution. Returns false (and
/// leaves `b` unspecified) if `m` is not positive definite.
pub(super) fn cholesky_solve(n: usize, m: &mut Mat, b: &mut Arr) -> bool {
    for j in 0..n {
        let mut d = m[j][j];
        for k in 0..j {
            d -= m[j][k] * m[j][k];
        }
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        m[j][j] = d;
        for i in j + 1..n {
            let mut s = m[i][j];
            for k in 0..j {
                s -= m[i][k] * m[j][k];
            }
            m[i][j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= m[i][k] * b[k];
        }
        b[i] = s / m[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= m[k][i] * b[k];
        }
        b[i] = s / m[i][i];
    }
    true
}
