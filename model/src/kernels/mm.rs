//! A bounds-checked, safe face on the `gemm` crate's f32 kernel (the one burn's flex backend
//! uses). Every view is checked against its slice before the one `unsafe` call, and the
//! destination is a `&mut` borrow, so it can alias neither operand.

#![allow(unsafe_code)]

use gemm::Parallelism;

/// A read-only matrix view: element (i, j) is `d[i·rs + j·cs]`.
#[derive(Debug, Clone, Copy)]
pub struct M<'a> {
    d: &'a [f32],
    r: usize,
    c: usize,
    rs: usize,
    cs: usize,
}

/// A writable matrix view.
#[derive(Debug)]
pub struct Mm<'a> {
    d: &'a mut [f32],
    r: usize,
    c: usize,
    rs: usize,
    cs: usize,
}

fn span(r: usize, c: usize, rs: usize, cs: usize) -> usize {
    if r == 0 || c == 0 {
        0
    } else {
        (r - 1) * rs + (c - 1) * cs + 1
    }
}

impl<'a> M<'a> {
    /// Row-major `r × c` over the start of `d`.
    pub fn new(d: &'a [f32], r: usize, c: usize) -> Self {
        Self::strided(d, r, c, c, 1)
    }

    pub fn strided(d: &'a [f32], r: usize, c: usize, rs: usize, cs: usize) -> Self {
        assert!(span(r, c, rs, cs) <= d.len(), "matrix view out of bounds");
        Self { d, r, c, rs, cs }
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        Self {
            d: self.d,
            r: self.c,
            c: self.r,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

impl<'a> Mm<'a> {
    pub fn new(d: &'a mut [f32], r: usize, c: usize) -> Self {
        assert!(span(r, c, c, 1) <= d.len(), "matrix view out of bounds");
        Self {
            d,
            r,
            c,
            rs: c,
            cs: 1,
        }
    }
}

/// The thread count a product of this many multiply-adds is worth splitting over.
fn parallelism(macs: usize, threads: usize) -> Parallelism {
    if threads > 1 && macs >= 1 << 18 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// `dst = a·b` (or `dst += a·b` with `acc`), split over up to `threads` rayon threads when the
/// product is large enough to gain from it.
pub fn mm(dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool, threads: usize) {
    assert_eq!(a.c, b.r, "inner dimensions");
    assert_eq!((dst.r, dst.c), (a.r, b.c), "destination shape");
    if dst.r == 0 || dst.c == 0 {
        return;
    }
    if a.c == 0 {
        if !acc {
            for i in 0..dst.r {
                for j in 0..dst.c {
                    dst.d[i * dst.rs + j * dst.cs] = 0.0;
                }
            }
        }
        return;
    }
    let par = parallelism(a.r * a.c * b.c, threads);
    // SAFETY: the three views were checked against their slices' lengths on construction
    // (every index (i, j) of each lies below `span`), the destination is borrowed mutably so
    // it aliases neither operand, and the strides are non-negative and fit in isize (they
    // index into live slices).
    unsafe {
        gemm::gemm(
            dst.r,
            dst.c,
            a.c,
            dst.d.as_mut_ptr(),
            dst.cs as isize,
            dst.rs as isize,
            acc,
            a.d.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.d.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], r: usize, k: usize, c: usize) -> Vec<f32> {
        let mut o = vec![0.0; r * c];
        for i in 0..r {
            for j in 0..c {
                o[i * c + j] = (0..k).map(|l| a[i * k + l] * b[l * c + j]).sum();
            }
        }
        o
    }

    #[test]
    fn products_and_transposes_match_the_definition() {
        let (r, k, c) = (7, 5, 3);
        let a: Vec<f32> = (0..r * k).map(|i| (i as f32 * 0.3).sin()).collect();
        let b: Vec<f32> = (0..k * c).map(|i| (i as f32 * 0.7).cos()).collect();
        let want = naive(&a, &b, r, k, c);
        let mut got = vec![9.0; r * c];
        mm(
            Mm::new(&mut got, r, c),
            M::new(&a, r, k),
            M::new(&b, k, c),
            false,
            2,
        );
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5);
        }
        // (bᵀ aᵀ)ᵀ = a b, accumulated on top of itself: 2 a b.
        let mut t = vec![0.0; c * r];
        mm(
            Mm::new(&mut t, c, r),
            M::new(&b, k, c).t(),
            M::new(&a, r, k).t(),
            false,
            1,
        );
        mm(
            Mm::new(&mut t, c, r),
            M::new(&b, k, c).t(),
            M::new(&a, r, k).t(),
            true,
            1,
        );
        for i in 0..r {
            for j in 0..c {
                assert!((t[j * r + i] - 2.0 * want[i * c + j]).abs() < 1e-5);
            }
        }
    }

    #[test]
    #[should_panic(expected = "out of bounds")]
    fn a_view_past_its_slice_is_refused() {
        let d = [0.0f32; 5];
        let _ = M::new(&d, 2, 3);
    }
}
