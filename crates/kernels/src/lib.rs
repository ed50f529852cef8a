//! Matrix products for the native training engine: `C = A · B + β · C` on strided views of slices,
//! computed by the [`gemm`] crate's kernels (AVX-512 or AVX2/FMA, chosen at run time; they pack
//! strided and transposed operands themselves).
//!
//! This is the workspace's only crate with `unsafe` code: one call into `gemm`, whose raw-pointer
//! interface is made safe here. A view is built from a slice and checked to address only elements
//! of it, a mutable view is also checked to address each element at most once, and the product
//! checks that the shapes agree; `&`/`&mut` borrows rule out aliasing between output and operands.
//!
//! Each output element's sum runs over the inner dimension in blocks whose size depends on the
//! shapes and the CPU's caches only, so a product gives the same bits whatever the thread count.
//!
//! [`vectorized`] runs the engine's element-wise loops with the same run-time choice of vector
//! instructions (safe: `pulp` checks the CPU before it calls the wide code).

use std::fmt;

/// Runs `f` compiled for the widest vector instructions this CPU has: AVX-512 or AVX2, detected
/// at run time by `pulp` (the build's baseline otherwise). For the element-wise loops and per-row
/// reductions around the products, which the baseline x86-64 build compiles to SSE2 only.
///
/// Vectorizing keeps every result bit for bit: the compiler reorders no floating-point sums and
/// fuses no multiply-adds (Rust never contracts them), so `f` computes what it computes without.
#[inline(always)]
pub fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for f64 {}
}

/// The element types the kernels compute in.
pub trait Element: sealed::Sealed + Copy + PartialEq + Send + Sync + 'static {
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
}

impl Element for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
}

impl Element for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
}

/// Why a view or a product was refused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShapeError(String);

impl fmt::Display for ShapeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ShapeError {}

/// The largest offset a `rows × cols` view with these strides reaches, if it fits in `usize`.
fn reach(rows: usize, cols: usize, row_stride: usize, col_stride: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        return Some(0);
    }
    (rows - 1)
        .checked_mul(row_stride)?
        .checked_add((cols - 1).checked_mul(col_stride)?)
}

/// Checks that a view of `len` elements with this shape and these strides stays inside them.
fn check(
    len: usize,
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
) -> Result<(), ShapeError> {
    // Strides travel to the kernels as `isize`.
    let fits = |v: usize| isize::try_from(v).is_ok();
    match reach(rows, cols, row_stride, col_stride) {
        Some(r) if fits(row_stride) && fits(col_stride) && (rows == 0 || cols == 0 || r < len) => {
            Ok(())
        }
        _ => Err(ShapeError(format!(
            "a {rows}×{cols} view with strides ({row_stride}, {col_stride}) does not fit in {len} elements"
        ))),
    }
}

