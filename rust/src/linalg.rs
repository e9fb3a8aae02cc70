//! Dense linear-algebra helpers on faer, always sequential (`Par::Seq`). Parallelism is rayon
//! tasks over fixed pieces of work: the batch engine's tests, and inside one test the fixed
//! column and row blocks of R K R (`PARALLEL_BLOCK`). The pieces never depend on the thread
//! count and each runs sequential faer, so results are bit-identical for any thread count.
use crate::error::{check_cancel, FocusError, Result};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Clears the upper halves of the vector registers (`vzeroupper`) when the CPU has AVX.
///
/// faer's AVX-512 kernels return with that state dirty, and glibc's scalar `exp` then runs about
/// 25 times slower on this project's Xeon (measured: 6 ns -> 150 ns per call after one matmul,
/// back to 6 ns after this call), which made the kernel builds and the GP fit exp-bound. Call it
/// before a loop of libm calls that may follow faer work on the same thread. It changes no
/// value: code compiled without AVX holds nothing in those register halves.
#[inline]
pub fn clear_upper_vector_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX is present (checked above), and vzeroupper touches only register state
            // that no live value of this (non-AVX) code occupies.
            unsafe { std::arch::x86_64::_mm256_zeroupper() }
        }
    }
}

/// Lower Cholesky factor L of a symmetric positive definite `m` (only its lower triangle is
/// read), in place. `what` names the matrix in the error.
pub fn cholesky_in_place(m: &mut Mat<f64>, what: &str) -> Result<()> {
    cholesky_in_place_cancellable(m, what, &AtomicBool::new(false))
}

/// [`cholesky_in_place`] that stops with [`FocusError::Interrupted`] soon after `cancel` is
/// set: it is polled before every column panel (see [`cholesky_in_panels`]), a fraction of a
/// second each at n = 10,000, so Ctrl-C does not wait for the whole n^3 / 3 factorisation.
/// Once interrupted, `m` holds a partial factor and is of no use.
pub fn cholesky_in_place_cancellable(
    m: &mut Mat<f64>,
    what: &str,
    cancel: &AtomicBool,
) -> Result<()> {
    cholesky_in_panels(m.as_mut(), what, cancel, &mut |_| {})
}

/// faer's own LLT, bit for bit, with its top-level panel loop unrolled here so that `cancel`
/// can be polled between panels.
///
/// faer 0.24's factorisation is right-looking and recursive: above the recursion threshold
/// it takes panels of min(next_power_of_two(n) / 2, block size) columns and, for each,
/// factors the diagonal block (recursing), solves the panel below it against that block and
/// subtracts the panel's Gram matrix from the trailing lower triangle. The same three
/// sequential faer calls, on the same blocks, in the same order, give the same bits; the
/// diagonal block goes through faer's public LLT with the same parameters, which recurses
/// exactly as faer's inner call would (a block of at most the block size splits the same
/// way under either). `after_panel(columns_done)` runs after each panel (the tests count them).
fn cholesky_in_panels(
    mut a: MatMut<'_, f64>,
    what: &str,
    cancel: &AtomicBool,
    after_panel: &mut dyn FnMut(usize),
) -> Result<()> {
    use faer::linalg::cholesky::llt::factor::{self, LltParams};
    use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
    use faer::prelude::{Reborrow, ReborrowMut};
    let n = a.nrows();
    let params: faer::Spec<LltParams, f64> = Default::default();
    let panel = if n <= params.recursion_threshold {
        n.max(1)
    } else {
        (n.next_power_of_two() / 2).min(params.block_size)
    };
    let mut buf = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
        panel,
        Par::Seq,
        Default::default(),
    ));
    let mut j = 0;
    while j < n {
        check_cancel(cancel)?;
        let w = panel.min(n - j);
        let (mut a00, _, mut a10, mut a11) = a.rb_mut().get_mut(j.., j..).split_at_mut(w, w);
        factor::cholesky_in_place(
            a00.rb_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        )
        .map_err(|factor::LltError::NonPositivePivot { index }| {
            let e = factor::LltError::NonPositivePivot { index: j + index };
            FocusError::Numerical(format!("Cholesky factorisation of {what} failed: {e:?}"))
        })?;
        solve_lower_triangular_in_place(
            a00.rb().conjugate(),
            a10.rb_mut().transpose_mut(),
            Par::Seq,
        );
        triangular::matmul(
            a11.rb_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            a10.rb(),
            BlockStructure::Rectangular,
            a10.rb().adjoint(),
            BlockStructure::Rectangular,
            -1.0,
            Par::Seq,
        );
        j += w;
        after_panel(j);
    }
    Ok(())
}

/// Lower Cholesky factor of `k + eps I` (`k` consumed; only its lower triangle is read).
pub fn regularised_cholesky(k: Mat<f64>, eps: f64, what: &str) -> Result<Mat<f64>> {
    regularised_cholesky_cancellable(k, eps, what, &AtomicBool::new(false))
}

/// [`regularised_cholesky`] polling `cancel` between the factorisation's panels.
pub fn regularised_cholesky_cancellable(
    mut k: Mat<f64>,
    eps: f64,
    what: &str,
    cancel: &AtomicBool,
) -> Result<Mat<f64>> {
    for t in 0..k.nrows() {
        k[(t, t)] += eps;
    }
    cholesky_in_place_cancellable(&mut k, what, cancel)?;
    Ok(k)
}

