//! The AVX-512 lane code: the only module of the workspace allowed `unsafe`
//! (ARCHITECTURE.md §3).
//!
//! Its entry points take an [`Avx512`] token, and the token's only constructor is
//! [`Avx512::detect`], which asks the processor. Safe code elsewhere thus cannot reach an
//! AVX-512 instruction on a processor without it; the `unsafe` blocks here are the calls
//! into `#[target_feature]` functions (justified by the token) and the intrinsics that take
//! pointers (justified by the slice lengths and the grid's padding).
#![allow(unsafe_code)]

use super::queue::BUCKET_WIDTH;
use super::scalar::{BATCH, LaneKernel, Lanes};
use super::{BLOCKED, FAR, FmmSolver, FmmStats, SIGN};

/// Proof that this processor runs AVX-512F: zero-sized, made only by [`Avx512::detect`].
#[derive(Debug, Clone, Copy)]
pub(super) struct Avx512 {
    _detected: (),
}

impl Avx512 {
    /// The token, if the processor has AVX-512F (the answer is cached by std).
    pub(super) fn detect() -> Option<Self> {
        std::arch::is_x86_feature_detected!("avx512f").then_some(Self { _detected: () })
    }

    /// The march with the AVX-512 lanes, compiled for AVX-512 so the lane code inlines.
    pub(super) fn march<const SECOND: bool>(
        self,
        solver: &mut FmmSolver,
        sources: &[(usize, usize)],
        stop: Option<(usize, f32)>,
    ) -> FmmStats {
        // SAFETY: `self` exists, so `detect` found AVX-512F on this processor.
        unsafe { solver.march_avx512::<SECOND>(self, sources, stop) }
    }
}

impl LaneKernel for Avx512 {
    #[inline(always)]
    fn lanes<const SECOND: bool>(self, solver: &FmmSolver, batch: &[usize], lanes: &mut Lanes) {
        // SAFETY: `self` exists, so `detect` found AVX-512F on this processor.
        unsafe { solver.lanes_avx512::<SECOND>(batch, lanes) }
    }
}

impl FmmSolver {
    /// [`Self::march`] compiled for AVX-512, so its lane code inlines.
    #[target_feature(enable = "avx512f")]
    fn march_avx512<const SECOND: bool>(
        &mut self,
        token: Avx512,
        sources: &[(usize, usize)],
        stop: Option<(usize, f32)>,
    ) -> FmmStats {
        self.march::<SECOND, Avx512>(token, sources, stop)
    }