/// A read-only `rows × cols` matrix view: element `(i, j)` is `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T: Element> MatRef<'a, T> {
    /// A view with the given strides, checked to stay inside `data`.
    pub fn strided(
        data: &'a [T],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Result<Self, ShapeError> {
        check(data.len(), rows, cols, row_stride, col_stride)?;
        Ok(Self {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        })
    }

    /// `data` as a row-major `rows × cols` matrix (its length must be `rows · cols`).
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Result<Self, ShapeError> {
        if Some(data.len()) != rows.checked_mul(cols) {
            return Err(ShapeError(format!(
                "{} elements are not a {rows}×{cols} matrix",
                data.len()
            )));
        }
        Self::strided(data, rows, cols, cols, 1)
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    /// `(rows, cols)`.
    pub fn dim(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// The `rows × cols` block whose top-left element is `(row, col)`.
    ///
    /// # Panics
    /// When the block does not lie inside the view.
    pub fn block(self, row: usize, col: usize, rows: usize, cols: usize) -> Self {
        assert!(
            row + rows <= self.rows && col + cols <= self.cols,
            "block ({row}, {col}) {rows}×{cols} outside a {}×{} view",
            self.rows,
            self.cols
        );
        if rows == 0 || cols == 0 {
            return Self {
                data: &[],
                rows,
                cols,
                ..self
            };
        }
        let start = row * self.row_stride + col * self.col_stride;
        Self {
            data: &self.data[start..],
            rows,
            cols,
            ..self
        }
    }
}

/// A mutable `rows × cols` matrix view that addresses each element of it once.
#[derive(Debug)]
pub struct MatMut<'a, T> {
    data: &'a mut [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T: Element> MatMut<'a, T> {
    /// `data` as a row-major `rows × cols` matrix (its length must be `rows · cols`).
    pub fn row_major(data: &'a mut [T], rows: usize, cols: usize) -> Result<Self, ShapeError> {
        if Some(data.len()) != rows.checked_mul(cols) {
            return Err(ShapeError(format!(
                "{} elements are not a {rows}×{cols} matrix",
                data.len()
            )));
        }
        Ok(Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        })
    }

    /// `(rows, cols)`.
    pub fn dim(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Splits the rows at `row`: rows `..row` and `row..` (a row-major view's rows are contiguous).
    ///
    /// # Panics
    /// When `row > rows`.
    pub fn split_rows(self, row: usize) -> (MatMut<'a, T>, MatMut<'a, T>) {
        assert!(row <= self.rows, "split at row {row} of {}", self.rows);
        let Self {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        } = self;
        let at = (row * row_stride).min(data.len());
        let (top, bottom) = data.split_at_mut(at);
        let part = |data, rows| MatMut {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        };
        (part(top, row), part(bottom, rows - row))
    }

    /// Every element times `beta`.
    fn scale(&mut self, beta: T)
    where
        T: std::ops::Mul<Output = T>,
    {
        for i in 0..self.rows {
            for j in 0..self.cols {
                let v = &mut self.data[i * self.row_stride + j * self.col_stride];
                *v = if beta == T::ZERO { T::ZERO } else { *v * beta };
            }
        }
    }
}

/// How many threads a product may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Threads {
    /// The calling thread only.
    One,
    /// Up to this many of the current rayon pool's threads (the kernels split the output into
    /// tiles; small products stay on one thread).
    Rayon(usize),
}

/// `c = a · b + beta · c` (`c`'s previous contents are not read when `beta` is zero, so they may be
/// stale or NaN).
///
/// # Panics
/// When the shapes do not agree: `a` is `m × k`, `b` `k × n` and `c` `m × n`.
pub fn matmul<T>(
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    beta: T,
    mut c: MatMut<'_, T>,
    threads: Threads,
) where
    T: Element + std::ops::Mul<Output = T>,
{
    let ((m, k), (k2, n)) = (a.dim(), b.dim());
    assert_eq!(k, k2, "inner dimensions: {m}×{k} · {k2}×{n}");
    assert_eq!(c.dim(), (m, n), "output shape of {m}×{k} · {k2}×{n}");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        c.scale(beta);
        return;
    }
    let parallelism = match threads {
        Threads::One | Threads::Rayon(0 | 1) => gemm::Parallelism::None,
        Threads::Rayon(t) => gemm::Parallelism::Rayon(t),
    };
    let s = |v: usize| v as isize;
    // SAFETY: `a` and `b` address only elements of their slices (checked when they were built,
    // and `block` keeps them inside), `c` addresses only elements of its slice and each at most
    // once (row-major, or rows split from one), and the three shapes agree (asserted above). The
    // output is borrowed mutably, so it overlaps neither operand. The strides are below
    // `isize::MAX` because the slices' lengths are. With `read_dst` false the kernels write `c`
    // without reading it.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.data.as_mut_ptr(),
            s(c.col_stride),
            s(c.row_stride),
            beta != T::ZERO,
            a.data.as_ptr(),
            s(a.col_stride),
            s(a.row_stride),
            b.data.as_ptr(),
            s(b.col_stride),
            s(b.row_stride),
            beta,
            T::ONE,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn direct(a: &MatRef<'_, f64>, b: &MatRef<'_, f64>, i: usize, j: usize) -> f64 {
        (0..a.cols)
            .map(|l| {
                a.data[i * a.row_stride + l * a.col_stride]
                    * b.data[l * b.row_stride + j * b.col_stride]
            })
            .sum()
    }

    #[test]
    fn products_match_the_definition_for_every_layout() {
        // Integer entries: every sum is exact, whatever order the kernels add in.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (m, k, n) in [
            (1, 1, 1),
            (5, 7, 3),
            (17, 33, 65),
            (64, 300, 9),
            (3, 5000, 2),
        ] {
            let a: Vec<f64> = (0..m * k).map(|_| rng.random_range(-8..8) as f64).collect();
            let b: Vec<f64> = (0..k * n).map(|_| rng.random_range(-8..8) as f64).collect();
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let av = if ta {
                    MatRef::row_major(&a, k, m).unwrap().t()
                } else {
                    MatRef::row_major(&a, m, k).unwrap()
                };
                let bv = if tb {
                    MatRef::row_major(&b, n, k).unwrap().t()
                } else {
                    MatRef::row_major(&b, k, n).unwrap()
                };
                for beta in [0.0, 1.0, -2.0] {
                    let init: Vec<f64> = (0..m * n).map(|i| (i % 5) as f64).collect();
                    let mut out = if beta == 0.0 {
                        vec![f64::NAN; m * n]
                    } else {
                        init.clone()
                    };
                    let threads = if m * n * k > 10_000 {
                        Threads::Rayon(2)
                    } else {
                        Threads::One
                    };
                    matmul(
                        av,
                        bv,
                        beta,
                        MatMut::row_major(&mut out, m, n).unwrap(),
                        threads,
                    );
                    for i in 0..m {
                        for j in 0..n {
                            let want = direct(&av, &bv, i, j) + beta * init[i * n + j];
                            assert_eq!(out[i * n + j], want, "{m}×{k}×{n} {ta} {tb} ({i}, {j})");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn blocks_and_split_rows_address_the_right_elements() {
        let a: Vec<f64> = (0..6 * 8).map(f64::from).collect();
        let av = MatRef::row_major(&a, 6, 8).unwrap();
        let blk = av.block(2, 3, 3, 4);
        let eye: Vec<f64> = (0..16)
            .map(|i| if i % 5 == 0 { 1.0 } else { 0.0 })
            .collect();
        let mut out = vec![0.0; 12];
        let (top, bottom) = MatMut::row_major(&mut out, 3, 4).unwrap().split_rows(1);
        let ev = MatRef::row_major(&eye, 4, 4).unwrap();
        matmul(blk.block(0, 0, 1, 4), ev, 0.0, top, Threads::One);
        matmul(blk.block(1, 0, 2, 4), ev, 0.0, bottom, Threads::One);
        for i in 0..3 {
            for j in 0..4 {
                assert_eq!(out[i * 4 + j], a[(2 + i) * 8 + 3 + j]);
            }
        }
    }

    #[test]
    fn the_thread_count_does_not_change_the_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (m, k, n) in [(64, 27, 4096), (128, 1008, 288), (256, 576, 192)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let run = |threads| {
                let mut out = vec![0f32; m * n];
                matmul(
                    MatRef::row_major(&a, m, k).unwrap(),
                    MatRef::row_major(&b, n, k).unwrap().t(),
                    0.0,
                    MatMut::row_major(&mut out, m, n).unwrap(),
                    threads,
                );
                out
            };
            let one = run(Threads::One);
            for t in [2, 3, 8] {
                assert!(
                    run(Threads::Rayon(t)) == one,
                    "{m}×{k}×{n} with {t} threads"
                );
            }
        }
    }

    #[test]
    fn views_outside_their_slice_are_refused() {
        let a = [0f32; 12];
        assert!(MatRef::row_major(&a, 3, 5).is_err());
        assert!(MatRef::strided(&a, 3, 4, 4, 1).is_ok());
        assert!(MatRef::strided(&a, 3, 4, 5, 1).is_err());
        assert!(MatRef::strided(&a, 4, 3, 1, 4).is_ok());
        assert!(MatRef::strided(&a, usize::MAX, 2, usize::MAX, 1).is_err());
        // One row reaches no further than its columns, but a stride beyond `isize` is refused.
        assert!(MatRef::strided(&a, 1, 4, usize::MAX, 1).is_err());
        assert!(MatRef::strided(&a, 0, 100, 100, 100).is_ok());
        let mut b = [0f32; 12];
        assert!(MatMut::row_major(&mut b, 4, 4).is_err());
    }

    #[test]
    #[should_panic(expected = "inner dimensions")]
    fn mismatched_shapes_panic_before_any_kernel_runs() {
        let (a, b) = ([0f32; 6], [0f32; 6]);
        let mut c = [0f32; 4];
        matmul(
            MatRef::row_major(&a, 2, 3).unwrap(),
            MatRef::row_major(&b, 2, 3).unwrap(),
            0.0,
            MatMut::row_major(&mut c, 2, 2).unwrap(),
            Threads::One,
        );
    }

    /// The engine's kinds of loop, computed in `T`: a sum in eight interleaved f64 accumulators,
    /// an affine map through a two-sided slope, a square root and a division, a select.
    #[inline(always)]
    fn loops(x: &[f32], y: &mut [f32]) -> (f64, u64) {
        let mut acc = [0f64; 8];
        for ch in x.chunks_exact(8) {
            for i in 0..8 {
                let v = f64::from(ch[i]);
                acc[i] += v * v;
            }
        }
        let sum = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
        for (o, &v) in y.iter_mut().zip(x) {
            let z = v * 1.7 - 0.3;
            let leaky = z * if z > 0.0 { 1.0 } else { 0.01 };
            *o = leaky / ((v * v * 0.999) as f64).sqrt() as f32 + 1e-8;
        }
        let bits = y
            .iter()
            .fold(0u64, |h, v| h.rotate_left(5) ^ u64::from(v.to_bits()));
        (sum, bits)
    }

    #[test]
    fn vectorized_loops_give_the_bits_of_the_plain_build() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x: Vec<f32> = (0..10_007).map(|_| rng.random_range(-3.0..3.0)).collect();
        let mut plain_out = vec![0f32; x.len()];
        let mut wide_out = vec![0f32; x.len()];
        let plain = loops(&x, &mut plain_out);
        let wide = vectorized(|| loops(&x, &mut wide_out));
        assert_eq!(plain.0.to_bits(), wide.0.to_bits(), "the sum");
        assert_eq!(plain.1, wide.1, "the element-wise results");
        assert_eq!(plain_out, wide_out);
        // The loops did compute something.
        assert!(plain.0 > 1000.0 && plain_out.iter().any(|v| *v != 0.0));
    }
}