/// `dst = alpha * lhs * rhs` reading/writing only the given block structures (sequential).
fn product(
    dst: MatMut<'_, f64>,
    dst_structure: BlockStructure,
    (lhs, lhs_structure): (MatRef<'_, f64>, BlockStructure),
    (rhs, rhs_structure): (MatRef<'_, f64>, BlockStructure),
    alpha: f64,
) {
    triangular::matmul(
        dst,
        dst_structure,
        Accum::Replace,
        lhs,
        lhs_structure,
        rhs,
        rhs_structure,
        alpha,
        Par::Seq,
    );
}

/// The kernel-regression operator R = eps (K + eps I)^-1, held as L, the lower Cholesky factor
/// of K + eps I (R = eps L^-T L^-1). Products with R are triangular solves: R K R costs about
/// 1.33 n^3 multiply-adds with the Cholesky route below (K's factor n^3/6, L^-1 C n^3/6, L^-T
/// n^3/2, E E^T n^3/2), against 2 n^3 for an explicit inverse and a symmetric sandwich.
pub struct RegressionOperator {
    /// Shared, so that a detached job (see [`run_interruptible`]) reads it without a copy.
    chol: Arc<Mat<f64>>,
    eps: f64,
    /// The explicit R, formed on first use only (the exact path and the fallback need it, once
    /// for A and again for B on the exact path); shared with the detached products as `chol`.
    full: std::cell::OnceCell<Arc<Mat<f64>>>,
}

impl RegressionOperator {
    /// Factors `k + eps I` (`k` consumed; only its lower triangle is read). `what` names the
    /// matrix in the error.
    pub fn new(k: Mat<f64>, eps: f64, what: &str) -> Result<Self> {
        Self::new_cancellable(k, eps, what, &AtomicBool::new(false))
    }

    /// [`RegressionOperator::new`] polling `cancel` between the factorisation's panels.
    pub fn new_cancellable(k: Mat<f64>, eps: f64, what: &str, cancel: &AtomicBool) -> Result<Self> {
        Ok(Self {
            chol: Arc::new(regularised_cholesky_cancellable(k, eps, what, cancel)?),
            eps,
            full: std::cell::OnceCell::new(),
        })
    }

    /// R P = eps L^-T (L^-1 P) for a tall P (n x r).
    pub fn apply(&self, p: MatRef<'_, f64>) -> Mat<f64> {
        let mut out = p.to_owned();
        cholesky_solve_in_place(&self.chol, &mut out);
        scale_in_place(&mut out, self.eps);
        out
    }

    /// [`RegressionOperator::apply`] (`p` consumed, solved in place) through
    /// [`run_interruptible`]: the two triangular solves (n^2 r multiply-adds, seconds at n =
    /// 6000 and r = 200) are one faer call each, with no step boundary to poll at.
    pub fn apply_cancellable(&self, p: Mat<f64>, cancel: &AtomicBool) -> Result<Mat<f64>> {
        let (chol, eps) = (Arc::clone(&self.chol), self.eps);
        let (n, r) = (p.nrows() as f64, p.ncols() as f64);
        // The order of the n^3 problem of the same cost.
        let order = (n * n * r).cbrt() as usize;
        run_interruptible(order, "the solves R P", cancel, move || {
            let mut out = p;
            cholesky_solve_in_place(&chol, &mut out);
            scale_in_place(&mut out, eps);
            Ok(out)
        })
    }

    /// The explicit symmetric R (computed once, then kept).
    pub fn full(&self) -> &Mat<f64> {
        self.full.get_or_init(|| Arc::new(self.explicit()))
    }

    fn explicit(&self) -> Mat<f64> {
        explicit_inverse(self.factor(), self.eps)
    }

    /// L, the lower Cholesky factor of K + eps I.
    fn factor(&self) -> MatRef<'_, f64> {
        Mat::as_ref(&self.chol)
    }

    /// [`RegressionOperator::full`] through [`run_interruptible`] (the job shares the factor)
    /// when R is not formed yet.
    fn full_cancellable(&self, cancel: &AtomicBool) -> Result<Arc<Mat<f64>>> {
        if let Some(r) = self.full.get() {
            return Ok(Arc::clone(r));
        }
        let (chol, eps) = (Arc::clone(&self.chol), self.eps);
        let r = run_interruptible(chol.nrows(), "the explicit R", cancel, move || {
            Ok(explicit_inverse(Mat::as_ref(&chol), eps))
        })?;
        Ok(Arc::clone(self.full.get_or_init(|| Arc::new(r))))
    }

    /// R K R for a symmetric positive semi-definite K (consumed).
    ///
    /// With C = [`jittered_factor`] of K, E = eps L^-T (L^-1 C) and R K R = E E^T; L^-1 C is
    /// lower triangular, so its solve skips the zero blocks. `exact` (or a failed
    /// factorisation) takes the explicit route R (K R), round-off identical to the reference's
    /// algebra.
    pub fn sandwich(&self, k: Mat<f64>, exact: bool) -> Mat<f64> {
        if exact {
            return self.explicit_sandwich(k);
        }
        self.sandwich_from_factor(jittered_factor(k))
    }

    /// [`RegressionOperator::sandwich`] polling `cancel` between blocks (see
    /// [`RegressionOperator::sandwich_from_factor_cancellable`]).
    pub fn sandwich_cancellable(
        &self,
        k: Mat<f64>,
        exact: bool,
        cancel: &AtomicBool,
    ) -> Result<Mat<f64>> {
        if exact {
            return self.explicit_sandwich_cancellable(k, cancel);
        }
        let factored = jittered_factor_cancellable(k, cancel)?;
        self.sandwich_from_factor_cancellable(factored, cancel)
    }

    /// R K R from the outcome of [`jittered_factor`] (consumed): from C, E = L^-T (L^-1 C) in
    /// place, then eps^2 E E^T; from K (the factorisation failed), the explicit route.
    pub fn sandwich_from_factor(&self, factored: JitteredFactor) -> Mat<f64> {
        self.sandwich_skipping_on(factored, &AtomicBool::new(false))
    }

    /// [`RegressionOperator::sandwich_from_factor`] that stops with
    /// [`FocusError::Interrupted`] soon after `cancel` is set: it is polled before every column
    /// block of the solves and every row block of E E^T (a fraction of a second each at
    /// n = 6000), so Ctrl-C does not wait for the whole n^3 product.
    pub fn sandwich_from_factor_cancellable(
        &self,
        factored: JitteredFactor,
        cancel: &AtomicBool,
    ) -> Result<Mat<f64>> {
        if let JitteredFactor::Unfactored(k) = factored {
            return self.explicit_sandwich_cancellable(k, cancel);
        }
        let out = self.sandwich_skipping_on(factored, cancel);
        // Once `cancel` is set the remaining blocks were skipped: `out` is incomplete.
        check_cancel(cancel)?;
        Ok(out)
    }

    /// The factor route with every block skipped once `cancel` is set (the result is then
    /// incomplete; the cancellable caller discards it).
    fn sandwich_skipping_on(&self, factored: JitteredFactor, cancel: &AtomicBool) -> Mat<f64> {
        match factored {
            JitteredFactor::Factor(mut c) => {
                self.solve_factor_in_place(c.as_mut(), cancel);
                if cancel.load(Ordering::Relaxed) {
                    return c;
                }
                lower_gram_in_blocks_skipping_on(c.as_ref(), self.eps * self.eps, cancel)
            }
            JitteredFactor::Unfactored(k) => self.explicit_sandwich(k),
        }
    }

    /// R K R by the explicit R: R (K R), as the reference computes it.
    pub fn explicit_sandwich(&self, k: Mat<f64>) -> Mat<f64> {
        sandwich(self.full().as_ref(), k.as_ref())
    }

    /// [`RegressionOperator::explicit_sandwich`] through [`run_interruptible`] (the forming of
    /// R, then the two n^3 products; the job shares R, it does not copy it).
    pub fn explicit_sandwich_cancellable(
        &self,
        k: Mat<f64>,
        cancel: &AtomicBool,
    ) -> Result<Mat<f64>> {
        let r = self.full_cancellable(cancel)?;
        run_interruptible(k.nrows(), "the product R K R", cancel, move || {
            Ok(sandwich(Mat::as_ref(&r), k.as_ref()))
        })
    }

    /// E = L^-T (L^-1 C) in place, C lower triangular. Column blocks are independent, so they
    /// are rayon tasks (faer sequential in each; the blocks do not depend on the thread count,
    /// so neither do the values). Columns j0.. of C are zero above row j0: the first solve of a
    /// block only runs on the trailing rows.
    fn solve_factor_in_place(&self, c: MatMut<'_, f64>, cancel: &AtomicBool) {
        use faer::linalg::triangular_solve::{
            solve_lower_triangular_in_place, solve_upper_triangular_in_place,
        };
        let n = c.nrows();
        let l = self.factor();
        column_blocks_mut(c, PARALLEL_BLOCK)
            .into_par_iter()
            .for_each(|(j0, mut block)| {
                if cancel.load(Ordering::Relaxed) {
                    return;
                }
                let w = block.ncols();
                solve_lower_triangular_in_place(
                    l.submatrix(j0, j0, n - j0, n - j0),
                    block.as_mut().submatrix_mut(j0, 0, n - j0, w),
                    Par::Seq,
                );
                solve_upper_triangular_in_place(l.transpose(), block, Par::Seq);
            });
    }
}

/// R = eps L^-T L^-1 from the lower Cholesky factor L of K + eps I.
fn explicit_inverse(chol: MatRef<'_, f64>, eps: f64) -> Mat<f64> {
    let n = chol.nrows();
    let mut linv = Mat::<f64>::zeros(n, n);
    faer::linalg::triangular_inverse::invert_lower_triangular(linv.as_mut(), chol, Par::Seq);
    let mut out = Mat::<f64>::zeros(n, n);
    product(
        out.as_mut(),
        BlockStructure::TriangularLower,
        (linv.as_ref().transpose(), BlockStructure::TriangularUpper),
        (linv.as_ref(), BlockStructure::TriangularLower),
        eps,
    );
    mirror_lower(&mut out);
    out
}

/// What [`jittered_factor`] gives back: the factor, or K itself (unchanged) when it is not
/// factorable or the caller wants the explicit route; [`RegressionOperator::sandwich_from_factor`]
/// takes either.
pub enum JitteredFactor {
    /// C, lower triangular, with C C^T = K + delta I.
    Factor(Mat<f64>),
    /// K as given.
    Unfactored(Mat<f64>),
}

/// The lower Cholesky factor C of K + delta I with the upper triangle cleared (K consumed),
/// delta = 1e-12 tr K: a centred kernel is singular, and the jitter moves R K R by at most
/// delta, about 1e-12 relative. When the factorisation fails, K comes back unchanged.
pub fn jittered_factor(k: Mat<f64>) -> JitteredFactor {
    crate::error::uninterruptible(|cancel| jittered_factor_cancellable(k, cancel))
}

/// [`jittered_factor`] polling `cancel` between the factorisation's panels; once it is set,
/// [`FocusError::Interrupted`] (K, partly factored, is dropped).
pub fn jittered_factor_cancellable(mut k: Mat<f64>, cancel: &AtomicBool) -> Result<JitteredFactor> {
    let n = k.nrows();
    let diagonal: Vec<f64> = (0..n).map(|t| k[(t, t)]).collect();
    let delta = 1e-12 * diagonal.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    for t in 0..n {
        k[(t, t)] += delta;
    }
    match cholesky_in_place_cancellable(&mut k, "K + delta I", cancel) {
        Err(FocusError::Interrupted) => return Err(FocusError::Interrupted),
        Err(_) => {
            // The factorisation wrote only the lower triangle: K comes back from the upper one.
            for j in 0..n {
                k[(j, j)] = diagonal[j];
                for i in (j + 1)..n {
                    k[(i, j)] = k[(j, i)];
                }
            }
            return Ok(JitteredFactor::Unfactored(k));
        }
        Ok(()) => {}
    }
    for j in 1..n {
        k.col_as_slice_mut(j)[..j].iter_mut().for_each(|v| *v = 0.0);
    }
    Ok(JitteredFactor::Factor(k))
}

/// Width of the row and column blocks that one test's large products are split into (rayon
/// tasks; fixed, so results do not depend on the thread count).
const PARALLEL_BLOCK: usize = 256;

/// (first column, view) of consecutive column blocks of `m`, `width` wide (the last narrower).
fn column_blocks_mut(m: MatMut<'_, f64>, width: usize) -> Vec<(usize, MatMut<'_, f64>)> {
    let mut blocks = Vec::with_capacity(m.ncols().div_ceil(width.max(1)));
    let mut rest = m;
    let mut j0 = 0;
    while rest.ncols() > 0 {
        let w = width.min(rest.ncols());
        let (head, tail) = rest.split_at_col_mut(w);
        blocks.push((j0, head));
        j0 += w;
        rest = tail;
    }
    blocks
}

/// `scale * E E^T` (symmetric, n x n). Row blocks I of the lower part (E_I E_{0..start(I)}^T and
/// the lower triangle of E_I E_I^T) are independent rayon tasks (sequential faer each); the
/// upper triangle is mirrored at the end.
pub fn lower_gram_in_blocks(e: MatRef<'_, f64>, scale: f64) -> Mat<f64> {
    lower_gram_in_blocks_skipping_on(e, scale, &AtomicBool::new(false))
}

/// [`lower_gram_in_blocks`] with the row blocks still to run skipped once `cancel` is set.
fn lower_gram_in_blocks_skipping_on(
    e: MatRef<'_, f64>,
    scale: f64,
    cancel: &AtomicBool,
) -> Mat<f64> {
    let n = e.nrows();
    let mut out = Mat::<f64>::zeros(n, n);
    // Column blocks of the transposed view are the row blocks of `out`.
    column_blocks_mut(out.as_mut().transpose_mut(), PARALLEL_BLOCK)
        .into_par_iter()
        .for_each(|(i0, block_t)| {
            if cancel.load(Ordering::Relaxed) {
                return;
            }
            let block = block_t.transpose_mut();
            let h = block.nrows();
            let rows = e.subrows(i0, h);
            let (left, diagonal) = block.split_at_col_mut(i0);
            faer::linalg::matmul::matmul(
                left,
                Accum::Replace,
                rows,
                e.subrows(0, i0).transpose(),
                scale,
                Par::Seq,
            );
            product(
                diagonal.submatrix_mut(0, 0, h, h),
                BlockStructure::TriangularLower,
                (rows, BlockStructure::Rectangular),
                (rows.transpose(), BlockStructure::Rectangular),
                scale,
            );
        });
    mirror_lower(&mut out);
    out
}

/// `m *= s`, column by column.
pub(crate) fn scale_in_place(m: &mut Mat<f64>, s: f64) {
    for c in 0..m.ncols() {
        m.col_as_slice_mut(c).iter_mut().for_each(|v| *v *= s);
    }
}

/// Solves M X = B in place for X, given the lower Cholesky factor L of M.
pub fn cholesky_solve_in_place(l: &Mat<f64>, b: &mut Mat<f64>) {
    use faer::linalg::triangular_solve::{
        solve_lower_triangular_in_place, solve_upper_triangular_in_place,
    };
    solve_lower_triangular_in_place(l.as_ref(), b.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(l.as_ref().transpose(), b.as_mut(), Par::Seq);
}

/// `R K R` for symmetric R and K (full symmetric result). The second product computes only the
/// lower triangle.
pub fn sandwich(r: MatRef<'_, f64>, k: MatRef<'_, f64>) -> Mat<f64> {
    let n = r.nrows();
    let mut kr = Mat::<f64>::zeros(n, n);
    faer::linalg::matmul::matmul(kr.as_mut(), Accum::Replace, k, r, 1.0, Par::Seq);
    let mut out = Mat::<f64>::zeros(n, n);
    product(
        out.as_mut(),
        BlockStructure::TriangularLower,
        (r, BlockStructure::Rectangular),
        (kr.as_ref(), BlockStructure::Rectangular),
        1.0,
    );
    drop(kr);
    mirror_lower(&mut out);
    out
}

/// `P P^T` (full symmetric n x n) for a tall factor P (n x r); only the lower triangle is computed.
pub fn outer_gram(p: MatRef<'_, f64>) -> Mat<f64> {
    let n = p.nrows();
    let mut out = Mat::<f64>::zeros(n, n);
    product(
        out.as_mut(),
        BlockStructure::TriangularLower,
        (p, BlockStructure::Rectangular),
        (p.transpose(), BlockStructure::Rectangular),
        1.0,
    );
    mirror_lower(&mut out);
    out
}

/// Copies the strict lower triangle onto the upper one, in square tiles: the upper triangle is
/// written along rows, which a plain column loop would touch one cache line per entry.
pub fn mirror_lower(m: &mut Mat<f64>) {
    const TILE: usize = 64;
    let n = m.nrows();
    for j0 in (0..n).step_by(TILE) {
        let j1 = (j0 + TILE).min(n);
        for i0 in (j0..n).step_by(TILE) {
            let i1 = (i0 + TILE).min(n);
            for j in j0..j1 {
                for i in i0.max(j + 1)..i1 {
                    m[(j, i)] = m[(i, j)];
                }
            }
        }
    }
}

/// General product A B (sequential).
pub fn matmul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), b.ncols());
    faer::linalg::matmul::matmul(out.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    out
}

