//! The portable path: plain Rust that the compiler vectorises for the build's baseline (SSE2 on
//! x86-64), what `no_std` builds and other targets run. Only the matrix product differs from
//! its reference twin (four rows share each pass over a weight row); every other portable
//! kernel is the reference loop itself (`kernels::reference`).
#![forbid(unsafe_code)]

use crate::layers::Linear;

/// `out (R, N) = x (R, K) W (K, N) + b`: four rows share each pass over a weight row, and the
/// inner loop is a contiguous axpy the compiler vectorises.
pub fn linear(x: &[f32], rows: usize, l: &Linear, out: &mut [f32]) {
    let (k, n) = (l.n_in, l.n_out);
    debug_assert!(x.len() >= rows * k && out.len() >= rows * n);
    let mut r = 0;
    while r + 4 <= rows {
        let (o0, rest) = out[r * n..(r + 4) * n].split_at_mut(n);
        let (o1, rest) = rest.split_at_mut(n);
        let (o2, o3) = rest.split_at_mut(n);
        for o in [&mut *o0, &mut *o1, &mut *o2, &mut *o3] {
            o.copy_from_slice(&l.b);
        }
        for i in 0..k {
            let w = &l.w[i * n..(i + 1) * n];
            let (x0, x1, x2, x3) = (
                x[r * k + i],
                x[(r + 1) * k + i],
                x[(r + 2) * k + i],
                x[(r + 3) * k + i],
            );
            for j in 0..n {
                let wj = w[j];
                o0[j] += x0 * wj;
                o1[j] += x1 * wj;
                o2[j] += x2 * wj;
                o3[j] += x3 * wj;
            }
        }
        r += 4;
    }
    while r < rows {
        linear_row(&x[r * k..(r + 1) * k], l, &mut out[r * n..(r + 1) * n]);
        r += 1;
    }
}

fn linear_row(x: &[f32], l: &Linear, out: &mut [f32]) {
    let n = l.n_out;
    out[..n].copy_from_slice(&l.b);
    for (i, &xi) in x[..l.n_in].iter().enumerate() {
        let w = &l.w[i * n..(i + 1) * n];
        for (o, &wj) in out[..n].iter_mut().zip(w) {
            *o += xi * wj;
        }
    }
}