    /// The lanes of one batch in AVX-512 registers: the cells to update are found four
    /// batch cells (sixteen directions) at a time and packed, then updated sixteen at a
    /// time. Bit-identical to [`Self::lanes_scalar`] (same operations in the same order);
    /// a lane whose quadratic has no root takes the scalar [`Self::value`].
    // Long by design: one kernel body, so the packed lanes stay in registers from the
    // gathers to the stores; helpers would each need the target feature and inlining
    // across that boundary is not guaranteed.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn lanes_avx512<const SECOND: bool>(&self, batch: &[usize], lanes: &mut Lanes) {
        use std::arch::x86_64::*;
        let s = self.stride as i32;
        // Every cell addressed below is a batch cell, one of its neighbours up to two
        // steps away, or a cell up to two steps from one of those: within four rows of a
        // batch cell. Batches near either end take the scalar lanes instead, so the
        // gathers never leave `cells` whatever the cells' states; `solve` keeps `len`
        // below `i32::MAX`, so the 32-bit lane indices do not wrap.
        let len = self.cells.len();
        if batch
            .iter()
            .any(|&p| p < 4 * self.stride || p + 4 * self.stride >= len)
        {
            self.lanes_scalar::<SECOND>(batch, lanes);
            return;
        }
        let base = self.cells.as_ptr() as *const i32;
        let zero = _mm512_setzero_si512();
        let far_word = _mm512_set1_epi32(FAR as i32);
        let dn = _mm512_setr_epi32(-1, 1, -s, s, -1, 1, -s, s, -1, 1, -s, s, -1, 1, -s, s);
        let spread = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
        let mut count = 0usize;
        for chunk in batch.chunks(4).take(BATCH / 4) {
            let n = chunk.len();
            let pk = |k: usize| chunk.get(k).map_or(0, |&p| p as i32);
            let p4 = _mm_setr_epi32(pk(0), pk(1), pk(2), pk(3));
            let pv = _mm512_permutexvar_epi32(spread, _mm512_castsi128_si512(p4));
            let valid: __mmask16 = ((1u32 << (4 * n)) - 1) as u16;
            let near_idx = _mm512_add_epi32(pv, dn);
            let far_idx = _mm512_add_epi32(near_idx, dn);
            // The neighbours' words come from scalar loads: they forward from the stores
            // that froze the batch a moment ago, where a gather would wait for them.
            let cells = &self.cells;
            let s1 = self.stride as isize;
            let s2 = 2 * s1;
            let w = |k: usize, d: isize| -> i32 {
                chunk.get(k).map_or(0, |&p| {
                    cells
                        .get(p.wrapping_add_signed(d))
                        .copied()
                        .unwrap_or(BLOCKED) as i32
                })
            };
            // Lanes 4k..4k+4: cell k's −col, +col, −row, +row neighbours `h` or `v` away
            // (a macro, so the column offsets stay constants in the addressing).
            macro_rules! around {
                ($h:expr, $v:expr) => {
                    _mm512_setr_epi32(
                        w(0, -$h),
                        w(0, $h),
                        w(0, -$v),
                        w(0, $v),
                        w(1, -$h),
                        w(1, $h),
                        w(1, -$v),
                        w(1, $v),
                        w(2, -$h),
                        w(2, $h),
                        w(2, -$v),
                        w(2, $v),
                        w(3, -$h),
                        w(3, $h),
                        w(3, -$v),
                        w(3, $v),
                    )
                };
            }
            let (near, far) = (around!(1, s1), around!(2, s2));
            let open = _mm512_mask_cmple_epu32_mask(valid, near, far_word);
            let partner = if SECOND {
                _mm512_mask_cmplt_epi32_mask(valid, near, zero)
                    & _mm512_cmplt_epu32_mask(far, far_word)
            } else {
                0
            };
            let idx = _mm512_mask_blend_epi32(open, far_idx, near_idx);
            debug_assert!(
                count + 16 <= lanes.idx.len(),
                "three chunks fill 48 lanes at most"
            );
            let Some(dst) = lanes.idx.get_mut(count..count + 16) else {
                return;
            };
            // SAFETY: writes at most 16 u32 into a 16-element slice.
            unsafe {
                _mm512_mask_compressstoreu_epi32(dst.as_mut_ptr() as *mut i32, open | partner, idx)
            };
            count += (open | partner).count_ones() as usize;
        }
        lanes.count = count;
        let mut start = 0usize;
        while start < count {
            let take = (count - start).min(16);
            let valid: __mmask16 = ((1u32 << take) - 1) as u16;
            debug_assert!(start + 16 <= lanes.idx.len(), "`start` is 0, 16, 32 or 48");
            let Some(src) = lanes.idx.get(start..start + 16) else {
                return;
            };
            // SAFETY: a 64-byte load from a 16-element slice.
            let idx = unsafe { _mm512_loadu_si512(src.as_ptr() as *const __m512i) };
            // SAFETY: each valid lane of `idx` is within two steps of a batch cell and
            // `off` adds at most two more, all inside `cells` (checked at the top).
            let g = |off: i32| unsafe {
                _mm512_mask_i32gather_epi32::<4>(
                    zero,
                    valid,
                    idx,
                    base.wrapping_offset(off as isize),
                )
            };
            let (w0, w1, w2, w3, w4) = (g(-2), g(-1), g(0), g(1), g(2));
            let (u2, u1, d1, d2) = (g(-2 * s), g(-s), g(s), g(2 * s));
            let (xv, xk) = axis_x16::<SECOND>(w1, w3, w0, w4);
            let (yv, yk) = axis_x16::<SECOND>(u1, d1, u2, d2);
            let zf = _mm512_setzero_ps();
            let tx = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(xk, zf), yv, xv);
            let ty = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(yk, zf), xv, yv);
            let m = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(tx, ty), ty, tx);
            let ux = _mm512_sub_ps(tx, m);
            let uy = _mm512_sub_ps(ty, m);
            let a = _mm512_add_ps(xk, yk);
            let hb = _mm512_add_ps(_mm512_mul_ps(xk, ux), _mm512_mul_ps(yk, uy));
            let cq = _mm512_sub_ps(
                _mm512_add_ps(
                    _mm512_mul_ps(_mm512_mul_ps(xk, ux), ux),
                    _mm512_mul_ps(_mm512_mul_ps(yk, uy), uy),
                ),
                _mm512_set1_ps(1.0),
            );
            let disc = _mm512_sub_ps(_mm512_mul_ps(hb, hb), _mm512_mul_ps(a, cq));
            let no_root = _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(valid, disc, zf);
            let d = _mm512_add_ps(m, _mm512_div_ps(_mm512_add_ps(hb, _mm512_sqrt_ps(disc)), a));
            let q = bucket_x16(d);
            let q_old = bucket_x16(_mm512_castsi512_ps(w2));
            let write = valid & !no_root;
            lanes.write |= u64::from(write) << start;
            lanes.moved |= u64::from(_mm512_mask_cmpneq_epi32_mask(write, q, q_old)) << start;
            let (Some(lw), Some(lb)) = (
                lanes.word.get_mut(start..start + 16),
                lanes.bucket.get_mut(start..start + 16),
            ) else {
                return;
            };
            // SAFETY: 64-byte stores into 16-element slices.
            unsafe {
                _mm512_storeu_si512(lw.as_mut_ptr() as *mut __m512i, _mm512_castps_si512(d));
                _mm512_storeu_si512(lb.as_mut_ptr() as *mut __m512i, q);
            }
            let mut rare = no_root;
            while rare != 0 {
                let l = start + rare.trailing_zeros() as usize;
                rare &= rare - 1;
                let i = lanes.idx.get(l).copied().unwrap_or(0) as usize;
                let old = self.cells.get(i).copied().unwrap_or(BLOCKED);
                if let Some(d) = self.value::<SECOND>(i, old) {
                    lanes.set(l, old, d);
                }
            }
            start += 16;
        }
    }
}

