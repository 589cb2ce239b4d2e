//! L-BFGS (Liu & Nocedal 1989, two-loop recursion) with the Lewis–Overton bisection line
//! search, which returns a step meeting the weak Wolfe conditions
//! `f(x + αd) ≤ f(x) + c₁ α ∇fᵀd` and `∇f(x + αd)ᵀd ≥ c₂ ∇fᵀd`
//! (robust for the nonsmooth-ish penalties of the planner).

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

/// Settings with their defaults.
#[derive(Clone, Debug)]
pub struct LbfgsSettings {
    /// Pairs kept for the Hessian approximation (default 128; long tracks like many).
    pub memory: usize,
    /// Iteration cap (default 2000).
    pub max_iterations: usize,
    /// Stop when ‖∇f‖∞ ≤ g_epsilon · max(1, ‖x‖∞) (default 1e-6).
    pub g_epsilon: f64,
    /// Stop when the cost fell by less than `delta` (relative) over the last `past`
    /// iterations (defaults 3 and 1e-6).
    pub past: usize,
    pub delta: f64,
    /// Line search: trials, sufficient decrease c₁ and curvature c₂ (defaults 64, 1e-4, 0.9).
    pub max_line_search: usize,
    pub c1: f64,
    pub c2: f64,
    /// Checked every iteration: once set, the run stops with `Cancelled` (a newer request
    /// superseded this plan). None by default.
    pub cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl Default for LbfgsSettings {
    fn default() -> Self {
        LbfgsSettings {
            memory: 128,
            max_iterations: 2000,
            g_epsilon: 1e-6,
            past: 3,
            delta: 1e-6,
            max_line_search: 64,
            c1: 1e-4,
            c2: 0.9,
            cancel: None,
        }
    }
}

/// What the optimiser found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LbfgsStatus {
    /// The gradient test passed.
    Converged,
    /// The relative cost decrease fell below `delta` (converged in cost).
    Stalled,
    MaxIterations,
    /// No step satisfied the Wolfe conditions (at a kink or a numerically flat point).
    LineSearchFailed,
    /// The cost or gradient became non-finite at the start.
    NonFinite,
    /// Stopped through `LbfgsSettings::cancel`.
    Cancelled,
}

impl LbfgsStatus {
    pub fn converged(self) -> bool {
        matches!(self, LbfgsStatus::Converged | LbfgsStatus::Stalled)
    }
}

#[derive(Clone, Copy, Debug)]
pub struct LbfgsResult {
    pub status: LbfgsStatus,
    pub iterations: usize,
    pub evaluations: usize,
    pub cost: f64,
}

/// Four partial sums: the two-loop recursion is 2 × memory dot products per iteration, a
/// quarter of stage 2's time with one serial sum (which cannot vectorise).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