/// `dst += a b`, accumulated in place (no temporary product).
pub fn matmul_add(dst: &mut Mat<f64>, a: MatRef<'_, f64>, b: MatRef<'_, f64>) {
    faer::linalg::matmul::matmul(dst.as_mut(), Accum::Add, a, b, 1.0, Par::Seq);
}

/// Adds the Gram matrix `k^T k` to the lower triangle of `dst` (diagonal included; the strict
/// upper triangle is left as it was): half the products of the full Gram, for the normal
/// equations that only a Cholesky factorisation (which reads the lower triangle) consumes.
pub fn add_gram_lower(dst: &mut Mat<f64>, k: MatRef<'_, f64>) {
    use faer::linalg::matmul::triangular::{matmul, BlockStructure};
    matmul(
        dst.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Add,
        k.transpose(),
        BlockStructure::Rectangular,
        k,
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
}

/// Eigen-decomposition of a symmetric matrix (lower triangle read): eigenvalues ascending and
/// (optionally) eigenvectors as columns.
pub fn symmetric_eigen(
    m: MatRef<'_, f64>,
    vectors: bool,
    what: &str,
) -> Result<(Vec<f64>, Option<Mat<f64>>)> {
    use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
    let n = m.nrows();
    let par = Par::Seq;
    let compute = if vectors {
        ComputeEigenvectors::Yes
    } else {
        ComputeEigenvectors::No
    };
    let mut s = faer::diag::Diag::<f64>::zeros(n);
    let mut u = if vectors {
        Some(Mat::<f64>::zeros(n, n))
    } else {
        None
    };
    let mut buf = MemBuffer::new(self_adjoint_evd_scratch::<f64>(
        n,
        compute,
        par,
        Default::default(),
    ));
    self_adjoint_evd(
        m,
        s.as_mut(),
        u.as_mut().map(|u| u.as_mut()),
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|e| FocusError::Numerical(format!("eigendecomposition of {what} failed: {e:?}")))?;
    let vals: Vec<f64> = (0..n).map(|k| s.column_vector()[k]).collect();
    Ok((vals, u))
}

/// Order below which [`run_interruptible`] runs its job on the calling thread: under about a
/// tenth of a second of dense work, less than a thread start is worth.
const DETACHED_MIN_ORDER: usize = 256;

/// How often the caller of a detached job looks at the cancel flag.
const DETACHED_POLL: std::time::Duration = std::time::Duration::from_millis(10);

/// Runs `job`, a dense faer computation on an `order` x `order` problem that has no point at
/// which it could be stopped from the outside, so that the caller returns
/// [`FocusError::Interrupted`] within [`DETACHED_POLL`] of `cancel` being set.
///
/// From [`DETACHED_MIN_ORDER`] up, the job runs on a thread of its own that owns its inputs
/// (the same sequential faer calls as on the calling thread, so the same bits) while the
/// caller waits on it and polls the flag. Once interrupted, the caller returns at once and the
/// abandoned job keeps one core busy, and holds its matrices, until it ends; its result is
/// then dropped (measured: an eigendecomposition of n = 2000 without vectors, interrupted at
/// random points of a spectral test, went on for 0.15 to 0.66 s of CPU and ended within 1.6 s
/// of the return, two cores at load 9). Threads are never killed: faer's state would be left
/// half-written. A panic on that thread is carried back to the caller, as if it had run there.
pub fn run_interruptible<T, F>(order: usize, what: &str, cancel: &AtomicBool, job: F) -> Result<T>
where
    T: Send + 'static,
    F: FnOnce() -> Result<T> + Send + 'static,
{
    check_cancel(cancel)?;
    if order < DETACHED_MIN_ORDER {
        return job();
    }
    let (sender, receiver) = std::sync::mpsc::sync_channel(1);
    std::thread::Builder::new()
        .name("focus-rs-dense".into())
        .spawn(move || {
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job));
            // The receiver is gone when the caller was interrupted: nothing is waiting.
            let _ = sender.send(outcome);
        })
        .map_err(|e| FocusError::Numerical(format!("could not start a thread for {what}: {e}")))?;
    loop {
        match receiver.recv_timeout(DETACHED_POLL) {
            Ok(Ok(result)) => return result,
            Ok(Err(panic)) => std::panic::resume_unwind(panic),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => check_cancel(cancel)?,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                return Err(FocusError::Numerical(format!(
                    "{what} stopped without a result"
                )))
            }
        }
    }
}