/// [`bucket_of`](super::queue::bucket_of) in sixteen lanes.
#[target_feature(enable = "avx512f")]
#[inline]
fn bucket_x16(t: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    _mm512_sub_epi32(
        _mm512_castps_si512(_mm512_add_ps(
            _mm512_mul_ps(t, _mm512_set1_ps(1.0 / BUCKET_WIDTH)),
            _mm512_set1_ps(8_388_608.0),
        )),
        _mm512_set1_epi32(0x4b00_0000),
    )
}

/// `scalar::axis` in sixteen lanes.
#[target_feature(enable = "avx512f")]
#[inline]
fn axis_x16<const SECOND: bool>(
    l1: std::arch::x86_64::__m512i,
    r1: std::arch::x86_64::__m512i,
    l2: std::arch::x86_64::__m512i,
    r2: std::arch::x86_64::__m512i,
) -> (std::arch::x86_64::__m512, std::arch::x86_64::__m512) {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_si512();
    // pick(c, a, b): a where c, else b.
    let pick = |c: __mmask16, a: __m512i, b: __m512i| _mm512_mask_blend_epi32(c, b, a);
    let left2 = pick(
        _mm512_cmple_epi32_mask(l2, l1) & _mm512_cmplt_epi32_mask(l1, zero),
        l2,
        zero,
    );
    let take_right = _mm512_cmplt_epi32_mask(r1, l1);
    let v1 = pick(take_right, r1, l1);
    let right2 = pick(_mm512_cmple_epi32_mask(r2, r1), r2, left2);
    let v2 = pick(take_right, right2, left2);
    let use2 = if SECOND {
        _mm512_cmplt_epi32_mask(v2, zero)
    } else {
        0
    };
    let mag = _mm512_set1_epi32(!SIGN as i32);
    let v1f = _mm512_castsi512_ps(_mm512_and_si512(v1, mag));
    let v2f = _mm512_castsi512_ps(_mm512_and_si512(pick(use2, v2, v1), mag));
    let w = pick(
        use2,
        _mm512_set1_epi32(2.25f32.to_bits() as i32),
        _mm512_set1_epi32(1.0f32.to_bits() as i32),
    );
    (
        _mm512_add_ps(
            v1f,
            _mm512_mul_ps(_mm512_sub_ps(v1f, v2f), _mm512_set1_ps(1.0 / 3.0)),
        ),
        _mm512_castsi512_ps(pick(_mm512_cmplt_epi32_mask(v1, zero), w, zero)),
    )
}
