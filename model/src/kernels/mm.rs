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

/// How a product is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// `gemm`'s packed kernels over up to this many rayon threads (training: its products are
    /// large, and no result is compared across batches).
    Packed(usize),
    /// The rows kernel ([`rows`]), one thread: every output element is the same sequence of
    /// multiply-adds over the inner dimension whatever the rows around it, so a window's
    /// inference gives the same bits in any batch (the live estimator and the offline chain
    /// batch differently). `gemm` does not promise that (its batch-1 path differed in the last
    /// bit from its batch-2 one), and packs the right operand on every call, which at a few
    /// rows cost more than the products (45 % of a batch-1 pass).
    Rows,
}

impl Kernel {
    /// `dst = a·b`, or `dst += a·b` with `acc`. `Rows` needs row-major operands (unit column
    /// stride; any row stride).
    pub fn mm(self, dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        match self {
            Kernel::Packed(threads) => mm(dst, a, b, acc, threads),
            Kernel::Rows => {
                assert_eq!(a.c, b.r, "inner dimensions");
                assert_eq!((dst.r, dst.c), (a.r, b.c), "destination shape");
                assert!(
                    a.cs == 1 && b.cs == 1,
                    "the rows kernel reads row-major operands"
                );
                rows::product(dst, a, b, acc);
            }
        }
    }