/// [`symmetric_eigen`] (`m` consumed) that returns [`FocusError::Interrupted`] soon after
/// `cancel` is set, through [`run_interruptible`]: faer's tridiagonal reduction is one
/// unblocked loop of rank-2 updates and its tridiagonal eigensolvers (QR, divide and conquer)
/// are private to faer, so there is no step boundary to poll at. After Ctrl-C the abandoned
/// decomposition runs on to its end (n = 2000 without vectors: under a second of one core).
pub fn symmetric_eigen_cancellable(
    m: Mat<f64>,
    vectors: bool,
    what: &str,
    cancel: &AtomicBool,
) -> Result<(Vec<f64>, Option<Mat<f64>>)> {
    let what_owned = what.to_owned();
    run_interruptible(
        m.nrows(),
        &format!("the eigendecomposition of {what}"),
        cancel,
        move || symmetric_eigen(m.as_ref(), vectors, &what_owned),
    )
}

/// [`outer_gram`] (`p` consumed) through [`run_interruptible`].
pub fn outer_gram_cancellable(p: Mat<f64>, cancel: &AtomicBool) -> Result<Mat<f64>> {
    run_interruptible(p.nrows(), "the product P P^T", cancel, move || {
        Ok(outer_gram(p.as_ref()))
    })
}

