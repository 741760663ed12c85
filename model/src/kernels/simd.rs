//! The LSTM's element-wise step (σ of three gates, tanh of the candidate, the cell update). On
//! x86-64 it is compiled three times: for the baseline target and, picked at run time, for
//! AVX2 + FMA and for AVX-512, where the same loops vectorise 8 and 16 lanes wide. On aarch64
//! (the robots' Raspberry Pi) it is written in NEON intrinsics, 4 lanes wide, operation for
//! operation the scalar arithmetic (multiply, then add: no fused multiply-add). No arithmetic
//! differs between any two paths (Rust never contracts a·b + c into an FMA by itself), so the
//! results are identical bit for bit on every CPU: [`check`] compares the path this CPU takes
//! with the scalar one, and `wakeline-estimator check` runs it on the target (under qemu in
//! `deploy/pi/build --smoke`).

#![allow(unsafe_code)]

use super::{sigmoid, tanh};

/// The instruction sets the engine has paths for, in the order of their vector width on one
/// architecture (x86-64: scalar, AVX2 + FMA, AVX-512; aarch64: NEON).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    Scalar,
    Neon,
    Avx2,
    Avx512,
}

impl Isa {
    /// Every variant, in discriminant order.
    const ALL: [Isa; 4] = [Isa::Scalar, Isa::Neon, Isa::Avx2, Isa::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Neon => "neon",
            Isa::Avx2 => "avx2+fma",
            Isa::Avx512 => "avx512f+fma",
        }
    }
}

/// The widest path this CPU supports (`is_x86_feature_detected!` caches what it finds), or
/// [`cap`]'s limit where that is narrower.
pub fn isa() -> Isa {
    let found = cpu_isa();
    let cap = CAP.load(std::sync::atomic::Ordering::Relaxed);
    let limit = Isa::ALL
        .get(usize::from(cap))
        .copied()
        .unwrap_or(Isa::Avx512);
    found.min(limit)
}

fn cpu_isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        if std::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        return Isa::Avx2;
    }
    #[cfg(target_arch = "aarch64")]
    return Isa::Neon;
    #[allow(unreachable_code)]
    Isa::Scalar
}

/// The limit [`cap`] set, as `Isa`'s discriminant (none: the widest).
static CAP: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(Isa::Avx512 as u8);

/// Limits every later call of the engine in this process to `to` and narrower (benchmarks: the
/// AVX2 path and the AVX-512 one in one run); `Isa::Avx512` lifts the limit. The results are
/// the same bits on every fused path.
pub fn cap(to: Isa) {
    CAP.store(to as u8, std::sync::atomic::Ordering::Relaxed);
}