    /// The kernel for a product too small to split: `Packed` on one thread, or `Rows`.
    pub fn single(self) -> Self {
        match self {
            Kernel::Packed(_) => Kernel::Packed(1),
            Kernel::Rows => Kernel::Rows,
        }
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

/// The rows kernel: rows in blocks of up to six, columns in blocks of 16–256 (the accumulator,
/// eight to sixteen vector registers, held over the inner dimension), both operands read in
/// place (row-major rows, any row stride). Every element, in a block or in the column tail, is
/// `((0 + a₀b₀) + a₁b₁) + …` in the order of the inner index, then added to the destination
/// with `acc`: nothing depends on the rows around it, nor on the vector width. Compiled for the
/// baseline target (multiply, then add) and, picked at run time, for AVX2 + FMA and for
/// AVX-512 (both fused, so the two give the same bits); aarch64's baseline has NEON and the
/// fused multiply-add, so its build is the vector one.
pub(super) mod rows {
    use super::super::simd::{isa, Isa};
    use super::{Mm, M};

    const NR: usize = 16;
    const MR: usize = 4;
    const CHUNK: usize = 48;

    /// The vector widths `body` is built for.
    const SCALAR: u8 = 0;
    const AVX2: u8 = 1;
    const AVX512: u8 = 2;

    pub fn product(dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        product_on(isa(), dst, a, b, acc);
    }

    /// The product on the path of `on`, which this CPU must support (`isa()` or below it).
    pub fn product_on(on: Isa, dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        assert!(on <= isa(), "{on:?} is not supported by this CPU");
        match on {
            // SAFETY: `on` is at most what `isa()` found on this CPU (asserted just above), and
            // each `target_feature` function's features are what that level of `Isa` means:
            // their only requirement.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { product_avx512(dst, a, b, acc) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { product_avx2(dst, a, b, acc) },
            _ => body::<{ cfg!(target_arch = "aarch64") }, SCALAR>(dst, a, b, acc),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn product_avx2(dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        body::<true, AVX2>(dst, a, b, acc);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn product_avx512(dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        body::<true, AVX512>(dst, a, b, acc);
    }

    /// Rows `i..i + R`, columns `j..j + 16·V` in AVX-512 intrinsics: R·V accumulators, each
    /// element `fma(a, b, acc)` over the inner index in order, as `block6_avx2` and `block`
    /// compute it (`block` compiled for AVX-512 kept its accumulators on the stack).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn block_avx512<const R: usize, const V: usize>(
        dst: &mut Mm<'_>,
        a: M<'_>,
        b: M<'_>,
        i: usize,
        j: usize,
        acc: bool,
    ) {
        use std::arch::x86_64::*;
        let (k, w) = (a.c, 16 * V);
        assert!(
            R > 0 && k > 0 && (i + R - 1) * a.rs + k <= a.d.len(),
            "left operand rows"
        );
        assert!((k - 1) * b.rs + j + w <= b.d.len(), "right operand columns");
        assert!(
            (i + R - 1) * dst.rs + j + w <= dst.d.len(),
            "destination rows"
        );
        let (ap, bp) = (a.d.as_ptr(), b.d.as_ptr());
        // SAFETY: AVX-512F is enabled for this function, which only `product_avx512`'s body
        // calls (after checking the CPU); every pointer read or written lies inside its slice,
        // by the three bounds checked above (rows i..i+R, inner index < k, columns j..j+16·V).
        unsafe {
            let mut c = [[_mm512_setzero_ps(); V]; R];
            for kk in 0..k {
                let mut bv = [_mm512_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(bp.add(kk * b.rs + j + 16 * v));
                }
                for (r, cr) in c.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*ap.add((i + r) * a.rs + kk));
                    for (cv, x) in cr.iter_mut().zip(&bv) {
                        *cv = _mm512_fmadd_ps(av, *x, *cv);
                    }
                }
            }
            let dp = dst.d.as_mut_ptr();
            for (r, cr) in c.iter().enumerate() {
                for (v, cv) in cr.iter().enumerate() {
                    let o = dp.add((i + r) * dst.rs + j + 16 * v);
                    let out = if acc {
                        _mm512_add_ps(_mm512_loadu_ps(o), *cv)
                    } else {
                        *cv
                    };
                    _mm512_storeu_ps(o, out);
                }
            }
        }
    }

    /// Rows `i..i + 6`, columns `j..j + 16` in AVX2 intrinsics: twelve accumulators, each
    /// element `fma(a, b, acc)` over the inner index in order, as `block` computes it (the
    /// generic block at six rows did not keep its accumulators in registers).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn block6_avx2(dst: &mut Mm<'_>, a: M<'_>, b: M<'_>, i: usize, j: usize, acc: bool) {
        use std::arch::x86_64::*;
        let k = a.c;
        assert!(
            k > 0 && (i + 5) * a.rs + k <= a.d.len(),
            "left operand rows"
        );
        assert!(
            (k - 1) * b.rs + j + 16 <= b.d.len(),
            "right operand columns"
        );
        assert!((i + 5) * dst.rs + j + 16 <= dst.d.len(), "destination rows");
        let (ap, bp) = (a.d.as_ptr(), b.d.as_ptr());
        // SAFETY: AVX2 and FMA are enabled for this function, which only `product_avx2` calls
        // (after checking the CPU); every pointer read or written lies inside its slice, by
        // the three bounds checked above (rows i..i+6, inner index < k, columns j..j+16).
        unsafe {
            let mut c = [_mm256_setzero_ps(); 12];
            for kk in 0..k {
                let b0 = _mm256_loadu_ps(bp.add(kk * b.rs + j));
                let b1 = _mm256_loadu_ps(bp.add(kk * b.rs + j + 8));
                for r in 0..6 {
                    let av = _mm256_set1_ps(*ap.add((i + r) * a.rs + kk));
                    c[2 * r] = _mm256_fmadd_ps(av, b0, c[2 * r]);
                    c[2 * r + 1] = _mm256_fmadd_ps(av, b1, c[2 * r + 1]);
                }
            }
            let dp = dst.d.as_mut_ptr();
            for r in 0..6 {
                for h in 0..2 {
                    let o = dp.add((i + r) * dst.rs + j + 8 * h);
                    let v = if acc {
                        _mm256_add_ps(_mm256_loadu_ps(o), c[2 * r + h])
                    } else {
                        c[2 * r + h]
                    };
                    _mm256_storeu_ps(o, v);
                }
            }
        }
    }

    /// `x·y + z`, fused where the target has the instruction.
    #[inline(always)]
    fn madd<const FMA: bool>(x: f32, y: f32, z: f32) -> f32 {
        if FMA {
            x.mul_add(y, z)
        } else {
            x * y + z
        }
    }

    #[inline(always)]
    fn body<const FMA: bool, const LEVEL: u8>(mut dst: Mm<'_>, a: M<'_>, b: M<'_>, acc: bool) {
        let m = dst.r;
        let mr = if LEVEL >= AVX2 { 6 } else { MR };
        let mut i = 0;
        // Chunks of CHUNK rows in blocks of six with AVX2 or AVX-512 (twelve accumulators),
        // else four (eight), the column panels outside the blocks, so that a panel of the right
        // operand (inner dimension × 16 or 32, 4–16 KB) stays in L1 over the chunk's blocks,
        // and the chunk's rows (12–24 KB) over the panels.
        while i + mr <= m && a.c > 0 {
            let end = (i + CHUNK).min(m - (m - i) % mr);
            let mut j = 0;
            #[cfg(target_arch = "x86_64")]
            if LEVEL >= AVX512 {
                while j + 2 * NR <= dst.c {
                    for r in (i..end).step_by(mr) {
                        // SAFETY: `LEVEL` is AVX512 only in `product_avx512`, which runs after
                        // the CPU's AVX-512F, AVX2 and FMA were checked.
                        unsafe { block_avx512::<6, 2>(&mut dst, a, b, r, j, acc) };
                    }
                    j += 2 * NR;
                }
            }
            while j + NR <= dst.c {
                for r in (i..end).step_by(mr) {
                    #[cfg(target_arch = "x86_64")]
                    if LEVEL >= AVX2 {
                        // SAFETY: `LEVEL` is AVX2 or more only in `product_avx2` and
                        // `product_avx512`, which run after the CPU's AVX2 and FMA were checked.
                        unsafe { block6_avx2(&mut dst, a, b, r, j, acc) };
                        continue;
                    }
                    block::<MR, NR, FMA>(&mut dst, a, b, r, j, acc);
                }
                j += NR;
            }
            tail::<FMA>(&mut dst, a, b, i..end, j, acc);
            i = end;
        }
        // The last rows (fewer than a block: a small batch's all), each block as wide as eight
        // or more accumulators allow (the fused multiply-adds of one inner step must not wait
        // on the last step's, a latency of 4–5 cycles): with AVX2 one row takes 64 columns at a
        // time, two or three 32, four or five 16. AVX-512 has twice the width and twice the
        // registers: one row takes 256 (the LSTM's whole gate row, so each row of the weights
        // is read once, in order: batch 1 cost 36–43 µs a window instead of 53–55 with 128),
        // two 128, three 64, four or five 32. Where the columns left are fewer, the widest block
        // that fits.
        let rows = m - i;
        if rows == 0 {
            return;
        }
        let wide = match (LEVEL >= AVX512, rows) {
            (true, 1) => 256,
            (true, 2) => 128,
            (true, 3) => 64,
            (true, _) => 32,
            (false, 1) => 64,
            (false, 2 | 3) => 32,
            (false, _) => NR,
        };
        let mut j = 0;
        while j + NR <= dst.c {
            let mut w = wide;
            while j + w > dst.c {
                w /= 2;
            }
            #[cfg(target_arch = "x86_64")]
            if LEVEL >= AVX512 {
                // SAFETY: `LEVEL` is AVX512 only in `product_avx512`, which runs after the
                // CPU's AVX-512F, AVX2 and FMA were checked.
                unsafe {
                    match (rows, w) {
                        (5, 32) => block_avx512::<5, 2>(&mut dst, a, b, i, j, acc),
                        (5, _) => block_avx512::<5, 1>(&mut dst, a, b, i, j, acc),
                        (4, 32) => block_avx512::<4, 2>(&mut dst, a, b, i, j, acc),
                        (4, _) => block_avx512::<4, 1>(&mut dst, a, b, i, j, acc),
                        (3, 64) => block_avx512::<3, 4>(&mut dst, a, b, i, j, acc),
                        (3, 32) => block_avx512::<3, 2>(&mut dst, a, b, i, j, acc),
                        (3, _) => block_avx512::<3, 1>(&mut dst, a, b, i, j, acc),
                        (2, 128) => block_avx512::<2, 8>(&mut dst, a, b, i, j, acc),
                        (2, 64) => block_avx512::<2, 4>(&mut dst, a, b, i, j, acc),
                        (2, 32) => block_avx512::<2, 2>(&mut dst, a, b, i, j, acc),
                        (2, _) => block_avx512::<2, 1>(&mut dst, a, b, i, j, acc),
                        (_, 256) => block_avx512::<1, 16>(&mut dst, a, b, i, j, acc),
                        (_, 128) => block_avx512::<1, 8>(&mut dst, a, b, i, j, acc),
                        (_, 64) => block_avx512::<1, 4>(&mut dst, a, b, i, j, acc),
                        (_, 32) => block_avx512::<1, 2>(&mut dst, a, b, i, j, acc),
                        _ => block_avx512::<1, 1>(&mut dst, a, b, i, j, acc),
                    }
                }
                j += w;
                continue;
            }
            match (rows, w) {
                (5, _) => block::<5, NR, FMA>(&mut dst, a, b, i, j, acc),
                (4, _) => block::<4, NR, FMA>(&mut dst, a, b, i, j, acc),
                (3, 32) => block::<3, 32, FMA>(&mut dst, a, b, i, j, acc),
                (3, _) => block::<3, NR, FMA>(&mut dst, a, b, i, j, acc),
                (2, 32) => block::<2, 32, FMA>(&mut dst, a, b, i, j, acc),
                (2, _) => block::<2, NR, FMA>(&mut dst, a, b, i, j, acc),
                (_, 64) => block::<1, 64, FMA>(&mut dst, a, b, i, j, acc),
                (_, 32) => block::<1, 32, FMA>(&mut dst, a, b, i, j, acc),
                _ => block::<1, NR, FMA>(&mut dst, a, b, i, j, acc),
            }
            j += w;
        }
        tail::<FMA>(&mut dst, a, b, i..m, j, acc);
    }

    /// The columns from `j` on (fewer than 16: the heads' one, five and two) of `rows`, one
    /// element at a time.
    #[inline(always)]
    fn tail<const FMA: bool>(
        dst: &mut Mm<'_>,
        a: M<'_>,
        b: M<'_>,
        rows: std::ops::Range<usize>,
        j: usize,
        acc: bool,
    ) {
        let k = a.c;
        for r in rows {
            let ar = &a.d[r * a.rs..r * a.rs + k];
            for jj in j..dst.c {
                let mut s = 0.0f32;
                for (kk, av) in ar.iter().enumerate() {
                    s = madd::<FMA>(*av, b.d[kk * b.rs + jj], s);
                }
                let o = &mut dst.d[r * dst.rs + jj];
                *o = if acc { *o + s } else { s };
            }
        }
    }

    /// Rows `i..i + R`, columns `j..j + W`.
    #[inline(always)]
    fn block<const R: usize, const W: usize, const FMA: bool>(
        dst: &mut Mm<'_>,
        a: M<'_>,
        b: M<'_>,
        i: usize,
        j: usize,
        acc: bool,
    ) {
        let k = a.c;
        let mut c = [[0.0f32; W]; R];
        let arows: [&[f32]; R] = std::array::from_fn(|r| &a.d[(i + r) * a.rs..(i + r) * a.rs + k]);
        for kk in 0..k {
            let bv: &[f32; W] = b.d[kk * b.rs + j..kk * b.rs + j + W]
                .try_into()
                .expect("a block's columns");
            for (cr, ar) in c.iter_mut().zip(&arows) {
                let av = ar[kk];
                for (cv, bx) in cr.iter_mut().zip(bv) {
                    *cv = madd::<FMA>(av, *bx, *cv);
                }
            }
        }
        for (r, cr) in c.iter().enumerate() {
            let row = (i + r) * dst.rs + j;
            for (o, cv) in dst.d[row..row + W].iter_mut().zip(cr) {
                *o = if acc { *o + cv } else { *cv };
            }
        }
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

    /// An `r × k` left operand with rows `ars` apart and a `k`-row right one with rows `brs`
    /// apart (views into wider matrices), filled with smooth non-repeating values.
    fn strided_operands(r: usize, k: usize, ars: usize, brs: usize) -> (Vec<f32>, Vec<f32>) {
        let a = (0..r * ars).map(|i| (i as f32 * 0.37).sin()).collect();
        let b = (0..k * brs).map(|i| (i as f32 * 0.11).cos()).collect();
        (a, b)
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
    fn the_rows_kernel_matches_the_definition_at_every_shape() {
        // Row counts through chunks of six- (AVX2) or four-row blocks and a last block of 1–5
        // rows, column counts that end on a 64-, 32- or 16-wide block, on the single-column tail or on both, and operands whose rows are
        // strided (a view into a wider matrix), accumulated or not.
        for r in (1..=17).chain([40]) {
            for c in [1, 5, 16, 17, 48, 64, 80, 100, 256] {
                for k in [1, 7, 64] {
                    let (ars, brs) = (k + 3, c + 2);
                    let (a, b) = strided_operands(r, k, ars, brs);
                    let dense = |m: &[f32], rows: usize, cols: usize, rs: usize| -> Vec<f32> {
                        (0..rows)
                            .flat_map(|i| m[i * rs..i * rs + cols].to_vec())
                            .collect()
                    };
                    let want = naive(&dense(&a, r, k, ars), &dense(&b, k, c, brs), r, k, c);
                    for acc in [false, true] {
                        let base: Vec<f32> = (0..r * c).map(|i| i as f32 * 0.5).collect();
                        let mut got = base.clone();
                        Kernel::Rows.mm(
                            Mm::new(&mut got, r, c),
                            M::strided(&a, r, k, ars, 1),
                            M::strided(&b, k, c, brs, 1),
                            acc,
                        );
                        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                            let w = if acc { w + base[i] } else { *w };
                            assert!(
                                (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                                "{r}×{k}·{k}×{c} acc {acc}: element {i} {g} against {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn every_fused_path_of_the_rows_kernel_gives_the_same_bits() {
        // AVX2 and AVX-512 (where this CPU has them) compute each element as the same chain of
        // fused multiply-adds, so their products agree bit for bit at every shape: a model
        // scores the same on a laptop with either.
        use super::super::simd::{isa, Isa};
        let paths: Vec<Isa> = [Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&p| p <= isa())
            .collect();
        if paths.len() < 2 {
            eprintln!(
                "this CPU has one fused path ({:?}): nothing to compare",
                isa()
            );
            return;
        }
        for r in (1..=13).chain([40, 97]) {
            for c in [1, 16, 17, 32, 48, 64, 80, 100, 128, 256] {
                for k in [1, 7, 64, 96] {
                    let (ars, brs) = (k + 1, c + 3);
                    let (a, b) = strided_operands(r, k, ars, brs);
                    for acc in [false, true] {
                        let outs: Vec<Vec<f32>> = paths
                            .iter()
                            .map(|&p| {
                                let mut o: Vec<f32> = (0..r * c).map(|i| i as f32 * 0.25).collect();
                                rows::product_on(
                                    p,
                                    Mm::new(&mut o, r, c),
                                    M::strided(&a, r, k, ars, 1),
                                    M::strided(&b, k, c, brs, 1),
                                    acc,
                                );
                                o
                            })
                            .collect();
                        for (i, (x, y)) in outs[0].iter().zip(&outs[1]).enumerate() {
                            assert_eq!(
                                x.to_bits(),
                                y.to_bits(),
                                "{r}×{k}·{k}×{c} acc {acc}: element {i}, {x:e} on {:?}, {y:e} on {:?}",
                                paths[0],
                                paths[1]
                            );
                        }
                    }
                }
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