fn inf_norm(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Minimise `f` from `x` in place; `f(x, grad)` returns the cost and writes the gradient.
pub fn minimize(
    x: &mut [f64],
    mut f: impl FnMut(&[f64], &mut [f64]) -> f64,
    s: &LbfgsSettings,
) -> LbfgsResult {
    let n = x.len();
    let mut g = vec![0.0; n];
    let mut fx = f(x, &mut g);
    let mut evaluations = 1;
    if !fx.is_finite() || g.iter().any(|v| !v.is_finite()) {
        return LbfgsResult {
            status: LbfgsStatus::NonFinite,
            iterations: 0,
            evaluations,
            cost: fx,
        };
    }
    let m = s.memory.max(1);
    let mut s_hist = vec![vec![0.0; n]; m];
    let mut y_hist = vec![vec![0.0; n]; m];
    let mut rho = vec![0.0; m];
    let mut alpha = vec![0.0; m];
    let (mut stored, mut head) = (0usize, 0usize);
    let mut history = vec![fx];
    let mut d: Vec<f64> = g.iter().map(|v| -v).collect();
    let mut x_new = vec![0.0; n];
    let mut g_new = vec![0.0; n];
    let mut first = true;

    for iter in 1..=s.max_iterations {
        if s.cancel
            .as_ref()
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
        {
            return LbfgsResult {
                status: LbfgsStatus::Cancelled,
                iterations: iter - 1,
                evaluations,
                cost: fx,
            };
        }
        if inf_norm(&g) <= s.g_epsilon * inf_norm(x).max(1.0) {
            return LbfgsResult {
                status: LbfgsStatus::Converged,
                iterations: iter - 1,
                evaluations,
                cost: fx,
            };
        }
        let dg0 = dot(&g, &d);
        if dg0 >= 0.0 {
            // Not a descent direction (numerical trouble): restart from steepest descent.
            d.iter_mut().zip(&g).for_each(|(di, gi)| *di = -gi);
            stored = 0;
        }
        let dg0 = dot(&g, &d);
        // Lewis–Overton: bisect on [lo, hi], expand while the curvature condition fails.
        let mut step = if first {
            1.0 / inf_norm(&d).max(1e-12)
        } else {
            1.0
        };
        first = false;
        let (mut lo, mut hi) = (0.0, f64::INFINITY);
        let mut accepted = None;
        for _ in 0..s.max_line_search {
            // Element-wise loops over zipped slices: no bounds checks, so they vectorise
            // (same arithmetic per element, so the same results).
            for ((xn, xi), di) in x_new.iter_mut().zip(x.iter()).zip(&d) {
                *xn = xi + step * di;
            }
            let f_new = f(&x_new, &mut g_new);
            evaluations += 1;
            if !f_new.is_finite() || f_new > fx + s.c1 * step * dg0 {
                hi = step;
            } else if dot(&g_new, &d) < s.c2 * dg0 {
                lo = step;
            } else {
                accepted = Some(f_new);
                break;
            }
            step = if hi.is_finite() {
                0.5 * (lo + hi)
            } else {
                2.0 * step
            };
            if hi.is_finite() && hi - lo < 1e-16 * hi.max(1.0) {
                break;
            }
        }
        let Some(f_new) = accepted else {
            return LbfgsResult {
                status: LbfgsStatus::LineSearchFailed,
                iterations: iter,
                evaluations,
                cost: fx,
            };
        };
        // Curvature pair.
        let slot = head;
        for (si, (xn, xi)) in s_hist[slot].iter_mut().zip(x_new.iter().zip(x.iter())) {
            *si = xn - xi;
        }
        for (yi, (gn, gi)) in y_hist[slot].iter_mut().zip(g_new.iter().zip(g.iter())) {
            *yi = gn - gi;
        }
        let ys = dot(&y_hist[slot], &s_hist[slot]);
        let yy = dot(&y_hist[slot], &y_hist[slot]);
        x.copy_from_slice(&x_new);
        g.copy_from_slice(&g_new);
        fx = f_new;
        history.push(fx);
        if ys > 1e-16 * yy.max(1e-300) && ys > 0.0 {
            rho[slot] = 1.0 / ys;
            head = (head + 1) % m;
            stored = (stored + 1).min(m);
        }
        if history.len() > s.past {
            let old = history[history.len() - 1 - s.past];
            if (old - fx) / fx.abs().max(1.0) < s.delta {
                return LbfgsResult {
                    status: LbfgsStatus::Stalled,
                    iterations: iter,
                    evaluations,
                    cost: fx,
                };
            }
        }
        // Two-loop recursion: d = −H g.
        d.iter_mut().zip(&g).for_each(|(di, gi)| *di = -gi);
        for k in 0..stored {
            let j = (head + m - 1 - k) % m;
            alpha[j] = rho[j] * dot(&s_hist[j], &d);
            let a = alpha[j];
            for (di, yi) in d.iter_mut().zip(&y_hist[j]) {
                *di -= a * yi;
            }
        }
        if stored > 0 {
            let j = (head + m - 1) % m;
            let gamma = 1.0 / (rho[j] * dot(&y_hist[j], &y_hist[j]));
            d.iter_mut().for_each(|v| *v *= gamma);
        }
        for k in (0..stored).rev() {
            let j = (head + m - 1 - k) % m;
            let beta = rho[j] * dot(&y_hist[j], &d);
            let c = alpha[j] - beta;
            for (di, si) in d.iter_mut().zip(&s_hist[j]) {
                *di += c * si;
            }
        }
    }
    LbfgsResult {
        status: LbfgsStatus::MaxIterations,
        iterations: s.max_iterations,
        evaluations,
        cost: fx,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimizes_the_rosenbrock_function() {
        let mut x = vec![-1.2, 1.0, -1.2, 1.0];
        let r = minimize(
            &mut x,
            |x, g| {
                let mut f = 0.0;
                g.iter_mut().for_each(|v| *v = 0.0);
                for i in (0..x.len()).step_by(2) {
                    let (a, b) = (x[i], x[i + 1]);
                    f += 100.0 * (b - a * a).powi(2) + (1.0 - a).powi(2);
                    g[i] += -400.0 * a * (b - a * a) - 2.0 * (1.0 - a);
                    g[i + 1] += 200.0 * (b - a * a);
                }
                f
            },
            &LbfgsSettings {
                delta: 0.0,
                g_epsilon: 1e-9,
                ..Default::default()
            },
        );
        assert_eq!(r.status, LbfgsStatus::Converged, "{r:?}");
        assert!(x.iter().all(|v| (v - 1.0).abs() < 1e-6), "{x:?}");
    }

    #[test]
    fn reports_the_iteration_cap() {
        let mut x = vec![3.0; 10];
        let r = minimize(
            &mut x,
            |x, g| {
                for i in 0..x.len() {
                    g[i] = 2.0 * (i + 1) as f64 * x[i];
                }
                x.iter()
                    .enumerate()
                    .map(|(i, v)| (i + 1) as f64 * v * v)
                    .sum()
            },
            &LbfgsSettings {
                max_iterations: 2,
                delta: 0.0,
                ..Default::default()
            },
        );
        assert_eq!(r.status, LbfgsStatus::MaxIterations);
    }

    #[test]
    fn non_finite_start_is_reported() {
        let mut x = vec![1.0];
        let r = minimize(
            &mut x,
            |_, g| {
                g[0] = 0.0;
                f64::NAN
            },
            &LbfgsSettings::default(),
        );
        assert_eq!(r.status, LbfgsStatus::NonFinite);
    }
}