/// Runs `lstm_step` on this CPU's path and on the scalar one over `rows` rows of pseudo-random
/// gate pre-activations and cells (over the range the exponential clamps, its edges and
/// beyond, zeros of both signs): the number of values compared, or the first that differs.
pub fn check(rows: usize, h: usize, seed: u64) -> Result<usize, String> {
    let mut rng = super::DropoutRng::new(seed);
    let mut next = move || rng.next_u64();
    const EDGES: [f32; 10] = [
        0.0, -0.0, 87.0, -87.0, 43.5, -43.6, 200.0, -200.0, 1e-30, -1e-30,
    ];
    let mut value = move |scale: f32| {
        let z = next();
        if z % 16 == 0 {
            EDGES[(z >> 8) as usize % EDGES.len()]
        } else {
            ((z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        }
    };
    let g: Vec<f32> = (0..rows * 4 * h).map(|_| value(60.0)).collect();
    let c: Vec<f32> = (0..rows * h).map(|_| value(5.0)).collect();
    let run = |vector: bool| {
        let (mut g, mut c) = (g.clone(), c.clone());
        let (mut tc, mut hout) = (vec![0.0; rows * h], vec![0.0; rows * h]);
        if vector {
            lstm_step(&mut g, h, &mut c, &mut tc, &mut hout);
        } else {
            lstm_step_body(&mut g, h, &mut c, &mut tc, &mut hout);
        }
        [g, c, tc, hout]
    };
    let (v, sc) = (run(true), run(false));
    let mut n = 0;
    for (name, (a, b)) in ["gate activations", "cell", "tanh(cell)", "hidden state"]
        .iter()
        .zip(v.iter().zip(&sc))
    {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            if x.to_bits() != y.to_bits() {
                return Err(format!(
                    "the {} path's {name} [{i}] is {x:e} ({:#010x}), the scalar path's {y:e} ({:#010x})",
                    isa().name(),
                    x.to_bits(),
                    y.to_bits()
                ));
            }
            n += 1;
        }
    }
    Ok(n)
}

/// One time step for `b` rows: `g` `[b, 4h]` holds the gate pre-activations and receives the
/// activations (σ(i), σ(f), σ(o), tanh(g)); `c` `[b, h]` the cell (updated in place), `tc` its
/// tanh and `hout` the hidden state.
pub fn lstm_step(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    match isa() {
        // SAFETY: `isa()` found these features on this CPU: the only requirement of a
        // `target_feature` function.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { lstm_step_avx512(g, h, c, tc, hout) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { lstm_step_avx2(g, h, c, tc, hout) },
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => neon::lstm_step(g, h, c, tc, hout),
        _ => lstm_step_body(g, h, c, tc, hout),
    }
}

/// The step in NEON intrinsics, lane for lane `lstm_step_body`'s arithmetic: `exp` as
/// `kernels::exp` writes it (clamp, the rounding constant, the same polynomial in the same
/// order), σ and tanh as `kernels::sigmoid` and `kernels::tanh`, the cell update; multiplies and
/// adds kept apart, divisions exact. A row's last `h mod 4` values take the scalar body.
#[cfg(target_arch = "aarch64")]
mod neon {
    use std::arch::aarch64::*;

    use super::super::{sigmoid, tanh};

    #[inline(always)]
    unsafe fn splat(v: f32) -> float32x4_t {
        vdupq_n_f32(v)
    }

    /// Four lanes of `kernels::exp`.
    #[inline(always)]
    unsafe fn exp4(x: float32x4_t) -> float32x4_t {
        const LOG2E: f32 = std::f32::consts::LOG2_E;
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        const ROUND: f32 = 12_582_912.0;
        // f32::clamp keeps a NaN, as FMIN / FMAX do.
        let x = vminq_f32(vmaxq_f32(x, splat(-87.0)), splat(87.0));
        let t = vaddq_f32(vmulq_f32(x, splat(LOG2E)), splat(ROUND));
        let n = vsubq_f32(t, splat(ROUND));
        let r = vsubq_f32(
            vsubq_f32(x, vmulq_f32(n, splat(LN2_HI))),
            vmulq_f32(n, splat(LN2_LO)),
        );
        let mut p = vaddq_f32(vmulq_f32(splat(1.987_569_2e-4), r), splat(1.398_2e-3));
        p = vaddq_f32(vmulq_f32(p, r), splat(8.333_452e-3));
        p = vaddq_f32(vmulq_f32(p, r), splat(4.166_579_6e-2));
        p = vaddq_f32(vmulq_f32(p, r), splat(1.666_666_5e-1));
        p = vaddq_f32(vmulq_f32(p, r), splat(5.000_000_1e-1));
        let e = vaddq_f32(vaddq_f32(vmulq_f32(vmulq_f32(p, r), r), r), splat(1.0));
        let bits = vshlq_n_u32::<23>(vaddq_u32(
            vsubq_u32(vreinterpretq_u32_f32(t), vdupq_n_u32(ROUND.to_bits())),
            vdupq_n_u32(127),
        ));
        vmulq_f32(e, vreinterpretq_f32_u32(bits))
    }

    #[inline(always)]
    unsafe fn sigmoid4(x: float32x4_t) -> float32x4_t {
        vdivq_f32(splat(1.0), vaddq_f32(splat(1.0), exp4(vnegq_f32(x))))
    }

    #[inline(always)]
    unsafe fn tanh4(x: float32x4_t) -> float32x4_t {
        vsubq_f32(
            vdivq_f32(
                splat(2.0),
                vaddq_f32(splat(1.0), exp4(vmulq_f32(splat(-2.0), x))),
            ),
            splat(1.0),
        )
    }

    /// `f(v)` over `v` four lanes at a time, the rest by `scalar`.
    #[inline(always)]
    fn map(v: &mut [f32], f: unsafe fn(float32x4_t) -> float32x4_t, scalar: fn(f32) -> f32) {
        let mut chunks = v.chunks_exact_mut(4);
        for q in &mut chunks {
            // SAFETY: NEON is part of the aarch64 baseline; `q` holds exactly four values.
            unsafe { vst1q_f32(q.as_mut_ptr(), f(vld1q_f32(q.as_ptr()))) };
        }
        for x in chunks.into_remainder() {
            *x = scalar(*x);
        }
    }

    pub fn lstm_step(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
        for (gr, cc, tr, hr) in super::rows(g, h, c, tc, hout) {
            let (sig, cand) = gr.split_at_mut(3 * h);
            map(sig, sigmoid4, sigmoid);
            map(cand, tanh4, tanh);
            let (i, rest) = sig.split_at(h);
            let (f, o) = rest.split_at(h);
            let lanes = h - h % 4;
            for j in (0..lanes).step_by(4) {
                // SAFETY: NEON is part of the aarch64 baseline; j + 4 ≤ h, the length of every
                // slice read or written here.
                unsafe {
                    let cv = vaddq_f32(
                        vmulq_f32(vld1q_f32(f[j..].as_ptr()), vld1q_f32(cc[j..].as_ptr())),
                        vmulq_f32(vld1q_f32(i[j..].as_ptr()), vld1q_f32(cand[j..].as_ptr())),
                    );
                    let t = tanh4(cv);
                    vst1q_f32(cc[j..].as_mut_ptr(), cv);
                    vst1q_f32(tr[j..].as_mut_ptr(), t);
                    vst1q_f32(
                        hr[j..].as_mut_ptr(),
                        vmulq_f32(vld1q_f32(o[j..].as_ptr()), t),
                    );
                }
            }
            for j in lanes..h {
                let cv = f[j] * cc[j] + i[j] * cand[j];
                let t = tanh(cv);
                cc[j] = cv;
                tr[j] = t;
                hr[j] = o[j] * t;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
fn lstm_step_avx512(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    lstm_step_body(g, h, c, tc, hout);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn lstm_step_avx2(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    lstm_step_body(g, h, c, tc, hout);
}

/// Each row's gates `[4h]`, cell, tanh(cell) and hidden state `[h]`.
#[inline(always)]
fn rows<'a>(
    g: &'a mut [f32],
    h: usize,
    c: &'a mut [f32],
    tc: &'a mut [f32],
    hout: &'a mut [f32],
) -> impl Iterator<Item = (&'a mut [f32], &'a mut [f32], &'a mut [f32], &'a mut [f32])> {
    g.chunks_exact_mut(4 * h)
        .zip(c.chunks_exact_mut(h))
        .zip(tc.chunks_exact_mut(h))
        .zip(hout.chunks_exact_mut(h))
        .map(|(((g, c), t), o)| (g, c, t, o))
}

#[inline(always)]
pub(super) fn lstm_step_body(
    g: &mut [f32],
    h: usize,
    c: &mut [f32],
    tc: &mut [f32],
    hout: &mut [f32],
) {
    for (gr, cc, tr, hr) in rows(g, h, c, tc, hout) {
        let (sig, cand) = gr.split_at_mut(3 * h);
        for v in sig.iter_mut() {
            *v = sigmoid(*v);
        }
        for v in cand.iter_mut() {
            *v = tanh(*v);
        }
        let (i, rest) = sig.split_at(h);
        let (f, o) = rest.split_at(h);
        for j in 0..h {
            let cv = f[j] * cc[j] + i[j] * cand[j];
            let t = tanh(cv);
            cc[j] = cv;
            tr[j] = t;
            hr[j] = o[j] * t;
        }
    }
}
