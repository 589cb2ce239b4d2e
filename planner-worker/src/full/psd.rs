//! The projection of a symmetric matrix onto the positive semidefinite cone, the stage-wise
//! Hessian regularisation of structured NLP solvers (acados calls it `PROJECT`).
//!
//! The interior point method's Newton step needs the KKT matrix's inertia right: a Hessian
//! positive definite on the null space of the constraints. Where it is not, one δ_w on the
//! whole diagonal (Wächter & Biegler 2006) damps every stage's step for the negative
//! curvature of a few. Projecting each stage's block instead keeps the exact Newton step of
//! the stages that are convex and gives the others the nearest convex model: the problem and
//! its solution are the same, only the model of the step differs.

use nalgebra::DMatrix;

/// The symmetric `m` with its negative eigenvalues set to zero: the nearest positive
/// semidefinite matrix in the Frobenius norm. `m` itself when it has none.
pub fn project_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = nalgebra::SymmetricEigen::new(m.clone());
    if eig.eigenvalues.iter().all(|l| *l >= 0.0) {
        return m.clone();
    }
    let clamped = eig.eigenvalues.map(|l| l.max(0.0));
    &eig.eigenvectors * DMatrix::from_diagonal(&clamped) * eig.eigenvectors.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_convex_matrix_is_kept_and_a_saddle_loses_only_its_negative_curvature() {
        let convex = DMatrix::from_row_slice(3, 3, &[2.0, 1.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.5]);
        assert_eq!(project_psd(&convex), convex);
        // [[1, 2], [2, 1]] has eigenvalues 3 and −1: only the 3 along (1, 1)/√2 stays.
        let saddle = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.5]);
        let expected =
            DMatrix::from_row_slice(3, 3, &[1.5, 1.5, 0.0, 1.5, 1.5, 0.0, 0.0, 0.0, 0.5]);
        let p = project_psd(&saddle);
        assert!((&p - &expected).norm() < 1e-12, "{p}");
        // What was added is itself positive semidefinite.
        assert!((&p - &saddle).symmetric_eigenvalues().min() >= -1e-12);
    }
}