/// Sums over the symmetric pair (A, B) in one pass over the lower triangle:
/// `(sum A o B, sum_t A_tt B_tt, sum (A o B)^2)`.
pub fn fused_pair_sums(a: &Mat<f64>, b: &Mat<f64>) -> (f64, f64, f64) {
    let n = a.nrows();
    let (mut s_off, mut s_diag, mut q_off, mut q_diag) = (0.0, 0.0, 0.0, 0.0);
    for j in 0..n {
        fuse_lower_column(
            &a.col_as_slice(j)[j..],
            &b.col_as_slice(j)[j..],
            [&mut s_off, &mut s_diag, &mut q_off, &mut q_diag],
        );
    }
    (2.0 * s_off + s_diag, s_diag, 2.0 * q_off + q_diag)
}

/// Adds one lower-triangle column pair (diagonal entry first) of A and B to the running sums
/// `[sum off-diag A o B, sum diag A o B, sum off-diag (A o B)^2, sum diag (A o B)^2]`.
#[inline]
fn fuse_lower_column(ca: &[f64], cb: &[f64], [s_off, s_diag, q_off, q_diag]: [&mut f64; 4]) {
    let d = ca[0] * cb[0];
    *s_diag += d;
    *q_diag += d * d;
    let (mut s, mut q) = (0.0, 0.0);
    for (x, y) in ca[1..].iter().zip(&cb[1..]) {
        let p = x * y;
        s += p;
        q += p * p;
    }
    *s_off += s;
    *q_off += q;
}

/// As [`fused_pair_sums`] with B = P P^T given by its factor P (n x r), without forming B:
/// column s of B's lower triangle is accumulated in a buffer (r axpys), then fused with A.
pub fn fused_factor_sums(a: &Mat<f64>, p: &Mat<f64>) -> (f64, f64, f64) {
    crate::error::uninterruptible(|cancel| fused_factor_sums_cancellable(a, p, cancel))
}

/// [`fused_factor_sums`] polling `cancel` before every column (n r multiply-adds each: the
/// n^2 r of the whole is a few seconds at n = 6000 and the largest target rank).
pub fn fused_factor_sums_cancellable(
    a: &Mat<f64>,
    p: &Mat<f64>,
    cancel: &AtomicBool,
) -> Result<(f64, f64, f64)> {
    let n = a.nrows();
    let r = p.ncols();
    let cols: Vec<&[f64]> = (0..r).map(|k| p.col_as_slice(k)).collect();
    let mut buf = vec![0.0f64; n];
    let (mut s_off, mut s_diag, mut q_off, mut q_diag) = (0.0, 0.0, 0.0, 0.0);
    for j in 0..n {
        check_cancel(cancel)?;
        let b = &mut buf[j..];
        b.iter_mut().for_each(|v| *v = 0.0);
        for c in &cols {
            let pj = c[j];
            for (bv, cv) in b.iter_mut().zip(&c[j..]) {
                *bv += pj * cv;
            }
        }
        fuse_lower_column(
            &a.col_as_slice(j)[j..],
            b,
            [&mut s_off, &mut s_diag, &mut q_off, &mut q_diag],
        );
    }
    Ok((2.0 * s_off + s_diag, s_diag, 2.0 * q_off + q_diag))
}

