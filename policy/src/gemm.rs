//! One safe entry to the `gemm` crate's f32 matrix product (the kernel burn's flex backend runs
//! its own products with), for the CPU kernels of CALF's frame stack (`flex_stack.rs`).
//!
//! Matrices are slices with explicit row and column strides, so that a transposed operand is
//! the same slice read with its strides swapped and no copy is made. Every stride and extent is
//! checked against its slice before the call, which is what makes the one `unsafe` block sound.
#![allow(unsafe_code)] // the single call into gemm, behind the bounds checks below

/// A read-only m × n matrix view: element (i, j) is `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatRef<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a> MatRef<'a> {
    /// A row-major matrix whose rows are `width` apart.
    pub fn rows(data: &'a [f32], width: usize) -> Self {
        Self { data, row_stride: width, col_stride: 1 }
    }

    /// The transpose of a row-major matrix whose rows are `width` apart.
    pub fn transposed(data: &'a [f32], width: usize) -> Self {
        Self { data, row_stride: 1, col_stride: width }
    }

    /// Whether every element of an m × n view lies inside the slice.
    fn fits(&self, m: usize, n: usize) -> bool {
        m == 0 || n == 0 || (m - 1) * self.row_stride + (n - 1) * self.col_stride < self.data.len()
    }
}

/// `dst = a·b` (`accumulate`: `dst += a·b`) for a: m × k, b: k × n, and `dst` row-major m × n
/// with rows `dst_row_stride` apart. `parallel` lets gemm split the output over rayon's pool; it
/// never splits the k sum, so the result is the same on any number of threads.
///
/// # Panics
/// If a view reaches past its slice, or `dst`'s rows overlap.
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, three operands, two switches
pub(crate) fn matmul(
    dst: &mut [f32],
    dst_row_stride: usize,
    m: usize,
    n: usize,
    k: usize,
    a: MatRef<'_>,
    b: MatRef<'_>,
    accumulate: bool,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst_row_stride >= n, "gemm: destination rows of {n} overlap at stride {dst_row_stride}");
    assert!((m - 1) * dst_row_stride + n <= dst.len(), "gemm: destination of {m} × {n} too short");
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_row_stride).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }
    assert!(a.fits(m, k) && b.fits(k, n), "gemm: an operand view of {m} × {k} × {n} leaves its slice");
    let parallelism = if parallel {
        gemm::Parallelism::Rayon(rayon::current_num_threads())
    } else {
        gemm::Parallelism::None
    };
    let stride = |s: usize| s as isize;
    // SAFETY: every index gemm forms is (i·row_stride + j·col_stride) for i, j inside the sizes
    // given; `fits` and the destination checks above keep those inside each slice. `dst` is
    // borrowed mutably and the operands immutably, so they do not alias, and the destination's
    // rows are disjoint (stride ≥ n with a unit column stride).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            stride(dst_row_stride),
            accumulate,
            a.data.as_ptr(),
            stride(a.col_stride),
            stride(a.row_stride),
            b.data.as_ptr(),
            stride(b.col_stride),
            stride(b.row_stride),
            1.0,
            1.0,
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

    /// [[1, 2, 3], [4, 5, 6]] · [[1, 0], [0, 1], [1, 1]] = [[4, 5], [10, 11]] by hand, then the
    /// transposed read of the same slices and accumulation into a strided destination.
    #[test]
    fn products_by_hand() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let mut dst = [0.0; 4];
        matmul(&mut dst, 2, 2, 2, 3, MatRef::rows(&a, 3), MatRef::rows(&b, 2), false, false);
        assert_eq!(dst, [4.0, 5.0, 10.0, 11.0]);
        // aᵀ·a (3 × 3) from the same slice: [[17, 22, 27], [22, 29, 36], [27, 36, 45]].
        let mut gram = [0.0; 9];
        matmul(&mut gram, 3, 3, 3, 2, MatRef::transposed(&a, 3), MatRef::rows(&a, 3), false, true);
        assert_eq!(gram, [17.0, 22.0, 27.0, 22.0, 29.0, 36.0, 27.0, 36.0, 45.0]);
        // Accumulate into rows 4 apart, leaving the gaps alone.
        let mut wide = [1.0; 8];
        matmul(&mut wide, 4, 2, 2, 3, MatRef::rows(&a, 3), MatRef::rows(&b, 2), true, false);
        assert_eq!(wide, [5.0, 6.0, 1.0, 1.0, 11.0, 12.0, 1.0, 1.0]);
    }

    #[test]
    #[should_panic(expected = "leaves its slice")]
    fn a_view_past_its_slice_panics_before_the_call() {
        let mut dst = [0.0; 4];
        matmul(&mut dst, 2, 2, 2, 3, MatRef::rows(&[1.0; 5], 3), MatRef::rows(&[1.0; 6], 2), false, false);
    }
}
