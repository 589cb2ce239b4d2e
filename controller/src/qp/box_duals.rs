//! The interior point's slacks and duals of the box constraints: one block per bounded
//! vector (the inputs of every stage, the states of stages 1..N), the barrier's diagonal
//! and gradient they add to the Riccati step, their step-back from it, and the
//! fraction-to-boundary step length.

use super::QpData;
use nalgebra::SVector;

/// Slack and dual pairs of one box constraint block.
#[derive(Clone, Debug)]
pub(super) struct BoxDuals<const D: usize> {
    pub(super) lo_s: SVector<f64, D>,
    pub(super) lo_l: SVector<f64, D>,
    pub(super) hi_s: SVector<f64, D>,
    pub(super) hi_l: SVector<f64, D>,
    pub(super) has_lo: SVector<f64, D>,
    pub(super) has_hi: SVector<f64, D>,
    /// Complementarity targets of the Newton step (0 for the predictor, σμ − Δs Δλ for the
    /// corrector of Mehrotra's method).
    pub(super) tgt_lo: SVector<f64, D>,
    pub(super) tgt_hi: SVector<f64, D>,
}

/// One block's primal point, its Newton step and its bounds.
pub(super) struct BlockStep<'a, const D: usize> {
    pub(super) z: &'a SVector<f64, D>,
    pub(super) dz: SVector<f64, D>,
    pub(super) lo: &'a SVector<f64, D>,
    pub(super) hi: &'a SVector<f64, D>,
}

/// All bounded blocks of one kind — the inputs of stages 0..N, or the states of nodes 1..=N —
/// with the Newton point `zn`, so every per-block sweep of the interior point is one loop.
pub(super) struct Family<'a, const D: usize> {
    pub(super) z: &'a [SVector<f64, D>],
    pub(super) zn: &'a [SVector<f64, D>],
    pub(super) lo: &'a [SVector<f64, D>],
    pub(super) hi: &'a [SVector<f64, D>],
}

impl<'a, const D: usize> Family<'a, D> {
    pub(super) fn block(&self, k: usize) -> BlockStep<'a, D> {
        BlockStep {
            z: &self.z[k],
            dz: self.zn[k] - self.z[k],
            lo: &self.lo[k],
            hi: &self.hi[k],
        }
    }
}

/// The input family and the state family (x0 is fixed and carries no bounds).
pub(super) fn families<'a, const NX: usize, const NU: usize>(
    u: &'a [SVector<f64, NU>],
    un: &'a [SVector<f64, NU>],
    x: &'a [SVector<f64, NX>],
    xn: &'a [SVector<f64, NX>],
    d: &'a QpData<NX, NU>,
) -> (Family<'a, NU>, Family<'a, NX>) {
    (
        Family {
            z: u,
            zn: un,
            lo: &d.u_lo,
            hi: &d.u_hi,
        },
        Family {
            z: &x[1..],
            zn: &xn[1..],
            lo: &d.x_lo[1..],
            hi: &d.x_hi[1..],
        },
    )
}

impl<const D: usize> BoxDuals<D> {
    pub(super) fn new() -> Self {
        let z = SVector::zeros();
        BoxDuals {
            lo_s: z,
            lo_l: z,
            hi_s: z,
            hi_l: z,
            has_lo: z,
            has_hi: z,
            tgt_lo: z,
            tgt_hi: z,
        }
    }

    /// Newton directions (Δs_lo, Δλ_lo, Δs_hi, Δλ_hi) of element i for the target σμ:
    /// Δs follows from the linearised slack definition, Δλ from `s λ = σ μ`.
    pub(super) fn directions(&self, st: &BlockStep<D>, i: usize) -> [f64; 4] {
        let mut out = [0.0; 4];
        if self.has_lo[i] > 0.0 {
            let ds = st.dz[i] + st.z[i] - st.lo[i] - self.lo_s[i];
            out[0] = ds;
            out[1] =
                (self.tgt_lo[i] - self.lo_s[i] * self.lo_l[i] - self.lo_l[i] * ds) / self.lo_s[i];
        }
        if self.has_hi[i] > 0.0 {
            let ds = -st.dz[i] + st.hi[i] - st.z[i] - self.hi_s[i];
            out[2] = ds;
            out[3] =
                (self.tgt_hi[i] - self.hi_s[i] * self.hi_l[i] - self.hi_l[i] * ds) / self.hi_s[i];
        }
        out
    }

    /// Shrink the primal and dual step lengths so slacks and duals stay positive.
    pub(super) fn limit_steps(&self, st: &BlockStep<D>, tau: f64, a_p: &mut f64, a_d: &mut f64) {
        for i in 0..D {
            let [dsl, dll, dsh, dlh] = self.directions(st, i);
            for (v, dv, primal) in [
                (self.lo_s[i], dsl, true),
                (self.lo_l[i], dll, false),
                (self.hi_s[i], dsh, true),
                (self.hi_l[i], dlh, false),
            ] {
                if dv < 0.0 {
                    let a = if primal { &mut *a_p } else { &mut *a_d };
                    *a = a.min(-tau * v / dv);
                }
            }
        }
    }

    pub(super) fn apply(&mut self, st: &BlockStep<D>, a_p: f64, a_d: f64) {
        for i in 0..D {
            let [dsl, dll, dsh, dlh] = self.directions(st, i);
            self.lo_s[i] += a_p * dsl;
            self.lo_l[i] += a_d * dll;
            self.hi_s[i] += a_p * dsh;
            self.hi_l[i] += a_d * dlh;
        }
    }

    /// Σ of the complementarity products after a step `a` (for Mehrotra's μ_aff).
    pub(super) fn complementarity_after(&self, st: &BlockStep<D>, a: f64) -> f64 {
        let mut sum = 0.0;
        for i in 0..D {
            let [dsl, dll, dsh, dlh] = self.directions(st, i);
            if self.has_lo[i] > 0.0 {
                sum += (self.lo_s[i] + a * dsl) * (self.lo_l[i] + a * dll);
            }
            if self.has_hi[i] > 0.0 {
                sum += (self.hi_s[i] + a * dsh) * (self.hi_l[i] + a * dlh);
            }
        }
        sum
    }

    /// Corrector targets σμ − Δs_aff Δλ_aff from the affine directions.
    pub(super) fn set_corrector(&mut self, st: &BlockStep<D>, smu: f64) {
        for i in 0..D {
            let [dsl, dll, dsh, dlh] = self.directions(st, i);
            self.tgt_lo[i] = smu - dsl * dll;
            self.tgt_hi[i] = smu - dsh * dlh;
        }
    }
}