/// Runs `job` with a cancel flag that another thread sets 20 ms after the start; returns the
/// job's outcome and how long it ran (the tests of the polls inside long steps).
#[cfg(test)]
pub(crate) fn run_cancelled_after_20_ms<T>(
    job: impl FnOnce(&AtomicBool) -> T,
) -> (T, std::time::Duration) {
    let cancel = AtomicBool::new(false);
    let started = std::time::Instant::now();
    let outcome = std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(std::time::Duration::from_millis(20));
            cancel.store(true, Ordering::Relaxed);
        });
        job(&cancel)
    });
    (outcome, started.elapsed())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd(n: usize) -> Mat<f64> {
        Mat::from_fn(n, n, |i, j| {
            if i == j {
                2.0 + i as f64
            } else {
                1.0 / (1.0 + (i + j) as f64)
            }
        })
    }

    /// `scale * M^-1` by Cholesky solves against the identity, symmetrised: an independent
    /// reference for the triangular-inverse route.
    fn scaled_inverse(m: &Mat<f64>, scale: f64) -> Mat<f64> {
        let n = m.nrows();
        let l = regularised_cholesky(m.clone(), 0.0, "m").unwrap();
        let mut x = Mat::from_fn(n, n, |i, j| if i == j { scale } else { 0.0 });
        cholesky_solve_in_place(&l, &mut x);
        Mat::from_fn(n, n, |i, j| 0.5 * (x[(i, j)] + x[(j, i)]))
    }

    #[test]
    fn mirror_lower_copies_every_strict_lower_entry_past_one_tile() {
        for n in [1usize, 63, 64, 65, 200] {
            let mut m = Mat::from_fn(n, n, |i, j| if i >= j { (i * n + j) as f64 } else { -1.0 });
            mirror_lower(&mut m);
            for j in 0..n {
                for i in 0..n {
                    let want = (i.max(j) * n + i.min(j)) as f64;
                    assert_eq!(m[(i, j)], want, "n = {n}, ({i}, {j})");
                }
            }
        }
    }

    /// faer's LLT in one call, as the factorisation was before it was split into panels.
    fn faer_llt(m: &mut Mat<f64>) -> std::result::Result<(), usize> {
        use faer::linalg::cholesky::llt::factor::{self, LltError};
        let mut buf = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
            m.nrows(),
            Par::Seq,
            Default::default(),
        ));
        factor::cholesky_in_place(
            m.as_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut buf),
            Default::default(),
        )
        .map(|_| ())
        .map_err(|LltError::NonPositivePivot { index }| index)
    }

    /// The regularised centred Gaussian kernel of 3 seeded columns, as the conditional test
    /// factors it (full rank through the ridge).
    fn regularised_kernel(n: usize, seed: u64) -> Mat<f64> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let z = Mat::from_fn(n, 3, |_, _| rng.random::<f64>() * 4.0 - 2.0);
        let mut k = crate::kernel::gaussian_kernel(z.as_ref(), 0.5);
        crate::kernel::center_in_place(&mut k);
        for t in 0..n {
            k[(t, t)] += 1e-3;
        }
        k
    }

    fn same_bits(a: &Mat<f64>, b: &Mat<f64>) -> bool {
        (0..a.ncols()).all(|j| {
            (a.col_as_slice(j).iter().zip(b.col_as_slice(j)))
                .all(|(x, y)| x.to_bits() == y.to_bits())
        })
    }

    /// Sizes on both sides of faer's recursion threshold (64), of each panel-width change
    /// (128, 256) and of whole panels, odd ones included: the panelled factorisation writes the
    /// same bits as faer's single call, and fails at the same pivot.
    #[test]
    fn panelled_cholesky_is_faers_llt_bit_for_bit() {
        let sizes = [
            1usize, 2, 3, 17, 63, 64, 65, 100, 127, 128, 129, 150, 191, 255, 256, 257, 300, 383,
            384, 385, 511, 640, 777, 1025,
        ];
        for (seed, &n) in sizes.iter().enumerate() {
            let k = regularised_kernel(n, seed as u64);
            let mut want = k.clone();
            faer_llt(&mut want).unwrap();
            let mut got = k.clone();
            cholesky_in_place(&mut got, "k").unwrap();
            assert!(same_bits(&got, &want), "n = {n}: the factors differ");
            // A pivot that fails past the first panel: both stop at it.
            if n > 2 {
                let mut bad = k.clone();
                bad[(n - 2, n - 2)] = -1.0;
                let mut want = bad.clone();
                let index = faer_llt(&mut want).unwrap_err();
                let mut got = bad.clone();
                let err = cholesky_in_place(&mut got, "bad").unwrap_err();
                assert_eq!(
                    err,
                    FocusError::Numerical(format!(
                        "Cholesky factorisation of bad failed: NonPositivePivot {{ index: {index} }}"
                    ))
                );
                assert!(same_bits(&got, &want), "n = {n}: the failed factors differ");
            }
        }
    }

    /// The same bits inside a 2-thread pool, two factorisations at once (as the conditional
    /// test runs the z and x factors), as on the calling thread.
    #[test]
    fn panelled_cholesky_is_thread_count_independent() {
        let k = regularised_kernel(700, 9);
        let mut want = k.clone();
        faer_llt(&mut want).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let (a, b) = pool.install(|| {
            rayon::join(
                || regularised_cholesky(k.clone(), 0.0, "k").unwrap(),
                || regularised_cholesky(k.clone(), 0.0, "k").unwrap(),
            )
        });
        assert!(same_bits(&a, &want) && same_bits(&b, &want));
    }

    /// Cancelled from another thread in the middle: the factorisation returns Interrupted at
    /// the next panel boundary, whatever the machine's load (panels counted, not seconds).
    #[test]
    fn cholesky_stops_at_the_next_panel_once_cancelled() {
        use std::sync::atomic::AtomicUsize;
        use std::sync::Barrier;
        let n = 1000;
        let k = regularised_kernel(n, 4);
        let panels = n.div_ceil(128);
        let mut uncancelled = 0usize;
        cholesky_in_panels(
            k.clone().as_mut(),
            "k",
            &AtomicBool::new(false),
            &mut |_| uncancelled += 1,
        )
        .unwrap();
        assert_eq!(uncancelled, panels);
        let cancel = AtomicBool::new(false);
        let done = AtomicUsize::new(0);
        // The factorising thread pauses after panel 3 until the other thread has set the flag.
        let (set, seen) = (Barrier::new(2), Barrier::new(2));
        let stop_after = 3;
        let outcome = std::thread::scope(|scope| {
            scope.spawn(|| {
                set.wait();
                cancel.store(true, Ordering::Relaxed);
                seen.wait();
            });
            let mut m = k.clone();
            cholesky_in_panels(m.as_mut(), "k", &cancel, &mut |_| {
                let finished = done.fetch_add(1, Ordering::Relaxed) + 1;
                if finished == stop_after {
                    set.wait();
                    seen.wait();
                }
            })
        });
        assert_eq!(outcome, Err(FocusError::Interrupted));
        assert_eq!(
            done.load(Ordering::Relaxed),
            stop_after,
            "no panel ran after the flag was seen"
        );
        // The public entry points pass the flag through.
        let set_before = AtomicBool::new(true);
        let mut m = k.clone();
        assert_eq!(
            cholesky_in_place_cancellable(&mut m, "k", &set_before),
            Err(FocusError::Interrupted)
        );
        assert!(matches!(
            jittered_factor_cancellable(k.clone(), &set_before),
            Err(FocusError::Interrupted)
        ));
        assert!(matches!(
            RegressionOperator::new_cancellable(k, 1e-3, "k", &set_before),
            Err(FocusError::Interrupted)
        ));
    }

    /// A job that cannot finish until released: the caller returns Interrupted as soon as the
    /// flag is set, with the job still running (no timing involved).
    #[test]
    fn interruptible_job_returns_while_the_job_still_runs() {
        let cancel = AtomicBool::new(false);
        let (release, wait) = std::sync::mpsc::channel::<()>();
        let (started, has_started) = std::sync::mpsc::channel::<()>();
        let (finished, has_finished) = std::sync::mpsc::channel::<()>();
        let flag = &cancel;
        let outcome = std::thread::scope(|scope| {
            scope.spawn(move || {
                has_started.recv().unwrap();
                flag.store(true, Ordering::Relaxed);
            });
            run_interruptible(DETACHED_MIN_ORDER, "a held job", &cancel, move || {
                started.send(()).unwrap();
                wait.recv().unwrap();
                finished.send(()).unwrap();
                Ok(1)
            })
        });
        assert_eq!(outcome, Err(FocusError::Interrupted));
        assert!(
            has_finished.try_recv().is_err(),
            "the caller waited for the job"
        );
        release.send(()).unwrap();
        has_finished.recv().unwrap();
        // Uncancelled, detached or inline, the job's own result and error come back.
        let go = AtomicBool::new(false);
        assert_eq!(
            run_interruptible(DETACHED_MIN_ORDER, "job", &go, || Ok(7)),
            Ok(7)
        );
        assert_eq!(run_interruptible(1, "job", &go, || Ok(7)), Ok(7));
        let failed = || -> Result<()> { Err(FocusError::Numerical("no".into())) };
        assert_eq!(
            run_interruptible(DETACHED_MIN_ORDER, "job", &go, failed),
            failed()
        );
        // A panic on the job's thread reaches the caller as a panic.
        let panicked = std::panic::catch_unwind(|| {
            run_interruptible::<(), _>(DETACHED_MIN_ORDER, "job", &go, || panic!("in the job"))
        });
        assert!(panicked.is_err());
    }

    /// The detached eigendecomposition gives faer's bits, with and without vectors, and stops
    /// with Interrupted when the flag is set before it or while it runs.
    #[test]
    fn eigendecomposition_is_the_same_and_stops_once_cancelled() {
        let n = 1200;
        let m = regularised_kernel(n, 5);
        let go = AtomicBool::new(false);
        for vectors in [false, true] {
            let (want_vals, want_vecs) = symmetric_eigen(m.as_ref(), vectors, "m").unwrap();
            let (vals, vecs) = symmetric_eigen_cancellable(m.clone(), vectors, "m", &go).unwrap();
            assert!(vals
                .iter()
                .zip(&want_vals)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            match (vecs, want_vecs) {
                (Some(v), Some(w)) => assert!(same_bits(&v, &w)),
                (None, None) => {}
                _ => panic!("vectors asked for {vectors}"),
            }
        }
        let set_before = AtomicBool::new(true);
        assert_eq!(
            symmetric_eigen_cancellable(m.clone(), true, "m", &set_before),
            Err(FocusError::Interrupted)
        );
        // Set 20 ms into a decomposition that takes far longer (n = 1200 with vectors: a
        // second or more on one core): it returns Interrupted, long before the decomposition ends.
        let (outcome, waited) = run_cancelled_after_20_ms(|cancel| {
            symmetric_eigen_cancellable(m.clone(), true, "m", cancel)
        });
        assert_eq!(outcome, Err(FocusError::Interrupted));
        let whole = {
            let t = std::time::Instant::now();
            symmetric_eigen(m.as_ref(), true, "m").unwrap();
            t.elapsed()
        };
        assert!(
            waited < whole / 2,
            "stopped after {waited:?}; the whole decomposition takes {whole:?}"
        );
    }

    /// The exact route's explicit R and R K R, and P P^T, through the detached runner: the same
    /// bits as the direct calls, and Interrupted once the flag is set.
    #[test]
    fn explicit_route_is_the_same_and_stops_once_cancelled() {
        let n = 300;
        let kz = regularised_kernel(n, 6);
        let k = regularised_kernel(n, 7);
        let go = AtomicBool::new(false);
        let want = RegressionOperator::new(kz.clone(), 1e-3, "kz")
            .unwrap()
            .sandwich(k.clone(), true);
        let op = RegressionOperator::new(kz.clone(), 1e-3, "kz").unwrap();
        let got = op.sandwich_cancellable(k.clone(), true, &go).unwrap();
        assert!(same_bits(&got, &want));
        let p = Mat::from_fn(n, 40, |i, c| ((i * (c + 1)) as f64 * 0.01).sin());
        assert!(same_bits(
            &outer_gram_cancellable(p.clone(), &go).unwrap(),
            &outer_gram(p.as_ref())
        ));
        let set = AtomicBool::new(true);
        let fresh = RegressionOperator::new(kz, 1e-3, "kz").unwrap();
        assert_eq!(
            fresh.sandwich_cancellable(k.clone(), true, &set).err(),
            Some(FocusError::Interrupted)
        );
        assert_eq!(
            op.sandwich_cancellable(k, false, &set).err(),
            Some(FocusError::Interrupted)
        );
        assert_eq!(
            outer_gram_cancellable(p, &set).err(),
            Some(FocusError::Interrupted)
        );
    }

    #[test]
    fn regression_operator_matches_the_explicit_inverse() {
        let n = 9;
        let eps = 0.3;
        let kz = spd(n);
        let op = RegressionOperator::new(kz.clone(), eps, "kz").unwrap();
        let mut regularised = kz.clone();
        for t in 0..n {
            regularised[(t, t)] += eps;
        }
        let r = scaled_inverse(&regularised, eps);
        let rf = op.full();
        // A semi-definite K with an exact zero eigenvalue (centred), as the KCI kernels are.
        let g = Mat::from_fn(n, 4, |i, j| ((i * 3 + j * 5) % 7) as f64 - 3.0);
        let mut k = outer_gram(g.as_ref());
        crate::kernel::center_in_place(&mut k);
        let want = sandwich(r.as_ref(), k.as_ref());
        let fast = op.sandwich(k.clone(), false);
        let exact = op.sandwich(k.clone(), true);
        // An indefinite K fails the Cholesky route and takes the explicit one, unharmed.
        let mut indefinite = k.clone();
        indefinite[(0, 0)] -= 1e3;
        let fallback = op.sandwich(indefinite.clone(), false);
        let fallback_want = sandwich(r.as_ref(), indefinite.as_ref());
        let p = Mat::from_fn(n, 2, |i, j| (i + 2 * j) as f64);
        let rp = op.apply(p.as_ref());
        let rp_want = matmul(r.as_ref(), p.as_ref());
        let scale = (0..n).map(|i| want[(i, i)].abs()).fold(0.0, f64::max);
        for i in 0..n {
            for j in 0..n {
                assert!((rf[(i, j)] - r[(i, j)]).abs() < 1e-12);
                assert!((exact[(i, j)] - want[(i, j)]).abs() < 1e-12 * scale.max(1.0));
                assert!((fast[(i, j)] - want[(i, j)]).abs() < 1e-9 * scale.max(1.0));
                assert_eq!(fast[(i, j)], fast[(j, i)]);
                assert!((fallback[(i, j)] - fallback_want[(i, j)]).abs() < 1e-9 * scale.max(1.0));
            }
            for j in 0..2 {
                assert!((rp[(i, j)] - rp_want[(i, j)]).abs() < 1e-10);
            }
        }
    }

    /// Sizes past the solve's column-block width, so the skipped zero blocks and the trailing
    /// partial block are exercised.
    #[test]
    fn blocked_sandwich_matches_the_explicit_route_past_one_block() {
        for n in [PARALLEL_BLOCK + 1, 2 * PARALLEL_BLOCK + 37] {
            let x = Mat::from_fn(n, 2, |i, c| ((i * (c + 3)) as f64 * 0.173).sin());
            let mut kz = crate::kernel::gaussian_kernel(x.as_ref(), 1.0);
            crate::kernel::center_in_place(&mut kz);
            let op = RegressionOperator::new(kz.clone(), 1e-3, "kz").unwrap();
            // Full rank (narrow kernel on 6 columns), so every block of C carries weight.
            let y = Mat::from_fn(n, 6, |i, c| ((i * (2 * c + 1)) as f64 * 0.37).sin());
            let k = crate::kernel::gaussian_kernel(y.as_ref(), 4.0);
            let fast = op.sandwich(k.clone(), false);
            let want = op.sandwich(k, true);
            let scale = (0..n).map(|i| want[(i, i)].abs()).fold(0.0, f64::max);
            for j in 0..n {
                for i in 0..n {
                    assert!(
                        (fast[(i, j)] - want[(i, j)]).abs() < 1e-8 * scale,
                        "n = {n}, ({i}, {j}): {} vs {}",
                        fast[(i, j)],
                        want[(i, j)]
                    );
                }
            }
        }
    }

    #[test]
    fn inverse_solve_and_sandwich_agree() {
        let n = 7;
        let m = spd(n);
        let l = regularised_cholesky(m.clone(), 0.0, "m").unwrap();
        let r = scaled_inverse(&m, 2.0);
        let prod = matmul(m.as_ref(), r.as_ref());
        for i in 0..n {
            for j in 0..n {
                let want = if i == j { 2.0 } else { 0.0 };
                assert!((prod[(i, j)] - want).abs() < 1e-12);
            }
        }
        let mut b = Mat::from_fn(n, 2, |i, j| (i + 3 * j) as f64);
        let b0 = b.clone();
        cholesky_solve_in_place(&l, &mut b);
        let back = matmul(m.as_ref(), b.as_ref());
        for i in 0..n {
            for j in 0..2 {
                assert!((back[(i, j)] - b0[(i, j)]).abs() < 1e-10);
            }
        }
        let k = spd(n);
        let s = sandwich(r.as_ref(), k.as_ref());
        let full = matmul(matmul(r.as_ref(), k.as_ref()).as_ref(), r.as_ref());
        for i in 0..n {
            for j in 0..n {
                assert!((s[(i, j)] - full[(i, j)]).abs() < 1e-12);
            }
        }
        let p = Mat::from_fn(n, 3, |i, j| ((i * 5 + j * 3) % 7) as f64 - 3.0);
        let bfull = outer_gram(p.as_ref());
        let (s1, m1, q1) = fused_pair_sums(&s, &bfull);
        let (s2, m2, q2) = fused_factor_sums(&s, &p);
        assert!(
            (s1 - s2).abs() < 1e-9 * s1.abs().max(1.0)
                && (m1 - m2).abs() < 1e-9 * m1.abs().max(1.0)
        );
        assert!((q1 - q2).abs() < 1e-9 * q1.abs().max(1.0));
        let direct: f64 = (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| s[(i, j)] * bfull[(i, j)])
            .sum();
        assert!((direct - s1).abs() < 1e-9 * direct.abs().max(1.0));
        let (vals, vecs) = symmetric_eigen(m.as_ref(), true, "m").unwrap();
        assert!(vals.windows(2).all(|w| w[0] <= w[1]));
        let v = vecs.unwrap();
        let mv = matmul(m.as_ref(), v.col(0).as_mat());
        for i in 0..n {
            assert!((mv[(i, 0)] - vals[0] * v[(i, 0)]).abs() < 1e-10);
        }
    }
}
