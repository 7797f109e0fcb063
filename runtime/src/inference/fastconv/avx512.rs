//! 512-bit packing and requantisation: f32 and bf16 im2col panels of up to 16 columns (one zmm
//! per k), and the i32 -> f32 pass after an int8 kernel (int8 panels are `avx2`'s at every width).

use std::arch::x86_64::*;

use super::packing::{Im2col, RunLanes, Runs, MAX_RUNS};

/// How one panel's nr columns are read from each im2col row: as its runs along input rows
/// ([`Im2col::runs`], masked loads: lanes past a run are not read), or by a gather per row.
struct Columns {
    runs: Option<Runs>,
    /// Per run: its lanes; at stride 2, the lanes of its first and second 16 input values.
    lanes: [RunLanes; MAX_RUNS],
    col: __m512i,
    mask: u16,
    stride: usize,
}

impl Columns {
    #[inline(always)]
    unsafe fn new(x: &Im2col<f32>, pi: usize, nr: usize) -> Self {
        let runs = x.runs(pi, nr);
        Columns {
            runs,
            lanes: runs.map(|r| r.lanes(16)).unwrap_or_default(),
            col: _mm512_loadu_si512(x.column_offsets(pi, nr).as_ptr() as *const _),
            mask: lanes(nr),
            stride: x.stride,
        }
    }

    /// The panel's nr columns of im2col row `kk`, as 16 lanes (lanes past nr are zero).
    #[inline(always)]
    unsafe fn row(&self, x: &Im2col<f32>, kk: usize) -> __m512 {
        let base = x.src.as_ptr().add(*x.k_offsets.get_unchecked(kk) as usize);
        let Some(runs) = &self.runs else {
            return _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), self.mask, self.col, base);
        };
        let mut v = _mm512_setzero_ps();
        for r in 0..runs.count {
            let at = base.add(runs.starts[r] as usize);
            let l = self.lanes[r];
            v = if self.stride == 1 {
                _mm512_mask_loadu_ps(v, l.columns, at)
            } else {
                // Columns j at 2j: the even values of the run's 32, then into its lanes.
                let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
                let (a, b) = (_mm512_maskz_loadu_ps(l.first, at), _mm512_maskz_loadu_ps(l.second, at.add(16)));
                _mm512_mask_mov_ps(v, l.columns, _mm512_permutex2var_ps(a, even, b))
            };
        }
        v
    }
}

fn lanes(nr: usize) -> u16 {
    if nr >= 16 {
        0xFFFF
    } else {
        ((1u32 << nr) - 1) as u16
    }
}

/// f32 panel (tract's PackedFormat f32, nr <= 16 wide): for each k, nr consecutive columns.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn pack_f32(x: &Im2col<f32>, pi: usize, nr: usize, dst: *mut u8) {
    let columns = Columns::new(x, pi, nr);
    let dst = dst as *mut f32;
    for kk in 0..x.k_offsets.len() {
        _mm512_mask_storeu_ps(dst.add(kk * nr), columns.mask, columns.row(x, kk));
    }
}

/// bf16 panel (PackedBf16K2(16)): per pair of k, 16 columns x (bf16 B[2kb, j], bf16 B[2kb+1, j]),
/// K padded with zeros to `kp`. Rounded to nearest even.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) unsafe fn pack_bf16_k2(x: &Im2col<f32>, pi: usize, kp: usize, dst: *mut u8) {
    let columns = Columns::new(x, pi, 16);
    let k = x.k_offsets.len();
    let get = |kk: usize| if kk < k { columns.row(x, kk) } else { _mm512_setzero_ps() };
    let mut idx = [0i16; 32];
    for j in 0..16 {
        idx[2 * j] = j as i16;
        idx[2 * j + 1] = 16 + j as i16;
    }
    let vidx = _mm512_loadu_si512(idx.as_ptr() as *const _);
    let dst = dst as *mut __m512i;
    for kb in 0..kp / 2 {
        // Low 16 bf16 = row 2kb, high 16 = row 2kb+1, then interleave.
        let cv: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(get(2 * kb + 1), get(2 * kb)));
        _mm512_storeu_si512(dst.add(kb) as *mut _, _mm512_permutexvar_epi16(vidx, cv));
    }
}

/// `len` i32 accumulators at `p`, in place: f32 = fma(acc, scale, bias), plus the residual's
/// `len` values if there is one, then ReLU if asked.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn dequantize_row(
    p: *mut f32,
    len: usize,
    scale: f32,
    bias: f32,
    residual: Option<*const f32>,
    relu: bool,
) {
    let (vs, vb, zero) = (_mm512_set1_ps(scale), _mm512_set1_ps(bias), _mm512_setzero_ps());
    let mut i = 0;
    while i < len {
        let m = lanes(len - i);
        let acc = _mm512_maskz_loadu_epi32(m, p.add(i) as *const i32);
        let mut y = _mm512_fmadd_ps(_mm512_cvtepi32_ps(acc), vs, vb);
        if let Some(r) = residual {
            y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(m, r.add(i)));
        }
        if relu {
            y = _mm512_max_ps(y, zero);
        }
        _mm512_mask_storeu_ps(p.add(i), m, y);
        i += 16;
    }
}

/// A max pool's rows: o[i] = VMAXPS(v[i], o[i]), i.e. `if o < v { v }` (NaN skipped, ties keep o).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn max_into(o: &mut [f32], v: &[f32]) {
    let n = o.len().min(v.len());
    let mut i = 0;
    while i + 16 <= n {
        let p = o.as_mut_ptr().add(i);
        _mm512_storeu_ps(p, _mm512_max_ps(_mm512_loadu_ps(v.as_ptr().add(i)), _mm512_loadu_ps(p)));
        i += 16;
    }
    for (o, &v) in o[i..n].iter_mut().zip(&v[i..n]) {
        *o = if *o < v { v } else { *o };
    }
}

/// A max pool's stride-2 row: out[ox] = the fold of row[2 ox + kx - pad] over kx = 0..kw, from
/// f32::MIN with `if m < v { v }` (VMAXPS(v, m): NaN taps skipped, ties keep the first), padded
/// taps read as f32::MIN (masked loads at the borders: no lane outside `row` is read).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn max_row_stride2(row: &[f32], pad: usize, kw: usize, out: &mut [f32]) {
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
    let min = _mm512_set1_ps(f32::MIN);
    let w = row.len() as isize;
    // The 16 values from row[start], lanes outside the row f32::MIN.
    let load = |start: isize| {
        if start >= 0 && start + 16 <= w {
            return _mm512_loadu_ps(row.as_ptr().offset(start));
        }
        let (lo, hi) = ((-start).clamp(0, 16), (w - start).clamp(0, 16));
        let valid = ((1u32 << hi) - 1) as u16 & !(((1u32 << lo) - 1) as u16);
        _mm512_mask_loadu_ps(min, valid, row.as_ptr().wrapping_offset(start))
    };
    for ox in (0..out.len()).step_by(16) {
        let mut m = min;
        for kx in (0..kw).step_by(2) {
            let start = (2 * ox + kx) as isize - pad as isize;
            let (a, b) = (load(start), load(start + 16));
            m = _mm512_max_ps(_mm512_permutex2var_ps(a, even, b), m);
            if kx + 1 < kw {
                m = _mm512_max_ps(_mm512_permutex2var_ps(a, odd, b), m);
            }
        }
        let n = (out.len() - ox).min(16);
        _mm512_mask_storeu_ps(out.as_mut_ptr().add(ox), ((1u32 << n) - 1) as u16, m);
    }
}
